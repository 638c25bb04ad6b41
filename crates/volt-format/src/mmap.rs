//! Read-only memory mapping of a `.volt` file, so that payloads are read in place.
#![allow(unsafe_code)]

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::error::{FormatError, Result};

/// A file mapped read-only. Clones share the mapping, which lasts until the last clone is
/// dropped: what holds on to the mapped bytes beyond a borrow (a GPU pager that registered them
/// with the driver) keeps a clone.
#[derive(Clone)]
pub struct MappedFile {
    map: Option<Arc<memmap2::Mmap>>,
    path: PathBuf,
}

impl MappedFile {
    /// Maps `path`. An empty file maps to an empty slice (mmap of length 0 is an error).
    pub fn open(path: &Path) -> Result<MappedFile> {
        // Only a regular file can be mapped: a directory would fail with "No such device", a
        // pipe or device would map nothing, and opening a FIFO blocks until a writer comes, so
        // this is asked before opening.
        let meta = std::fs::metadata(path).map_err(|e| FormatError::io(path, e))?;
        if !meta.is_file() {
            let what = if meta.is_dir() {
                "is a directory, not a file"
            } else {
                "is not a regular file (a device, FIFO or socket)"
            };
            return Err(FormatError::io(path, std::io::Error::other(what)));
        }
        let f = File::open(path).map_err(|e| FormatError::io(path, e))?;
        // The length of the file opened, not of the path asked about above: a rename in
        // between must not make the mapping longer than the file.
        let len = f.metadata().map_err(|e| FormatError::io(path, e))?.len();
        let map = if len == 0 {
            None
        } else {
            // SAFETY: the mapping is read-only and we never hand out a reference that outlives
            // it. `.volt` files are written under a temporary name and renamed into place when
            // complete, so a file we open is not written while mapped by Volt itself; another
            // program truncating it underneath us could fault (SIGBUS), the documented caveat of
            // every file mapping, which we accept for zero-copy reads.
            Some(Arc::new(
                unsafe { memmap2::Mmap::map(&f) }.map_err(|e| FormatError::io(path, e))?,
            ))
        };
        Ok(MappedFile {
            map,
            path: path.to_path_buf(),
        })
    }

    /// The mapped bytes.
    pub fn bytes(&self) -> &[u8] {
        self.map.as_deref().map_or(&[], |m| &m[..])
    }

    /// The path mapped.
    pub fn path(&self) -> &Path {
        &self.path
    }
}
