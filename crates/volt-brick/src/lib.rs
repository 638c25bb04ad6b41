//! `volt-brick`: the ingest pipeline that turns a raw, NRRD, MetaImage, VTK or NetCDF volume (or a
//! procedural one) into a `.volt` file, and the tools that inspect, verify and extract it.
//!
//! - [`input`]: readers of source files, all behind [`input::VolumeSource`];
//! - [`synth`]: procedural volumes behind the same trait;
//! - [`pipeline`]: the streaming pyramid (ghosts, mask-aware averaging, statistics, tiling);
//! - [`ingest`]: from a source to a finished file;
//! - [`verify`], [`extract`]: checking and reading a file back.

pub mod access;
pub mod extract;
pub mod ingest;
pub mod input;
pub mod pipeline;
pub mod quantize;
pub mod synth;
pub mod units;
pub mod verify;
pub mod voxel;
