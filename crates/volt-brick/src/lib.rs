//! `volt-brick`: the ingest pipeline that turns a raw, NRRD or MetaImage volume into a `.volt` file.

pub mod input;
