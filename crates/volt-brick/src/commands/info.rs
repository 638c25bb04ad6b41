//! `volt-brick info`.

use std::path::PathBuf;

use anyhow::Context;
use volt_brick::units::format_bytes;
use volt_format::{BrickKind, MappedFile, VoltIndex};

/// Describe a .volt file.
#[derive(clap::Args, Debug)]
pub struct Info {
    /// The .volt file.
    pub file: PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Everything `info` reports, as JSON.
pub fn describe(idx: &VoltIndex) -> serde_json::Value {
    let g = &idx.geometry;
    let m = &idx.meta;
    let mut levels = Vec::new();
    let (mut stored, mut raw_data) = (0u64, 0u64);
    let full = idx.brick_bytes() as u64;
    for (l, lv) in g.levels.iter().enumerate() {
        let (mut kinds, mut bytes) = ([0u64; 3], 0u64);
        for i in lv.first_node..lv.first_node + lv.brick_count() as u32 {
            let e = &idx.bricks[i as usize];
            kinds[e.kind as usize] += 1;
            bytes += e.stored_len as u64;
            if e.kind == BrickKind::Data {
                raw_data += full;
            }
        }
        stored += bytes;
        levels.push(serde_json::json!({
            "level": l, "dims": lv.dims, "scale_log2": lv.scale_log2, "bricks": lv.bricks,
            "brick_count": lv.brick_count(), "data": kinds[0], "empty": kinds[1], "constant": kinds[2],
            "stored_bytes": bytes,
        }));
    }
    let voxels = g.voxel_count();
    let raw_size = voxels * m.source_dtype.size() as u64;
    serde_json::json!({
        "dims": m.dims, "source_dtype": m.source_dtype, "stored_dtype": m.stored_dtype,
        "spacing": m.spacing, "origin": m.origin, "brick_size": m.brick_size, "ghost": m.ghost,
        "core": g.core(), "levels": levels, "nodes": g.nodes.len(),
        "empty_bricks": idx.bricks.iter().filter(|b| b.kind == BrickKind::Empty).count(),
        "constant_bricks": idx.bricks.iter().filter(|b| b.kind == BrickKind::Constant).count(),
        "file_bytes": idx.header.file_len, "payload_bytes": stored, "raw_size": raw_size,
        "storage_overhead": idx.header.file_len as f64 / raw_size.max(1) as f64,
        "compression_ratio": if stored > 0 { raw_data as f64 / stored as f64 } else { 1.0 },
        "value_range": m.value_range, "valid_voxels": m.valid_voxels,
        "missing_fraction": 1.0 - m.valid_voxels as f64 / voxels as f64,
        "missing": m.missing, "quantization": m.quantization, "provenance": m.provenance, "axes": m.axes,
        "format_version": format!("{}.{}", idx.header.major, idx.header.minor),
    })
}

impl Info {
    /// Runs the subcommand.
    pub fn run(&self) -> anyhow::Result<()> {
        let Info { file, json } = self;
        let map = MappedFile::open(file)?;
        let idx = VoltIndex::parse(map.bytes()).map_err(|e| e.in_file(file))?;
        let d = describe(&idx);
        use std::io::Write;
        let mut out = std::io::stdout().lock();
        if *json {
            writeln!(out, "{}", serde_json::to_string_pretty(&d)?).context("writing to stdout")?;
            return Ok(());
        }
        let m = &idx.meta;
        let g = &idx.geometry;
        writeln!(out, "{}", file.display())?;
        writeln!(
            out,
            "  format      volt {}",
            d["format_version"].as_str().unwrap_or("")
        )?;
        writeln!(
            out,
            "  dims        {} × {} × {} ({} voxels)",
            m.dims[0],
            m.dims[1],
            m.dims[2],
            g.voxel_count()
        )?;
        writeln!(
            out,
            "  dtype       {} stored as {}",
            m.source_dtype, m.stored_dtype
        )?;
        writeln!(out, "  spacing     {:?}  origin {:?}", m.spacing, m.origin)?;
        writeln!(
            out,
            "  bricks      {}³ (core {}³, ghost {}), {} nodes",
            m.brick_size,
            g.core(),
            m.ghost,
            g.nodes.len()
        )?;
        writeln!(out, "  levels      {}", g.levels.len())?;
        for lv in d["levels"].as_array().into_iter().flatten() {
            writeln!(
                out,
                "    level {:>2}  dims {:<22} scale 2^{:<10} bricks {:>7} ({} data, {} empty, {} constant)  {}",
                lv["level"], lv["dims"].to_string(), lv["scale_log2"].to_string(), lv["brick_count"],
                lv["data"], lv["empty"], lv["constant"],
                format_bytes(lv["stored_bytes"].as_u64().unwrap_or(0))
            )?;
        }
        writeln!(
            out,
            "  empty       {} bricks, constant {} bricks",
            d["empty_bricks"], d["constant_bricks"]
        )?;
        writeln!(
            out,
            "  size        {} file, {} payload; raw {} → overhead {:.3}×, compression {:.2}×",
            format_bytes(idx.header.file_len),
            format_bytes(d["payload_bytes"].as_u64().unwrap_or(0)),
            format_bytes(d["raw_size"].as_u64().unwrap_or(0)),
            d["storage_overhead"].as_f64().unwrap_or(0.0),
            d["compression_ratio"].as_f64().unwrap_or(0.0)
        )?;
        match m.value_range {
            Some([lo, hi]) => writeln!(out, "  range       {lo} .. {hi}")?,
            None => writeln!(out, "  range       (no valid voxel)")?,
        }
        if let Some(q) = &m.quantization {
            let o = &m.provenance.options["quantize"];
            // The format's missing code (1.1) if the file has one; otherwise the code the
            // ingest reserved, which no voxel holds.
            let code = match q.missing_code {
                Some(c) => format!("missing code {c} (marks missing voxels)"),
                None => format!(
                    "missing code none (reserved: {}, unused)",
                    o["missing_code"]
                ),
            };
            writeln!(
                out,
                "  quantised   {}: value = code·{} + {}; max error {:.3e}, RMS {:.3e}, {code}, {} clamped",
                m.stored_dtype,
                q.scale,
                q.offset,
                q.max_error,
                o["rms_error"].as_f64().unwrap_or(f64::NAN),
                o["clamped_voxels"]
            )?;
        }
        writeln!(
            out,
            "  missing     {:.4} % (NaN: {}, fill values: {:?})",
            100.0 * d["missing_fraction"].as_f64().unwrap_or(0.0),
            m.missing.nan,
            m.missing.fill_values
        )?;
        writeln!(
            out,
            "  source      {} ({}, {}) by {}",
            m.provenance.source_name,
            m.provenance.source_format,
            format_bytes(m.provenance.source_size),
            m.provenance.tool
        )?;
        // NetCDF: which variable and which slice of the other dimensions the volume is.
        if let Some(var) = m.axes.as_ref().map(|a| &a["variable"]) {
            if let Some(name) = var["name"].as_str() {
                let about: Vec<&str> = [&var["long_name"], &var["units"]]
                    .into_iter()
                    .filter_map(|v| v.as_str())
                    .collect();
                if about.is_empty() {
                    writeln!(out, "  variable    {name}")?;
                } else {
                    writeln!(out, "  variable    {name} ({})", about.join(", "))?;
                }
            }
        }
        if let Some(sel) = m.axes.as_ref().and_then(|a| a["selected"].as_array()) {
            for s in sel {
                let value = match (&s["value"], s["units"].as_str()) {
                    (v, Some(u)) if !v.is_null() => format!(" ({v} {u})"),
                    (v, None) if !v.is_null() => format!(" ({v})"),
                    _ => String::new(),
                };
                writeln!(
                    out,
                    "  selected    {} = {} of {}{value}",
                    s["dim"].as_str().unwrap_or("?"),
                    s["index"],
                    s["size"]
                )?;
            }
        }
        Ok(())
    }
}
