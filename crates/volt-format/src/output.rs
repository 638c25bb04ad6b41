//! Output paths of the Volt tools: checked before any work is done, written under a temporary
//! name beside the target, and renamed over it only when complete.
//!
//! The rename is what keeps a half-written output from ever standing at the path, but it
//! replaces the *directory entry*: a symlink would become a plain file (its target untouched)
//! and a device such as `/dev/null` or a FIFO would be swapped for a regular file. So a
//! symlink is followed to the file it names, and anything at the path that is not a regular
//! file is refused here, before the first byte is written, as is an output that is one of the
//! inputs (it would be replaced while being read).

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

/// Why a path cannot be an output.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// A regular file is there and replacing it was not asked for.
    #[error("{}: output exists (use --force to replace it)", .0.display())]
    Exists(PathBuf),
    /// A directory is there.
    #[error("{}: is a directory, not an output file name", .0.display())]
    Directory(PathBuf),
    /// A device, FIFO or socket is there, which the rename would replace by a plain file.
    #[error(
        "{}: not a regular file (a device, FIFO or socket); outputs are written to a temporary \
         file and renamed, which would replace it: name a regular file instead",
        .0.display()
    )]
    NotRegular(PathBuf),
    /// The output is one of the inputs.
    #[error("{}: is the input {}; choose another output", .output.display(), .input.display())]
    IsInput {
        /// The output path as given.
        output: PathBuf,
        /// The input it is.
        input: PathBuf,
    },
    /// The path has no file name (`dir/`, `..`).
    #[error("{}: names no file (it ends in a folder)", .0.display())]
    NoFileName(PathBuf),
    /// The folder the output would go in does not exist or is not a folder.
    #[error("{}: folder {} does not exist", .path.display(), .folder.display())]
    NoFolder {
        /// The output path as given.
        path: PathBuf,
        /// Its folder.
        folder: PathBuf,
    },
    /// A symlink chain that does not end (a loop), or longer than any real one.
    #[error("{}: too many levels of symbolic links", .0.display())]
    SymlinkLoop(PathBuf),
    /// Reading the path's metadata failed for another reason.
    #[error("{}: {error}", .path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// What failed (part of the message, not a `source`, so that it is said once).
        error: io::Error,
    },
}

/// A checked output: the file to write ([`Output::target`], the given path with symlinks
/// followed) and the temporary name beside it that is written first ([`Output::temp`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Output {
    target: PathBuf,
    temp: PathBuf,
}

/// Symlinks followed before giving up (Linux's own limit is 40).
const MAX_LINKS: usize = 40;

impl Output {
    /// Checks `path` as an output that is about to be written from `inputs`:
    /// - a symlink is followed (a dangling one to the file it would create);
    /// - what is there must be a regular file, replaced only if `overwrite`, and not one of
    ///   `inputs` (compared as files, so other names of the same file count too);
    /// - the folder must exist (callers create frame folders first where they mean to).
    ///
    /// The temporary name is `<name>.tmp-<pid>` beside the target, so that the final rename
    /// stays within one file system.
    pub fn prepare(path: &Path, overwrite: bool, inputs: &[&Path]) -> Result<Output, OutputError> {
        let io_err = |p: &Path, error: io::Error| OutputError::Io {
            path: p.to_path_buf(),
            error,
        };
        let mut target = path.to_path_buf();
        let mut links = 0;
        let existing = loop {
            match fs::symlink_metadata(&target) {
                Ok(m) if m.file_type().is_symlink() => {
                    links += 1;
                    if links > MAX_LINKS {
                        return Err(OutputError::SymlinkLoop(path.to_path_buf()));
                    }
                    let to = fs::read_link(&target).map_err(|e| io_err(&target, e))?;
                    target = match target.parent() {
                        Some(dir) if to.is_relative() => dir.join(to),
                        _ => to,
                    };
                }
                Ok(m) => break Some(m),
                Err(e) if e.kind() == io::ErrorKind::NotFound => break None,
                Err(e) => return Err(io_err(&target, e)),
            }
        };
        if let Some(m) = existing {
            if m.is_dir() {
                return Err(OutputError::Directory(path.to_path_buf()));
            }
            if !m.is_file() {
                return Err(OutputError::NotRegular(path.to_path_buf()));
            }
            for input in inputs {
                if same_file(&m, &target, input) {
                    return Err(OutputError::IsInput {
                        output: path.to_path_buf(),
                        input: input.to_path_buf(),
                    });
                }
            }
            if !overwrite {
                return Err(OutputError::Exists(path.to_path_buf()));
            }
        }
        let Some(name) = target.file_name().filter(|_| !ends_in_folder(&target)) else {
            return Err(OutputError::NoFileName(path.to_path_buf()));
        };
        let folder = match target.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if !folder.is_dir() {
            return Err(OutputError::NoFolder {
                path: path.to_path_buf(),
                folder,
            });
        }
        let mut temp_name = name.to_os_string();
        temp_name.push(format!(".tmp-{}", std::process::id()));
        let temp = target.with_file_name(temp_name);
        Ok(Output { target, temp })
    }

    /// The same output with a hidden temporary name, `.<name>.tmp-<pid>`: for frames, which
    /// sit among many others in a folder that scripts list and glob while a render runs.
    pub fn hidden_temp(mut self) -> Output {
        let mut name = std::ffi::OsString::from(".");
        name.push(self.temp.file_name().unwrap_or_default());
        self.temp = self.temp.with_file_name(name);
        self
    }

    /// The file the output ends up in.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// The temporary file written first, beside the target.
    pub fn temp(&self) -> &Path {
        &self.temp
    }

    /// Moves the complete temporary file over the target.
    pub fn commit(&self) -> io::Result<()> {
        fs::rename(&self.temp, &self.target)
    }
}

/// Whether `path` ends in a separator or `..`, so names a folder even where `file_name`
/// would give its last component.
fn ends_in_folder(path: &Path) -> bool {
    let s = path.as_os_str().as_encoded_bytes();
    s.ends_with(b"/") || s.ends_with(b"/.") || s.ends_with(b"/..") || s == b"." || s == b".."
}

/// Whether the existing output (`meta` of `target`) is the file `input`.
#[cfg(unix)]
fn same_file(meta: &fs::Metadata, _target: &Path, input: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    fs::metadata(input).is_ok_and(|i| i.dev() == meta.dev() && i.ino() == meta.ino())
}

#[cfg(not(unix))]
fn same_file(_meta: &fs::Metadata, target: &Path, input: &Path) -> bool {
    match (fs::canonicalize(target), fs::canonicalize(input)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmpdir() -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "volt-output-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        let _ = fs::remove_dir_all(&d);
        fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn new_and_existing_regular_files() {
        let d = tmpdir();
        let p = d.join("a.volt");
        let o = Output::prepare(&p, false, &[]).unwrap();
        assert_eq!(o.target(), p);
        assert_eq!(o.temp().parent(), Some(d.as_path()));
        assert!(o
            .temp()
            .to_string_lossy()
            .ends_with(&format!(".tmp-{}", std::process::id())));
        fs::write(o.temp(), b"x").unwrap();
        o.commit().unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"x");
        let h = Output::prepare(&p, true, &[]).unwrap().hidden_temp();
        assert_eq!(
            h.temp(),
            d.join(format!(".a.volt.tmp-{}", std::process::id()))
        );
        let e = Output::prepare(&p, false, &[]).unwrap_err();
        assert!(matches!(e, OutputError::Exists(_)), "{e}");
        assert!(e.to_string().contains("--force"));
        assert!(Output::prepare(&p, true, &[]).is_ok());
        fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn inputs_directories_and_missing_folders_are_refused() {
        let d = tmpdir();
        let input = d.join("in.raw");
        fs::write(&input, b"data").unwrap();
        let e = Output::prepare(&input, true, &[&input]).unwrap_err();
        assert!(matches!(e, OutputError::IsInput { .. }), "{e}");
        // Another name of the same file counts too.
        let hard = d.join("hard.raw");
        fs::hard_link(&input, &hard).unwrap();
        let e = Output::prepare(&hard, true, &[&input]).unwrap_err();
        assert!(matches!(e, OutputError::IsInput { .. }), "{e}");
        let e = Output::prepare(&d, true, &[]).unwrap_err();
        assert!(matches!(e, OutputError::Directory(_)), "{e}");
        let e = Output::prepare(&d.join("sub/"), true, &[]).unwrap_err();
        assert!(
            matches!(e, OutputError::NoFileName(_) | OutputError::NoFolder { .. }),
            "{e}"
        );
        let e = Output::prepare(&d.join("no/such/folder/x.volt"), true, &[]).unwrap_err();
        assert!(matches!(e, OutputError::NoFolder { .. }), "{e}");
        assert!(e.to_string().contains("does not exist"));
        fs::remove_dir_all(&d).unwrap();
    }

    #[cfg(unix)]
    #[test]
    fn symlinks_are_followed_and_devices_refused() {
        let d = tmpdir();
        let real = d.join("real.png");
        fs::write(&real, b"old").unwrap();
        let link = d.join("link.png");
        std::os::unix::fs::symlink("real.png", &link).unwrap();
        let o = Output::prepare(&link, true, &[]).unwrap();
        assert_eq!(o.target(), real);
        fs::write(o.temp(), b"new").unwrap();
        o.commit().unwrap();
        assert!(fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink());
        assert_eq!(fs::read(&real).unwrap(), b"new");
        // Without --force the link's target counts as existing.
        assert!(matches!(
            Output::prepare(&link, false, &[]),
            Err(OutputError::Exists(_))
        ));
        // A dangling link creates the file it names.
        let dangling = d.join("dangling.png");
        std::os::unix::fs::symlink("made.png", &dangling).unwrap();
        assert_eq!(
            Output::prepare(&dangling, false, &[]).unwrap().target(),
            d.join("made.png")
        );
        let looped = d.join("loop");
        std::os::unix::fs::symlink("loop", &looped).unwrap();
        assert!(matches!(
            Output::prepare(&looped, true, &[]),
            Err(OutputError::SymlinkLoop(_))
        ));
        // A device (and a link to one) is refused even with --force.
        let e = Output::prepare(Path::new("/dev/null"), true, &[]).unwrap_err();
        assert!(matches!(e, OutputError::NotRegular(_)), "{e}");
        let null = d.join("null");
        std::os::unix::fs::symlink("/dev/null", &null).unwrap();
        assert!(matches!(
            Output::prepare(&null, true, &[]),
            Err(OutputError::NotRegular(_))
        ));
        fs::remove_dir_all(&d).unwrap();
    }
}
