//! MetaImage (ITK/VTK MetaIO) headers: `.mhd` with a separate data file, `.mha` with
//! `ElementDataFile = LOCAL`.

use std::collections::HashMap;
use std::path::Path;

use super::layout::{self, DataFiles, Encoding, Layout, PieceSpec, Skip, HEADER_CAP};
use super::{DType, Endian, InputError, Overrides, VolumeDesc};

const SUPPORTED_TYPES: &str = "MET_UCHAR (u8), MET_USHORT (u16), MET_SHORT (i16), MET_UINT (u32), MET_FLOAT (f32), MET_DOUBLE (f64)";

fn met_type(name: &str) -> Option<DType> {
    Some(match name {
        "MET_UCHAR" => DType::U8,
        "MET_USHORT" => DType::U16,
        "MET_SHORT" => DType::I16,
        "MET_UINT" => DType::U32,
        "MET_FLOAT" => DType::F32,
        "MET_DOUBLE" => DType::F64,
        _ => return None,
    })
}

struct Field {
    line: usize,
    value: String,
}

/// Parses a MetaImage header into a layout.
pub(crate) fn parse(path: &Path, ov: &Overrides) -> Result<Layout, InputError> {
    let head = layout::read_head(path)?;
    let herr = layout::header_error(path);
    let mut lines = layout::lines(&head);

    let mut fields: HashMap<String, Field> = HashMap::new();
    // (line, value, offset just past the line, LIST names)
    let mut data: Option<(usize, String, u64, Vec<String>)> = None;
    while let Some(line) = lines.next() {
        let t = line.text.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let Some(eq) = t.find('=') else {
            return Err(herr(
                line.no,
                format!("expected `Key = Value`, found {t:?}"),
            ));
        };
        let key = t[..eq].trim();
        let value = t[eq + 1..].trim().to_string();
        let lower = key.to_ascii_lowercase();
        if key.is_empty() {
            return Err(herr(line.no, "empty key".into()));
        }
        if let Some(prev) = fields.get(&lower) {
            return Err(herr(
                line.no,
                format!("`{key}` given twice (first on line {})", prev.line),
            ));
        }
        if lower == "elementdatafile" {
            // ElementDataFile is always the last key: LOCAL data starts on the next byte,
            // a LIST continues with one file name per line.
            let names = if value == "LIST" || value.starts_with("LIST ") {
                lines
                    .by_ref()
                    .map(|l| l.text.trim().to_string())
                    .take_while(|l| !l.is_empty())
                    .collect()
            } else {
                Vec::new()
            };
            data = Some((line.no, value, line.end, names));
            break;
        }
        fields.insert(
            lower,
            Field {
                line: line.no,
                value,
            },
        );
    }
    let Some((data_line, data_value, data_offset, list_names)) = data else {
        let message = if head.len() > HEADER_CAP {
            format!("no `ElementDataFile` within the first {HEADER_CAP} bytes")
        } else {
            "missing required key `ElementDataFile`".to_string()
        };
        return Err(InputError::Invalid {
            path: path.to_path_buf(),
            message,
        });
    };

    let required = |name: &str, shown: &str| {
        fields.get(name).ok_or_else(|| InputError::Invalid {
            path: path.to_path_buf(),
            message: format!("missing required key `{shown}`"),
        })
    };
    let boolean = |name: &str| -> Result<Option<(usize, bool)>, InputError> {
        match fields.get(name) {
            None => Ok(None),
            Some(f) => match f.value.to_ascii_lowercase().as_str() {
                "true" | "t" | "1" | "yes" => Ok(Some((f.line, true))),
                "false" | "f" | "0" | "no" => Ok(Some((f.line, false))),
                _ => Err(herr(f.line, format!("{:?} is not True or False", f.value))),
            },
        }
    };

    if let Some(f) = fields.get("objecttype") {
        if !f.value.eq_ignore_ascii_case("image") {
            return Err(InputError::Unsupported {
                path: path.to_path_buf(),
                message: format!(
                    "ObjectType = {} (line {}); only Image is a volume",
                    f.value, f.line
                ),
            });
        }
    }
    let nd_f = required("ndims", "NDims")?;
    let ndims: usize = nd_f
        .value
        .parse()
        .ok()
        .filter(|d| (1..=16).contains(d))
        .ok_or_else(|| {
            herr(
                nd_f.line,
                format!("NDims {:?} is not an integer in 1..=16", nd_f.value),
            )
        })?;
    let count_check = |f: &Field, n: usize, what: &str| {
        if n == ndims {
            Ok(())
        } else {
            Err(herr(
                f.line,
                format!(
                    "{what} has {n} entries but NDims (line {}) is {ndims}",
                    nd_f.line
                ),
            ))
        }
    };
    let ds_f = required("dimsize", "DimSize")?;
    let sizes: Vec<u64> = ds_f
        .value
        .split_whitespace()
        .map(|s| {
            s.parse::<u64>().map_err(|_| {
                herr(
                    ds_f.line,
                    format!("size {s:?} is not a non-negative integer"),
                )
            })
        })
        .collect::<Result<_, _>>()?;
    count_check(ds_f, sizes.len(), "DimSize")?;
    if let Some(f) = fields.get("elementnumberofchannels") {
        if f.value != "1" {
            return Err(InputError::Unsupported {
                path: path.to_path_buf(),
                message: format!(
                    "ElementNumberOfChannels = {} (line {}); only scalar volumes can be ingested",
                    f.value, f.line
                ),
            });
        }
    }

    let et_f = required("elementtype", "ElementType")?;
    let dtype = match (ov.dtype, met_type(&et_f.value.to_ascii_uppercase())) {
        (Some(t), _) => t,
        (None, Some(t)) => t,
        (None, None) => {
            return Err(InputError::UnsupportedType {
                path: path.to_path_buf(),
                name: et_f.value.clone(),
                line: Some(et_f.line),
                supported: SUPPORTED_TYPES,
            })
        }
    };

    // Writers use either key (ITK: BinaryDataByteOrderMSB, VTK: ElementByteOrderMSB).
    let mut msb: Option<(usize, bool)> = None;
    for key in [
        "elementbyteordermsb",
        "binarydatabyteordermsb",
        "byteordermsb",
    ] {
        if let Some((line, v)) = boolean(key)? {
            if let Some((l0, v0)) = msb {
                if v0 != v {
                    return Err(herr(line, format!("byte order contradicts line {l0}")));
                }
            }
            msb = Some((line, v));
        }
    }
    let endian = ov.endian.unwrap_or(match msb {
        Some((_, true)) => Endian::Big,
        _ => Endian::Little,
    });

    let binary = boolean("binarydata")?.is_none_or(|(_, b)| b);
    let compressed = boolean("compresseddata")?;
    let encoding = match (binary, compressed) {
        (true, Some((_, true))) => Encoding::Zlib,
        (true, _) => Encoding::Raw,
        (false, Some((line, true))) => {
            return Err(herr(line, "CompressedData with BinaryData = False".into()))
        }
        (false, _) => Encoding::Text,
    };
    // CompressedDataSize is deliberately ignored: writers get it wrong (vtk frogtissue says
    // 260020 for a 262087-byte stream), and the zlib stream marks its own end.

    let mut skip = match fields.get("headersize") {
        None => Skip::Bytes(0),
        Some(f) => match f.value.parse::<i64>() {
            Ok(-1) if encoding == Encoding::Zlib => {
                return Err(InputError::Unsupported {
                    path: path.to_path_buf(),
                    message: format!("HeaderSize = -1 with CompressedData (line {})", f.line),
                })
            }
            Ok(-1) => Skip::FromEnd,
            Ok(b) if b >= 0 => Skip::Bytes(b as u64),
            _ => {
                return Err(herr(
                    f.line,
                    format!("HeaderSize {:?} is not an integer >= -1", f.value),
                ))
            }
        },
    };
    if let Some(h) = ov.header_bytes {
        skip = Skip::Bytes(h);
    }

    let floats = |f: &Field, what: &str| -> Result<Vec<f64>, InputError> {
        let v = f
            .value
            .split_whitespace()
            .map(|s| {
                s.parse::<f64>()
                    .map_err(|_| herr(f.line, format!("{what}: {s:?} is not a number")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        count_check(f, v.len(), what)?;
        Ok(v)
    };
    let spacing_f = fields.get("elementspacing").map(|f| (f, "ElementSpacing"));
    let spacing_f = spacing_f.or_else(|| fields.get("elementsize").map(|f| (f, "ElementSize")));
    let per_axis = spacing_f.map(|(f, what)| floats(f, what)).transpose()?;
    let mut origin: Option<(usize, Vec<f64>)> = None;
    for (key, shown) in [
        ("offset", "Offset"),
        ("origin", "Origin"),
        ("position", "Position"),
    ] {
        if let Some(f) = fields.get(key) {
            let v = floats(f, shown)?;
            if let Some((l0, o)) = &origin {
                if *o != v {
                    return Err(herr(
                        f.line,
                        format!("{shown} contradicts the origin on line {l0}"),
                    ));
                }
            }
            origin = Some((f.line, v));
        }
    }

    // With --time the last axis is a series of volumes: its errors stand even with --dims.
    let (axes, step) = match layout::series_to_3d(path, &sizes, &[], ov.record) {
        Ok((a, s)) => (Ok(a), s),
        Err(e) if ov.record.is_some() => return Err(e),
        Err(e) => (Err(e), None),
    };
    // The header's spacing, unless --spacing replaces it (then its values do not matter).
    let header_spacing = |axes: &layout::Axes3| -> Result<Option<[f64; 3]>, InputError> {
        match per_axis.as_ref().filter(|_| ov.spacing.is_none()) {
            None => Ok(None),
            Some(s) => layout::spacing_3d(axes, s)
                .map(Some)
                .map_err(|m| herr(spacing_f.map_or(0, |(f, _)| f.line), m)),
        }
    };
    let (dims, header_spacing) = match (ov.dims, axes) {
        (Some(d), Ok(axes)) => (d, header_spacing(&axes)?),
        (Some(d), Err(_)) => (d, None),
        (None, Ok(axes)) => (axes.dims, header_spacing(&axes)?),
        (None, Err(e)) => return Err(e),
    };
    let origin = origin.and_then(|(_, o)| match o.as_slice() {
        [a, b] => Some([*a, *b, 0.0]),
        [a, b, c, ..] => Some([*a, *b, *c]),
        _ => None,
    });
    let origin = origin.filter(|o| o.iter().all(|v| v.is_finite()));

    let files = if data_value.eq_ignore_ascii_case("LOCAL") {
        DataFiles::Attached
    } else if data_value == "LIST" || data_value.starts_with("LIST ") {
        let sub = data_value[4..].trim();
        let subdim = if sub.is_empty() {
            None
        } else {
            // MetaIO writes "LIST 2D" as well as "LIST 2".
            let digits = sub.trim_end_matches(['D', 'd']);
            Some(
                digits
                    .parse::<usize>()
                    .map_err(|_| herr(data_line, format!("`LIST {sub}`: bad slab dimension")))?,
            )
        };
        DataFiles::Many {
            names: list_names,
            subdim,
        }
    } else {
        match layout::parse_pattern(&data_value) {
            Some(Ok(many)) => many,
            Some(Err(m)) => return Err(herr(data_line, m)),
            None => DataFiles::Single(data_value.clone()),
        }
    };
    let piece = |p: std::path::PathBuf, base: u64| PieceSpec {
        path: p,
        base,
        line_skip: 0,
        skip,
    };
    let mut pieces = match files {
        DataFiles::Attached => vec![piece(path.to_path_buf(), data_offset)],
        DataFiles::Single(name) => vec![piece(layout::resolve(path, &name), 0)],
        DataFiles::Many { names, subdim } => {
            layout::many_files(path, &names, subdim, &sizes, ov.dims.map(|_| dims))
                .map_err(|m| herr(data_line, m))?
                .into_iter()
                .map(|p| piece(p, 0))
                .collect()
        }
    };

    // MetaIO's direction cosines, under any of its three names. Only the identity describes
    // what volt makes of the file (voxels in file order, spacing along x, y, z).
    if let Some(s) = step {
        layout::skip_steps(path, encoding, &mut pieces, s, dtype)?;
    }
    let mut notes = Vec::new();
    for (key, shown) in [
        ("transformmatrix", "TransformMatrix"),
        ("rotation", "Rotation"),
        ("orientation", "Orientation"),
    ] {
        if let Some(f) = fields.get(key) {
            let v: Vec<f64> = f
                .value
                .split_whitespace()
                .map(|s| s.parse::<f64>().unwrap_or(f64::NAN))
                .collect();
            let rows: Vec<&[f64]> = v.chunks(ndims).collect();
            if v.len() != ndims * ndims || !super::along_axes(&rows) {
                notes.push(format!(
                    "{}: line {}: `{shown}` is not the {ndims} × {ndims} identity (a rotated or \
                     flipped grid): it is not applied; the voxels keep the file's order, so the \
                     volume is not rotated",
                    path.display(),
                    f.line
                ));
            }
        }
    }

    Ok(Layout {
        desc: VolumeDesc {
            dims,
            dtype,
            endian,
            spacing: ov.spacing.or(header_spacing),
            origin,
            format: "metaimage",
            source_name: path.display().to_string(),
            source_size: 0,
            notes,
        },
        encoding,
        pieces,
        header: path.to_path_buf(),
        // The later time steps follow the chosen one.
        exact_size: (ov.dims.is_some() || ov.dtype.is_some()) && step.is_none(),
        // Later steps follow the chosen one, unless it is the last (then the stream ends).
        series: step.is_some_and(|s| s.later),
    })
}
