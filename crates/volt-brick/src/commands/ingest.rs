//! `volt-brick ingest`.

use std::path::PathBuf;

use anyhow::{bail, Context};
use volt_brick::input::{self, Endian, Overrides};
use volt_format::DType;

use super::common::{parse_triple, run_ingest, BrickArgs};

/// Brick a raw, NRRD or MetaImage volume into a .volt file.
#[derive(clap::Args, Debug)]
pub struct Ingest {
    /// Input volume: raw (describe it with --dims/--dtype), .nrrd, .nhdr or .mhd.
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
    /// Accept a raw data file longer than header + voxels (e.g. a trailing newline).
    #[arg(long)]
    pub allow_trailing_bytes: bool,
    #[command(flatten)]
    pub brick: BrickArgs,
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
            brick,
        } = self;
        let dims = dims
            .as_deref()
            .map(|d| parse_triple::<u64>(d, "--dims"))
            .transpose()?;
        let dtype = dtype
            .as_deref()
            .map(|d| {
                DType::parse(d).with_context(|| {
                    format!("unknown --dtype {d:?} (expected one of u8, u16, i16, u32, f32, f64)")
                })
            })
            .transpose()?;
        let endian = match endian.as_deref() {
            None => None,
            Some("little") => Some(Endian::Little),
            Some("big") => Some(Endian::Big),
            Some(e) => bail!("unknown --endian {e:?} (expected little or big)"),
        };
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
        };
        let oo = input::OpenOptions {
            allow_trailing_bytes: *allow_trailing_bytes,
        };
        // The input errors name the path already.
        let src = input::open_with(input, &ov, &oo)?;
        let recorded = serde_json::json!({
            "command": "ingest",
            "brick": brick.brick,
            "codec": brick.codec,
            "memory": brick.memory,
            "missing": missing,
            "dims": dims, "dtype": dtype.map(|d| d.name()), "endian": self.endian,
            "header_bytes": header_bytes, "spacing": spacing,
        });
        run_ingest(src, output, brick, fills, spacing, recorded)?;
        Ok(())
    }
}
