//! `volt-brick ingest`.

use std::path::PathBuf;

use anyhow::{bail, Context};
use volt_brick::input::{self, Endian, NetcdfOptions, Overrides, Positive};
use volt_format::DType;

use super::common::{parse_triple, run_ingest, BrickArgs};

/// Brick a raw, NRRD, MetaImage, VTK (legacy or XML image data), TIFF or NetCDF volume into a
/// .volt file.
#[derive(clap::Args, Debug)]
pub struct Ingest {
    /// Input volume: raw (describe it with --dims/--dtype), .nrrd, .nhdr, .mhd, .vtk
    /// (STRUCTURED_POINTS), .vti (VTK XML image data), .pvti (its parallel pieces, read as one
    /// volume), .tif/.tiff (a stack: every page a z layer; ImageJ, OME-TIFF, BigTIFF; any file
    /// of a multi-file OME-TIFF, or its .companion.ome), a folder of .tif slices (natural name
    /// order) or .nc (NetCDF).
    pub input: PathBuf,
    /// Output .volt file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Dimensions X,Y,Z (x fastest in the file). Overrides the header.
    #[arg(long)]
    pub dims: Option<String>,
    /// Voxel type: u8, u16, i16, u32, f32, f64. Overrides the header.
    #[arg(long)]
    pub dtype: Option<String>,
    /// Byte order of the input: little or big. Overrides the header.
    #[arg(long)]
    pub endian: Option<String>,
    /// Bytes to skip at the start of a raw file.
    #[arg(long)]
    pub header_bytes: Option<u64>,
    /// Voxel spacing X,Y,Z. Overrides the header.
    #[arg(long)]
    pub spacing: Option<String>,
    /// Missing values: `nan` and/or fill values, comma separated (e.g. `-999` or `nan,1e20`).
    #[arg(long, allow_hyphen_values = true)]
    pub missing: Option<String>,
    /// The channel of a multi-channel ImageJ or OME-TIFF stack, from 0 (channels stored as
    /// pages of their own; one value per voxel is read).
    #[arg(long)]
    pub channel: Option<u64>,
    /// The image of an OME-TIFF whose OME-XML describes several (positions, wells, tiles),
    /// from 0 (default: the first, with a note).
    #[arg(long)]
    pub series: Option<u64>,
    /// Accept a raw data file longer than header + voxels (e.g. a trailing newline).
    #[arg(long)]
    pub allow_trailing_bytes: bool,
    #[command(flatten)]
    pub brick: BrickArgs,
    #[command(flatten)]
    pub netcdf: Box<NetcdfArgs>,
    #[command(flatten)]
    pub mask: Box<MaskArgs>,
}

/// NetCDF flags of `ingest` (docs/NETCDF.md).
#[derive(clap::Args, Debug)]
#[command(next_help_heading = "NetCDF input")]
pub struct NetcdfArgs {
    /// The variable to ingest, `group/name` in a group (default: the only data variable of 2
    /// or more dimensions of the root group, else of the file).
    #[arg(long)]
    pub var: Option<String>,
    /// Index along the time dimension (NetCDF); along the last axis of a 4-D NRRD or
    /// MetaImage; the time step of an ImageJ or OME-TIFF stack; of a raw file holding several volumes one after another (time steps,
    /// direct-access Fortran records without markers), which one (from 0).
    #[arg(long)]
    pub time: Option<u64>,
    /// Fix other dimensions at an index, DIM=INDEX (comma-separated or repeated).
    #[arg(long, value_delimiter = ',')]
    pub select: Vec<String>,
    /// The dimension to use as z (depth or level), when the automatic choice is wrong.
    #[arg(long)]
    pub level_axis: Option<String>,
    /// Which way the z coordinate increases, up or down (replaces the file's `positive`).
    #[arg(long)]
    pub positive: Option<String>,
    /// Keep the file's order along every axis (no flip to up-is-up, no longitude roll).
    #[arg(long)]
    pub keep_order: bool,
}

/// `--mask` flags of `ingest`.
#[derive(clap::Args, Debug)]
#[command(next_help_heading = "Mask")]
pub struct MaskArgs {
    /// Mask volume: voxels where it is 0 (or NaN) become missing. Raw unless .nrrd/.nhdr/.mhd/.vtk.
    #[arg(long)]
    pub mask: Option<PathBuf>,
    /// Mask dimensions X,Y (applied to every z layer) or X,Y,Z.
    #[arg(long)]
    pub mask_dims: Option<String>,
    /// Mask voxel type: u8, u16, i16, u32, f32, f64.
    #[arg(long)]
    pub mask_dtype: Option<String>,
    /// Byte order of the mask: little (default for raw) or big.
    #[arg(long)]
    pub mask_endian: Option<String>,
}

fn parse_dtype(d: &str, flag: &str) -> anyhow::Result<DType> {
    DType::parse(d).with_context(|| {
        format!("unknown {flag} {d:?} (expected one of u8, u16, i16, u32, f32, f64)")
    })
}

fn parse_endian(e: Option<&str>, flag: &str) -> anyhow::Result<Option<Endian>> {
    Ok(match e {
        None => None,
        Some("little") => Some(Endian::Little),
        Some("big") => Some(Endian::Big),
        Some(e) => bail!("unknown {flag} {e:?} (expected little or big)"),
    })
}

/// Parses `--select DIM=INDEX` entries.
fn parse_select(v: &[String]) -> anyhow::Result<Vec<(String, u64)>> {
    v.iter()
        .map(|s| s.trim())
        .filter(|s| !s.is_empty())
        .map(|s| {
            let (d, i) = s
                .split_once('=')
                .with_context(|| format!("--select: {s:?} is not DIM=INDEX"))?;
            let i: u64 = i.trim().parse().with_context(|| {
                format!("--select: index {i:?} of {d:?} is not a non-negative integer")
            })?;
            Ok((d.trim().to_string(), i))
        })
        .collect()
}

/// Parses `--mask-dims X,Y` or `X,Y,Z` (a 2-D mask is X×Y×1).
fn parse_mask_dims(s: &str) -> anyhow::Result<[u64; 3]> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let v: Vec<u64> = parts
        .iter()
        .map(|p| p.parse::<u64>())
        .collect::<Result<_, _>>()
        .map_err(|_| anyhow::anyhow!("--mask-dims must be X,Y or X,Y,Z (integers), got {s:?}"))?;
    match v.as_slice() {
        [x, y] => Ok([*x, *y, 1]),
        [x, y, z] => Ok([*x, *y, *z]),
        _ => bail!("--mask-dims must be X,Y or X,Y,Z, got {s:?}"),
    }
}

/// Parses `--missing`: NaN is always missing for floats; numbers become fill values.
pub fn parse_missing(s: Option<&str>) -> anyhow::Result<Vec<f64>> {
    let mut fills = Vec::new();
    if let Some(s) = s {
        for p in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            if p.eq_ignore_ascii_case("nan") {
                continue;
            }
            let v: f64 = p
                .parse()
                .with_context(|| format!("--missing: {p:?} is not a number or nan"))?;
            if !v.is_finite() {
                bail!("--missing: fill value {p} must be finite (NaN and ±Inf are always missing)");
            }
            fills.push(v);
        }
    }
    Ok(fills)
}

impl Ingest {
    /// Runs the subcommand.
    pub fn run(&self) -> anyhow::Result<()> {
        let Ingest {
            input,
            output,
            dims,
            dtype,
            endian,
            header_bytes,
            spacing,
            missing,
            allow_trailing_bytes,
            channel,
            series,
            netcdf,
            mask,
            brick,
        } = self;
        let NetcdfArgs {
            var,
            time,
            select,
            level_axis,
            positive,
            keep_order,
        } = &**netcdf;
        let MaskArgs {
            mask,
            mask_dims,
            mask_dtype,
            mask_endian,
        } = &**mask;
        // (It may read the file's first bytes: once.)
        let netcdf = input::is_netcdf(input);
        let dims = dims
            .as_deref()
            .map(|d| parse_triple::<u64>(d, "--dims"))
            .transpose()?;
        let dtype = dtype
            .as_deref()
            .map(|d| parse_dtype(d, "--dtype"))
            .transpose()?;
        let endian = parse_endian(endian.as_deref(), "--endian")?;
        let spacing = spacing
            .as_deref()
            .map(|s| parse_triple::<f64>(s, "--spacing"))
            .transpose()?;
        if let Some(s) = spacing {
            if s.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
                bail!("--spacing must be three finite positive numbers, got {s:?}");
            }
        }
        let fills = parse_missing(missing.as_deref())?;
        let ov = Overrides {
            dims,
            dtype,
            endian,
            header_bytes: *header_bytes,
            spacing,
            // NetCDF takes --time through its options.
            record: if netcdf { None } else { *time },
            channel: *channel,
            series: *series,
        };
        let oo = input::OpenOptions {
            allow_trailing_bytes: *allow_trailing_bytes,
        };
        let select = parse_select(select)?;
        let positive = match positive.as_deref() {
            None => None,
            Some("up") => Some(Positive::Up),
            Some("down") => Some(Positive::Down),
            Some(p) => bail!("unknown --positive {p:?} (expected up or down)"),
        };
        let nco = NetcdfOptions {
            var: var.clone(),
            time: *time,
            select: select.clone(),
            level_axis: level_axis.clone(),
            positive,
            keep_order: *keep_order,
        };
        // The input errors name the path already.
        let src = if netcdf {
            if channel.is_some() {
                bail!(
                    "{}: --channel applies to multi-channel TIFF stacks (ImageJ, OME-TIFF) only",
                    input.display()
                );
            }
            if series.is_some() {
                bail!(
                    "{}: --series applies to OME-TIFF files of several images only",
                    input.display()
                );
            }
            input::open_netcdf(input, &ov, &nco)?
        } else {
            let mut nc_flags = Vec::new();
            for (flag, set) in [
                ("--var", var.is_some()),
                ("--select", !select.is_empty()),
                ("--level-axis", level_axis.is_some()),
                ("--positive", positive.is_some()),
                ("--keep-order", *keep_order),
            ] {
                if set {
                    nc_flags.push(flag);
                }
            }
            if !nc_flags.is_empty() {
                bail!(
                    "{}: {} appl{} only to NetCDF input (.nc)",
                    input.display(),
                    nc_flags.join(", "),
                    if nc_flags.len() == 1 { "ies" } else { "y" }
                );
            }
            input::open_with(input, &ov, &oo)?
        };
        if let Some(z) = src.axes().and_then(|a| a.pointer("/z/positive_from")) {
            if z.as_str().is_some_and(|s| s.starts_with("assumed")) {
                let dim = src.axes().and_then(|a| a.pointer("/z/dim")).cloned();
                eprintln!(
                    "volt-brick: note: z dimension {} has no positive attribute: assumed up \
                     (values increase upwards); give --positive down if it is a depth",
                    dim.unwrap_or_default()
                );
            }
        }
        let src = match mask {
            None => {
                if mask_dims.is_some() || mask_dtype.is_some() || mask_endian.is_some() {
                    bail!("--mask-dims, --mask-dtype and --mask-endian need --mask FILE");
                }
                src
            }
            Some(m) => {
                let mdims = mask_dims.as_deref().map(parse_mask_dims).transpose()?;
                let mdtype = mask_dtype
                    .as_deref()
                    .map(|d| parse_dtype(d, "--mask-dtype"))
                    .transpose()?;
                let header = matches!(
                    m.extension()
                        .and_then(|e| e.to_str())
                        .map(str::to_ascii_lowercase)
                        .as_deref(),
                    Some("nrrd" | "nhdr" | "mhd" | "mha" | "vtk")
                );
                if !header && (mdims.is_none() || mdtype.is_none()) {
                    bail!(
                        "--mask {}: a raw mask needs --mask-dims X,Y[,Z] and --mask-dtype \
                         (and --mask-endian big if it is big-endian)",
                        m.display()
                    );
                }
                let mov = Overrides {
                    dims: mdims,
                    dtype: mdtype,
                    endian: parse_endian(mask_endian.as_deref(), "--mask-endian")?,
                    ..Overrides::default()
                };
                let mask_src = input::open(m, &mov).context("--mask")?;
                input::apply_mask(src, mask_src)?
            }
        };
        let mut recorded = serde_json::json!({
            "command": "ingest",
            "brick": brick.brick,
            "codec": brick.codec,
            "memory": brick.memory,
            "missing": missing,
            "dims": dims, "dtype": dtype.map(|d| d.name()), "endian": self.endian,
            "header_bytes": header_bytes, "spacing": spacing,
        });
        if let (Some(o), Some(t), false) = (recorded.as_object_mut(), time, netcdf) {
            o.insert("time".into(), serde_json::json!(t));
        }
        if let (Some(o), Some(c)) = (recorded.as_object_mut(), channel) {
            o.insert("channel".into(), serde_json::json!(c));
        }
        if let (Some(o), Some(k)) = (recorded.as_object_mut(), series) {
            o.insert("series".into(), serde_json::json!(k));
        }
        if let Some(o) = recorded.as_object_mut() {
            if netcdf {
                o.insert(
                    "netcdf".into(),
                    serde_json::json!({
                        "var": var, "time": time,
                        "select": select.iter().map(|(d, i)| format!("{d}={i}")).collect::<Vec<_>>(),
                        "level_axis": level_axis, "positive": positive.map(|p| p.name()),
                        "keep_order": keep_order,
                    }),
                );
            }
            if let Some(m) = mask {
                o.insert(
                    "mask".into(),
                    serde_json::json!({
                        "file": m.display().to_string(), "dims": mask_dims,
                        "dtype": mask_dtype, "endian": mask_endian,
                    }),
                );
            }
        }
        let mut inputs = vec![input.as_path()];
        inputs.extend(mask.as_deref());
        run_ingest(src, &inputs, output, brick, fills, spacing, recorded)?;
        Ok(())
    }
}
