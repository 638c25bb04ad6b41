//! `volt-brick extract`.

use std::path::PathBuf;

use anyhow::bail;
use volt_format::{MappedFile, VoltIndex};

use super::common::guard_output;

/// Write one level's voxels (cores only) as raw in the stored type; missing is NaN (in a
/// quantised file: the stored codes, missing voxels as its `quantization.missing_code`).
#[derive(clap::Args, Debug)]
pub struct Extract {
    /// The .volt file.
    pub file: PathBuf,
    /// Level (0 = full resolution).
    #[arg(long, default_value_t = 0)]
    pub level: usize,
    /// Region X0,Y0,Z0,X1,Y1,Z1 in the level's voxels (end exclusive); default: all.
    #[arg(long)]
    pub region: Option<String>,
    /// Output raw file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Replace an existing output.
    #[arg(long)]
    pub force: bool,
}

impl Extract {
    /// Runs the subcommand.
    pub fn run(&self) -> anyhow::Result<()> {
        let Extract {
            file,
            level,
            region,
            output,
            force,
        } = self;
        let map = MappedFile::open(file)?;
        let idx = VoltIndex::parse(map.bytes()).map_err(|e| e.in_file(file))?;
        let Some(lv) = idx.geometry.levels.get(*level) else {
            bail!(
                "{}: level {level} does not exist (levels 0..{})",
                file.display(),
                idx.geometry.levels.len() - 1
            );
        };
        let r = match region {
            None => [0..lv.dims[0], 0..lv.dims[1], 0..lv.dims[2]],
            Some(s) => {
                let v: Vec<u64> = s
                    .split(',')
                    .map(|p| p.trim().parse::<u64>())
                    .collect::<Result<_, _>>()
                    .map_err(|_| {
                        anyhow::anyhow!(
                            "--region must be six integers X0,Y0,Z0,X1,Y1,Z1, got {s:?}"
                        )
                    })?;
                if v.len() != 6 {
                    bail!("--region must be six integers X0,Y0,Z0,X1,Y1,Z1, got {s:?}");
                }
                [v[0]..v[3], v[1]..v[4], v[2]..v[5]]
            }
        };
        let out = guard_output(output, *force, &[file])?;
        let n = volt_brick::extract::extract(map.bytes(), &idx, *level, r.clone(), &out)?;
        eprintln!(
            "volt-brick: wrote {} ({} bytes, level {level}, region {:?}, {} little-endian)",
            output.display(),
            n,
            r,
            idx.meta.stored_dtype
        );
        Ok(())
    }
}
