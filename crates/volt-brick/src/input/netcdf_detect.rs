//! What every build knows about NetCDF input, with or without libnetcdf (the cargo feature
//! `netcdf`): the options of `ingest`'s NetCDF flags and how a NetCDF file is recognised. A
//! build without the feature (e.g. for GPU machines without libnetcdf) still recognises a
//! NetCDF file and says that it cannot read it, instead of misreading it as raw data.

use std::path::Path;

/// Which way the values of a vertical coordinate increase (CF `positive`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Positive {
    /// Larger values are higher (heights, negative depths).
    Up,
    /// Larger values are deeper (depths, pressure).
    Down,
}

impl Positive {
    /// `"up"` or `"down"`.
    pub const fn name(self) -> &'static str {
        match self {
            Positive::Up => "up",
            Positive::Down => "down",
        }
    }
}

/// NetCDF-specific choices (the `ingest` flags `--var`, `--time`, `--select`, `--level-axis`,
/// `--positive`, `--keep-order`).
#[derive(Clone, Debug, Default)]
pub struct NetcdfOptions {
    /// The variable to read (`group/name` in a group). `None`: the only data variable with two
    /// or more dimensions of the root group, else of the whole file.
    pub var: Option<String>,
    /// Index along the time dimension.
    pub time: Option<u64>,
    /// `(dimension, index)`: fixes a dimension (any, spatial ones included) at one index.
    pub select: Vec<(String, u64)>,
    /// The dimension to use as z, when the automatic choice is wrong or ambiguous.
    pub level_axis: Option<String>,
    /// Which way the z coordinate increases, replacing the file's `positive` (or the guess).
    pub positive: Option<Positive>,
    /// Keep the file's order along every axis: no flipping of z, x or y, no longitude roll.
    pub keep_order: bool,
}

/// File extensions read as NetCDF.
const EXTENSIONS: &[&str] = &["nc", "nc3", "nc4", "cdf", "netcdf"];

/// Whether `path` is a NetCDF file: by extension (`.nc`, `.nc4`, `.cdf`, …), or by magic
/// (`CDF\x01`, `CDF\x02`, `CDF\x05`, or the HDF5 signature).
pub fn is_netcdf(path: &Path) -> bool {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    if ext.as_deref().is_some_and(|e| EXTENSIONS.contains(&e)) {
        return true;
    }
    file_format(path).is_some()
}

/// The format named by the file's first bytes.
pub(crate) fn file_format(path: &Path) -> Option<&'static str> {
    use std::io::Read;
    let mut magic = [0u8; 8];
    // Only regular files: opening a FIFO to peek at it would block until a writer comes.
    if !std::fs::metadata(path).is_ok_and(|m| m.is_file()) {
        return None;
    }
    let f = std::fs::File::open(path).ok()?;
    f.take(8).read_exact(&mut magic).ok()?;
    match &magic {
        [b'C', b'D', b'F', 1, ..] => Some("NetCDF-3 classic"),
        [b'C', b'D', b'F', 2, ..] => Some("NetCDF-3 64-bit offset"),
        [b'C', b'D', b'F', 5, ..] => Some("NetCDF-3 64-bit data (CDF-5)"),
        b"\x89HDF\r\n\x1a\n" => Some("NetCDF-4 (HDF5)"),
        _ => None,
    }
}
