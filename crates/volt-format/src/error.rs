//! Typed errors. Every message names the field, what was expected and what was found.

use std::path::PathBuf;

/// Everything that can go wrong reading or writing a `.volt` file.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    /// An operating-system error on a named path.
    #[error("{}: {error}", path.display())]
    Io {
        /// The file involved.
        path: PathBuf,
        /// The underlying error (part of the message, not a `source`, to avoid repetition).
        error: std::io::Error,
    },
    /// A path that cannot be an output ([`crate::output::Output::prepare`]).
    #[error(transparent)]
    Output(#[from] crate::output::OutputError),
    /// The file does not start with the `.volt` magic.
    #[error("not a .volt file: magic is {found:02x?}, expected {expected:02x?}")]
    BadMagic {
        /// First eight bytes found.
        found: Vec<u8>,
        /// The magic expected.
        expected: Vec<u8>,
    },
    /// Written by a newer, incompatible version of the format.
    #[error(
        "file format version {found_major}.{found_minor} is newer than this build supports \
         ({supported_major}.x): upgrade volt"
    )]
    NewerVersion {
        /// Major version in the file.
        found_major: u16,
        /// Minor version in the file.
        found_minor: u16,
        /// Major version this build reads.
        supported_major: u16,
    },
    /// A field holds a value that is out of range or inconsistent.
    #[error("malformed {field}: expected {expected}, found {found}")]
    Malformed {
        /// Field name.
        field: String,
        /// What a valid value looks like.
        expected: String,
        /// What the file holds.
        found: String,
    },
    /// The file asks for more than the reader's limits allow.
    #[error("limit exceeded: {what} is {found}, limit is {limit}")]
    Limit {
        /// What was counted.
        what: String,
        /// The limit.
        limit: u64,
        /// The value asked for.
        found: u64,
    },
    /// Stored bytes do not match their checksum.
    #[error("checksum mismatch in {what}: stored {expected:016x}, computed {found:016x}")]
    Checksum {
        /// Which bytes.
        what: String,
        /// Stored checksum.
        expected: u64,
        /// Checksum of the bytes read.
        found: u64,
    },
    /// A brick payload cannot be decoded.
    #[error("brick {brick}: {message}")]
    Codec {
        /// Brick (node) index.
        brick: u32,
        /// What failed.
        message: String,
    },
    /// The metadata block is not valid JSON of the expected shape.
    #[error("metadata JSON at line {line}, column {column}: {message}")]
    Metadata {
        /// Line in the JSON block.
        line: usize,
        /// Column in the JSON block.
        column: usize,
        /// What failed.
        message: String,
    },
    /// The API was used in a way it does not allow (a bug in the caller).
    #[error("misuse: {0}")]
    Misuse(String),
    /// An error in a named file.
    // The inner error is part of this message and deliberately not a `source`, so that
    // error-chain printers (anyhow's `{:#}`) do not repeat it.
    #[error("{}: {inner}", path.display())]
    InFile {
        /// The file.
        path: PathBuf,
        /// What went wrong in it.
        inner: Box<FormatError>,
    },
}

impl FormatError {
    /// A [`FormatError::Malformed`] from displayable parts.
    pub fn malformed(
        field: impl Into<String>,
        expected: impl std::fmt::Display,
        found: impl std::fmt::Display,
    ) -> Self {
        FormatError::Malformed {
            field: field.into(),
            expected: expected.to_string(),
            found: found.to_string(),
        }
    }

    /// A [`FormatError::Limit`].
    pub fn limit(what: impl Into<String>, limit: u64, found: u64) -> Self {
        FormatError::Limit {
            what: what.into(),
            limit,
            found,
        }
    }

    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        FormatError::Io {
            path: path.into(),
            error: source,
        }
    }

    /// Attaches a path, unless the error already names one.
    pub fn in_file(self, path: impl Into<PathBuf>) -> Self {
        match self {
            e @ (FormatError::Io { .. } | FormatError::InFile { .. }) => e,
            e => FormatError::InFile {
                path: path.into(),
                inner: Box::new(e),
            },
        }
    }
}

/// Result with [`FormatError`].
pub type Result<T> = std::result::Result<T, FormatError>;
