//! NRRD headers (<http://teem.sourceforge.net/nrrd/format.html>), attached (`.nrrd`) or
//! detached (`.nhdr`), with single, numbered (`fmt %d min max step [subdim]`) or `LIST`
//! data files.

use std::collections::HashMap;
use std::path::Path;

use super::layout::{self, DataFiles, Encoding, Layout, PieceSpec, Skip, HEADER_CAP};
use super::{DType, Endian, InputError, Overrides, VolumeDesc};

const SUPPORTED_TYPES: &str = "uchar/uint8 (u8), ushort/uint16 (u16), short/int16 (i16), uint/uint32 (u32), float (f32), double (f64)";

/// `Some(Some(t))`: a supported type; `Some(None)`: a valid NRRD type with no [`DType`];
/// `None`: not a NRRD type name.
fn nrrd_type(name: &str) -> Option<Option<DType>> {
    let t = match name {
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => Some(DType::U8),
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => {
            Some(DType::U16)
        }
        "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => {
            Some(DType::I16)
        }
        "uint" | "unsigned int" | "uint32" | "uint32_t" => Some(DType::U32),
        "float" => Some(DType::F32),
        "double" => Some(DType::F64),
        "signed char"
        | "int8"
        | "int8_t"
        | "int"
        | "signed int"
        | "int32"
        | "int32_t"
        | "longlong"
        | "long long"
        | "long long int"
        | "signed long long"
        | "signed long long int"
        | "int64"
        | "int64_t"
        | "ulonglong"
        | "unsigned long long"
        | "unsigned long long int"
        | "uint64"
        | "uint64_t"
        | "block" => None,
        _ => return None,
    };
    Some(t)
}

/// A header field value with the line it came from.
struct Field {
    line: usize,
    value: String,
}

/// Parses a NRRD header into a layout.
pub(crate) fn parse(path: &Path, ov: &Overrides) -> Result<Layout, InputError> {
    let head = layout::read_head(path)?;
    let herr = layout::header_error(path);
    let mut lines = layout::lines(&head);

    let magic = lines
        .next()
        .map(|l| l.text.into_owned())
        .unwrap_or_default();
    let version = magic.strip_prefix("NRRD").unwrap_or("");
    let ok_magic = matches!(
        version,
        "0001" | "0002" | "0003" | "0004" | "0005" | "00.01"
    );
    if !ok_magic {
        let shown: String = magic.chars().take(40).collect();
        return Err(herr(
            1,
            format!("expected a NRRD magic NRRD0001..NRRD0005, found {shown:?}"),
        ));
    }

    let mut fields: HashMap<String, Field> = HashMap::new();
    let mut data_offset = None;
    let mut list: Option<(usize, Option<usize>, Vec<String>)> = None;
    while let Some(line) = lines.next() {
        let t = &*line.text;
        if t.is_empty() {
            data_offset = Some(line.end);
            break;
        }
        if t.starts_with('#') {
            continue;
        }
        let Some(colon) = t.find(':') else {
            return Err(herr(
                line.no,
                format!(
                    "expected `<field>: <value>`, `<key>:=<value>` or a `#` comment, found {t:?}"
                ),
            ));
        };
        // `key:=value` lines are free-form key/value pairs (the spec's custom fields),
        // never fields, even when the key spells a field name.
        if t[colon + 1..].starts_with('=') {
            continue;
        }
        // Field names are case-insensitive and the spaces are optional ("datafile",
        // "data file"), so compare them squeezed.
        let name: String = t[..colon]
            .chars()
            .filter(|c| !c.is_whitespace())
            .flat_map(char::to_lowercase)
            .collect();
        let value = t[colon + 1..].trim().to_string();
        if name.is_empty() {
            return Err(herr(line.no, "empty field name".into()));
        }
        if let Some(prev) = fields.get(&name) {
            return Err(herr(
                line.no,
                format!(
                    "field `{}` given twice (first on line {})",
                    &t[..colon],
                    prev.line
                ),
            ));
        }
        if name == "datafile" && (value == "LIST" || value.starts_with("LIST ")) {
            let sub = value[4..].trim();
            let subdim = if sub.is_empty() {
                None
            } else {
                Some(sub.parse::<usize>().map_err(|_| {
                    herr(
                        line.no,
                        format!("`LIST {sub}`: subdimension is not a number"),
                    )
                })?)
            };
            // LIST ends the header: every following line names one data file.
            let names: Vec<String> = lines
                .by_ref()
                .map(|l| l.text.into_owned())
                .take_while(|l| !l.is_empty())
                .collect();
            list = Some((line.no, subdim, names));
            break;
        }
        fields.insert(
            name,
            Field {
                line: line.no,
                value,
            },
        );
    }
    if data_offset.is_none() && head.len() > HEADER_CAP {
        return Err(InputError::Invalid {
            path: path.to_path_buf(),
            message: format!("header is longer than {HEADER_CAP} bytes (no blank line ends it)"),
        });
    }

    let required = |name: &str, shown: &str| {
        fields.get(name).ok_or_else(|| InputError::Invalid {
            path: path.to_path_buf(),
            message: format!("missing required field `{shown}:`"),
        })
    };

    // dimension and sizes
    let dim_f = required("dimension", "dimension")?;
    let dim: usize = dim_f
        .value
        .parse()
        .ok()
        .filter(|d| (1..=16).contains(d))
        .ok_or_else(|| {
            herr(
                dim_f.line,
                format!("dimension {:?} is not an integer in 1..=16", dim_f.value),
            )
        })?;
    let sizes_f = required("sizes", "sizes")?;
    let sizes: Vec<u64> = sizes_f
        .value
        .split_whitespace()
        .map(|s| {
            s.parse::<u64>().map_err(|_| {
                herr(
                    sizes_f.line,
                    format!("size {s:?} is not a non-negative integer"),
                )
            })
        })
        .collect::<Result<_, _>>()?;
    let count_check = |f: &Field, n: usize, what: &str| {
        if n == dim {
            Ok(())
        } else {
            Err(herr(
                f.line,
                format!(
                    "{what} has {n} entries but dimension (line {}) is {dim}",
                    dim_f.line
                ),
            ))
        }
    };
    count_check(sizes_f, sizes.len(), "sizes")?;

    // type
    let type_f = required("type", "type")?;
    let type_name = type_f
        .value
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .to_ascii_lowercase();
    let header_dtype = match nrrd_type(&type_name) {
        Some(Some(t)) => Ok(t),
        _ => Err(InputError::UnsupportedType {
            path: path.to_path_buf(),
            name: type_f.value.clone(),
            line: Some(type_f.line),
            supported: SUPPORTED_TYPES,
        }),
    };
    // A --dtype flag replaces the header type, so an unusable one only matters without it.
    let dtype = match ov.dtype {
        Some(t) => t,
        None => header_dtype?,
    };

    // encoding
    let enc_f = required("encoding", "encoding")?;
    let encoding = match enc_f.value.to_ascii_lowercase().as_str() {
        "raw" => Encoding::Raw,
        "txt" | "text" | "ascii" => Encoding::Text,
        "gzip" | "gz" => Encoding::Gzip,
        "bzip2" | "bz2" => Encoding::Bzip2,
        "hex" => {
            return Err(InputError::Unsupported {
                path: path.to_path_buf(),
                message: format!(
                    "hex encoding (line {}); convert with `unu save -e raw`",
                    enc_f.line
                ),
            })
        }
        other => {
            return Err(herr(
                enc_f.line,
                format!("unknown encoding {other:?} (raw, txt, gzip, bzip2, hex)"),
            ))
        }
    };

    // endian
    let header_endian = match fields.get("endian") {
        None => None,
        Some(f) => Some(match f.value.to_ascii_lowercase().as_str() {
            "little" => Endian::Little,
            "big" => Endian::Big,
            other => {
                return Err(herr(
                    f.line,
                    format!("endian {other:?} is neither `little` nor `big`"),
                ))
            }
        }),
    };
    let endian = match ov.endian.or(header_endian) {
        Some(e) => e,
        None if dtype.size() > 1 && encoding != Encoding::Text => {
            return Err(InputError::Invalid {
                path: path.to_path_buf(),
                message: format!(
                    "missing `endian:` field, required for {dtype} {} data (or pass --endian)",
                    encoding.name()
                ),
            })
        }
        // Single bytes and text have no byte order; text is decoded in this order.
        None => Endian::Little,
    };

    // skips
    let line_skip = match fields.get("lineskip") {
        None => 0,
        Some(f) => f.value.parse::<u64>().map_err(|_| {
            herr(
                f.line,
                format!("line skip {:?} is not a non-negative integer", f.value),
            )
        })?,
    };
    let mut skip = match fields.get("byteskip") {
        None => Skip::Bytes(0),
        Some(f) => match f.value.parse::<i64>() {
            Ok(-1) => Skip::FromEnd,
            Ok(b) if b >= 0 => Skip::Bytes(b as u64),
            _ => {
                return Err(herr(
                    f.line,
                    format!("byte skip {:?} is not an integer >= -1", f.value),
                ))
            }
        },
    };
    if let Some(h) = ov.header_bytes {
        skip = Skip::Bytes(h);
    }

    // geometry
    let spacings = match fields.get("spacings") {
        None => None,
        Some(f) => {
            let v = parse_floats(&f.value).map_err(|m| herr(f.line, m))?;
            count_check(f, v.len(), "spacings")?;
            Some((f.line, v))
        }
    };
    let directions = match fields.get("spacedirections") {
        None => None,
        Some(f) => {
            let v = parse_vectors(&f.value).map_err(|m| herr(f.line, m))?;
            count_check(f, v.len(), "space directions")?;
            let lens: Vec<usize> = v.iter().flatten().map(Vec::len).collect();
            if lens.windows(2).any(|w| w[0] != w[1]) {
                return Err(herr(
                    f.line,
                    "space direction vectors have different lengths".into(),
                ));
            }
            Some((f.line, v))
        }
    };
    if let (Some((ls, _)), Some((ld, _))) = (&spacings, &directions) {
        return Err(herr(
            (*ls).max(*ld),
            format!("both `spacings:` (line {ls}) and `space directions:` (line {ld}) given; NRRD allows only one"),
        ));
    }
    let origin = match fields.get("spaceorigin") {
        None => None,
        Some(f) => {
            let v = parse_vectors(&f.value).map_err(|m| herr(f.line, m))?;
            match v.as_slice() {
                [Some(o)] => Some(o.clone()),
                _ => {
                    return Err(herr(
                        f.line,
                        "space origin must be one vector like (0,0,0)".into(),
                    ))
                }
            }
        }
    };
    let kinds: Option<Vec<String>> = match fields.get("kinds") {
        None => None,
        Some(f) => {
            let k: Vec<String> = f
                .value
                .split_whitespace()
                .map(str::to_ascii_lowercase)
                .collect();
            count_check(f, k.len(), "kinds")?;
            Some(k)
        }
    };

    // Axes that are not space (a `none` direction, or a non-domain kind) go first when a
    // >3-D volume has size-1 axes to drop.
    let nonspatial: Vec<bool> = (0..dim)
        .map(|a| {
            let no_dir = directions.as_ref().is_some_and(|(_, d)| d[a].is_none());
            let odd_kind = kinds
                .as_ref()
                .is_some_and(|k| !matches!(k[a].as_str(), "domain" | "space" | "time"));
            no_dir || odd_kind
        })
        .collect();
    // With --time the last axis is a series of volumes: its errors stand even with --dims.
    let (axes, step) = match layout::series_to_3d(path, &sizes, &nonspatial, ov.record) {
        Ok((a, s)) => (Ok(a), s),
        Err(e) if ov.record.is_some() => return Err(e),
        Err(e) => (Err(e), None),
    };
    // The header's spacing, unless --spacing replaces it (then its values do not matter).
    let spacing_line = spacings
        .as_ref()
        .map(|s| s.0)
        .or(directions.as_ref().map(|d| d.0));
    let header_spacing = |axes: &layout::Axes3| -> Result<Option<[f64; 3]>, InputError> {
        match per_axis_spacing(&spacings, &directions).filter(|_| ov.spacing.is_none()) {
            None => Ok(None),
            Some(s) => layout::spacing_3d(axes, &s)
                .map(Some)
                .map_err(|m| herr(spacing_line.unwrap_or(0), m)),
        }
    };
    let (dims, header_spacing) = match (ov.dims, axes) {
        (Some(d), Ok(axes)) => (d, header_spacing(&axes)?),
        (Some(d), Err(_)) => (d, None),
        (None, Ok(axes)) => (axes.dims, header_spacing(&axes)?),
        (None, Err(e)) => return Err(e),
    };
    let origin = origin.and_then(|o| match o.as_slice() {
        [a, b, c] => Some([*a, *b, *c]),
        [a, b] => Some([*a, *b, 0.0]),
        _ => None,
    });
    let origin = origin.filter(|o| o.iter().all(|v| v.is_finite()));

    // data files
    let (files, files_line) = match (list, fields.get("datafile")) {
        (Some((line, subdim, names)), _) => (DataFiles::Many { names, subdim }, line),
        (None, None) => (DataFiles::Attached, 0),
        (None, Some(f)) => match layout::parse_pattern(&f.value) {
            Some(Ok(many)) => (many, f.line),
            Some(Err(m)) => return Err(herr(f.line, m)),
            None => (DataFiles::Single(f.value.clone()), f.line),
        },
    };
    let piece = |p: std::path::PathBuf, base: u64| PieceSpec {
        path: p,
        base,
        line_skip,
        skip,
    };
    let mut pieces = match files {
        DataFiles::Attached => {
            let base = data_offset.ok_or_else(|| InputError::Invalid {
                path: path.to_path_buf(),
                message:
                    "no `data file:` field and no blank line ending the header, so there is no data"
                        .into(),
            })?;
            vec![piece(path.to_path_buf(), base)]
        }
        DataFiles::Single(name) => vec![piece(layout::resolve(path, &name), 0)],
        DataFiles::Many { names, subdim } => {
            layout::many_files(path, &names, subdim, &sizes, ov.dims.map(|_| dims))
                .map_err(|m| herr(files_line, m))?
                .into_iter()
                .map(|p| piece(p, 0))
                .collect()
        }
    };

    if let Some(s) = step {
        layout::skip_steps(path, encoding, &mut pieces, s, dtype)?;
    }
    let mut notes = Vec::new();
    if let Some((line, d)) = &directions {
        let spatial: Vec<&Vec<f64>> = d.iter().flatten().collect();
        if !super::along_axes(&spatial) {
            notes.push(format!(
                "{}: line {line}: `space directions` are not along the axes (a rotated, flipped \
                 or sheared grid): only their lengths are used, as the spacing, and the voxels \
                 keep the file's order, so the volume is not rotated",
                path.display()
            ));
        }
    }

    Ok(Layout {
        desc: VolumeDesc {
            dims,
            dtype,
            endian,
            spacing: ov.spacing.or(header_spacing),
            origin,
            format: "nrrd",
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

/// Per-axis spacing from `spacings` or the lengths of `space directions` (NaN: unknown).
fn per_axis_spacing(
    spacings: &Option<(usize, Vec<f64>)>,
    directions: &Option<(usize, Vec<Option<Vec<f64>>>)>,
) -> Option<Vec<f64>> {
    if let Some((_, s)) = spacings {
        return Some(s.clone());
    }
    let (_, d) = directions.as_ref()?;
    Some(
        d.iter()
            .map(|v| match v {
                Some(v) => v.iter().map(|c| c * c).sum::<f64>().sqrt(),
                None => f64::NAN,
            })
            .collect(),
    )
}

fn parse_float(s: &str) -> Result<f64, String> {
    s.parse::<f64>()
        .map_err(|_| format!("{s:?} is not a number"))
}

fn parse_floats(s: &str) -> Result<Vec<f64>, String> {
    s.split_whitespace().map(parse_float).collect()
}

/// Parses `(a,b,c) none (d,e,f) ...`; `none` gives `None`.
fn parse_vectors(s: &str) -> Result<Vec<Option<Vec<f64>>>, String> {
    let mut out = Vec::new();
    let mut rest = s.trim_start();
    while !rest.is_empty() {
        if let Some(r) = rest.strip_prefix("none") {
            out.push(None);
            rest = r.trim_start();
        } else if let Some(r) = rest.strip_prefix('(') {
            let close = r
                .find(')')
                .ok_or_else(|| format!("unclosed vector in {s:?}"))?;
            let v = r[..close]
                .split(',')
                .map(|c| parse_float(c.trim()))
                .collect::<Result<Vec<_>, _>>()?;
            out.push(Some(v));
            rest = r[close + 1..].trim_start();
        } else {
            return Err(format!(
                "expected a vector like (1,0,0) or `none`, found {rest:?}"
            ));
        }
    }
    Ok(out)
}
