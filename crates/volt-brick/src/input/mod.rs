//! Input readers (raw, NRRD, MetaImage).
