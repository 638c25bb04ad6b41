//! The `.volt` format: geometry (levels and the branch-on-need octree), the on-disk layout,
//! a validating reader over `&[u8]`, a streaming writer, and the device page-table encoding.
//! `docs/FORMAT.md` is the byte-level specification of record.

pub mod dtype;
pub mod error;
pub mod geometry;
pub mod page_table;

pub use dtype::DType;
pub use error::{FormatError, Result};
pub use geometry::{Geometry, Level, Node};
