//! Legacy VTK files (`.vtk`, "# vtk DataFile Version …") of `DATASET STRUCTURED_POINTS`: the
//! regular grids ParaView and VTK write and many test volumes ship as. The first `SCALARS`
//! array of the `POINT_DATA` is the volume; `BINARY` data is big-endian, as the format defines.

use std::path::Path;

use super::layout::{self, Encoding, Layout, PieceSpec, Skip, HEADER_CAP};
use super::{DType, Endian, InputError, Overrides, VolumeDesc};

const SUPPORTED_TYPES: &str = "unsigned_char (u8), unsigned_short (u16), short (i16), \
                               unsigned_int (u32), float (f32), double (f64)";

fn vtk_type(name: &str) -> Option<DType> {
    Some(match name {
        "unsigned_char" => DType::U8,
        "unsigned_short" => DType::U16,
        "short" => DType::I16,
        "unsigned_int" => DType::U32,
        "float" => DType::F32,
        "double" => DType::F64,
        _ => return None,
    })
}

/// Whether `head` starts like a legacy VTK file.
pub(crate) fn has_magic(head: &[u8]) -> bool {
    head.len() >= 14 && head[..14].eq_ignore_ascii_case(b"# vtk DataFile")
}

/// Parses a legacy VTK header into a layout.
pub(crate) fn parse(path: &Path, ov: &Overrides) -> Result<Layout, InputError> {
    if ov.record.is_some() {
        return Err(InputError::Invalid {
            path: path.to_path_buf(),
            message: "--time applies to NetCDF, NRRD and MetaImage input and to raw files of \
                      several volumes, not to VTK"
                .into(),
        });
    }
    let head = layout::read_head(path)?;
    let herr = layout::header_error(path);
    let unsupported = |line: usize, what: String| InputError::Unsupported {
        path: path.to_path_buf(),
        message: format!("{what} (line {line})"),
    };
    let mut lines = layout::lines(&head);
    let magic = lines.next();
    if !magic.as_ref().is_some_and(|l| has_magic(l.text.as_bytes())) {
        return Err(herr(1, "expected `# vtk DataFile Version …`".into()));
    }
    // Line 2 is a free-text title (it may read "BINARY" or be empty); then, after any blank
    // lines (VTK reads a token), the encoding.
    let _title = lines.next();
    let enc_line = lines
        .by_ref()
        .find(|l| !l.text.trim().is_empty())
        .ok_or_else(|| herr(3, "missing the ASCII or BINARY line".into()))?;
    let encoding = match enc_line.text.trim().to_ascii_uppercase().as_str() {
        "BINARY" => Encoding::Raw,
        "ASCII" => Encoding::Text,
        other => {
            return Err(herr(
                enc_line.no,
                format!("expected ASCII or BINARY, found {other:?}"),
            ))
        }
    };

    // The dataset's keywords, in any order, up to the point data's first array.
    let mut dataset = false;
    let mut dims: Option<(usize, [u64; 3])> = None;
    let mut spacing: Option<(usize, [f64; 3])> = None;
    let mut origin: Option<[f64; 3]> = None;
    let mut points: Option<(usize, u64)> = None;
    let mut scalars: Option<DType> = None;
    let mut data_offset = None;
    let numbers = |no: usize, key: &str, rest: &[&str]| -> Result<[f64; 3], InputError> {
        let v: Vec<f64> = rest
            .iter()
            .map(|s| s.parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| herr(no, format!("{key}: {:?} are not numbers", rest.join(" "))))?;
        match v[..] {
            [a, b, c] if v.iter().all(|x| x.is_finite()) => Ok([a, b, c]),
            _ => Err(herr(
                no,
                format!(
                    "{key} needs three finite numbers, found {:?}",
                    rest.join(" ")
                ),
            )),
        }
    };
    for line in lines.by_ref() {
        let words: Vec<&str> = line.text.split_whitespace().collect();
        let Some((key, rest)) = words.split_first() else {
            continue;
        };
        let key = key.to_ascii_uppercase();
        let no = line.no;
        if scalars.is_some() {
            // LOOKUP_TABLE is optional; without it the data starts on this line.
            if key == "LOOKUP_TABLE" {
                data_offset = Some(line.end);
            }
            break;
        }
        match key.as_str() {
            "DATASET" => {
                let kind = rest.first().map(|s| s.to_ascii_uppercase());
                if kind.as_deref() != Some("STRUCTURED_POINTS") {
                    return Err(unsupported(
                        no,
                        format!(
                            "DATASET {}: only STRUCTURED_POINTS is a regular volume",
                            rest.join(" ")
                        ),
                    ));
                }
                dataset = true;
            }
            "DIMENSIONS" => {
                let d: Vec<u64> = rest
                    .iter()
                    .map(|s| s.parse::<u64>())
                    .collect::<Result<_, _>>()
                    .map_err(|_| {
                        herr(no, format!("DIMENSIONS {:?} are not integers", rest.join(" ")))
                    })?;
                match d[..] {
                    [x, y, z] => dims = Some((no, [x, y, z])),
                    _ => return Err(herr(no, "DIMENSIONS needs three integers".into())),
                }
            }
            "SPACING" | "ASPECT_RATIO" => {
                let s = numbers(no, &key, rest)?;
                if s.iter().any(|v| *v <= 0.0) {
                    return Err(unsupported(
                        no,
                        format!("{key} {s:?}: a spacing must be positive (flipped axes are not read)"),
                    ));
                }
                spacing = Some((no, s));
            }
            "ORIGIN" => origin = Some(numbers(no, &key, rest)?),
            "POINT_DATA" => {
                let n = rest
                    .first()
                    .and_then(|s| s.parse::<u64>().ok())
                    .ok_or_else(|| herr(no, "POINT_DATA needs a point count".into()))?;
                points = Some((no, n));
            }
            "CELL_DATA" if points.is_none() => {
                return Err(unsupported(
                    no,
                    "CELL_DATA: only point data is a volume of DIMENSIONS voxels".into(),
                ))
            }
            "SCALARS" if points.is_some() => {
                let (ty, comps) = match rest {
                    [_name, ty] => (ty, 1),
                    [_name, ty, n] => (
                        ty,
                        n.parse::<u64>()
                            .map_err(|_| herr(no, format!("component count {n:?}")))?,
                    ),
                    _ => return Err(herr(no, "expected `SCALARS name type [components]`".into())),
                };
                if comps != 1 {
                    return Err(unsupported(
                        no,
                        format!("SCALARS of {comps} components; only scalar volumes can be ingested"),
                    ));
                }
                let dtype = match (ov.dtype, vtk_type(&ty.to_ascii_lowercase())) {
                    (Some(t), _) | (None, Some(t)) => t,
                    (None, None) => {
                        return Err(InputError::UnsupportedType {
                            path: path.to_path_buf(),
                            name: ty.to_string(),
                            line: Some(no),
                            supported: SUPPORTED_TYPES,
                        })
                    }
                };
                scalars = Some(dtype);
                data_offset = Some(line.end);
            }
            k if points.is_some() => {
                return Err(unsupported(
                    no,
                    format!("{k} before any SCALARS: the volume is the point data's first SCALARS array"),
                ))
            }
            _ => {
                return Err(herr(
                    no,
                    format!("unexpected {key:?} (expected DATASET, DIMENSIONS, SPACING, ORIGIN or POINT_DATA)"),
                ))
            }
        }
    }
    let missing = |what: &str| {
        let message = if head.len() > HEADER_CAP {
            format!("no {what} within the first {HEADER_CAP} bytes")
        } else {
            format!("missing {what}")
        };
        InputError::Invalid {
            path: path.to_path_buf(),
            message,
        }
    };
    if !dataset {
        return Err(missing("`DATASET STRUCTURED_POINTS`"));
    }
    let (dims_line, file_dims) = dims.ok_or_else(|| missing("`DIMENSIONS`"))?;
    let (points_line, n) = points.ok_or_else(|| missing("`POINT_DATA`"))?;
    let dtype = scalars.ok_or_else(|| missing("a `SCALARS` array of the point data"))?;
    let data_offset = data_offset.ok_or_else(|| missing("the data after `SCALARS`"))?;
    let voxels = file_dims.iter().try_fold(1u64, |a, &d| a.checked_mul(d));
    if voxels != Some(n) {
        return Err(herr(
            points_line,
            format!(
                "POINT_DATA {n} is not the {} points of DIMENSIONS {} {} {} (line {dims_line})",
                voxels.map_or("overflowing".to_string(), |v| v.to_string()),
                file_dims[0],
                file_dims[1],
                file_dims[2],
            ),
        ));
    }
    Ok(Layout {
        desc: VolumeDesc {
            dims: ov.dims.unwrap_or(file_dims),
            dtype,
            endian: ov.endian.unwrap_or(Endian::Big),
            spacing: ov.spacing.or(spacing.map(|(_, s)| s)),
            origin,
            format: "vtk",
            source_name: path.display().to_string(),
            source_size: 0,
            notes: Vec::new(),
        },
        encoding,
        pieces: vec![PieceSpec {
            path: path.to_path_buf(),
            // --header-bytes: where the voxels start, counted from the start of the file.
            base: ov.header_bytes.unwrap_or(data_offset),
            line_skip: 0,
            skip: Skip::Bytes(0),
        }],
        header: path.to_path_buf(),
        // Writers end the data with a newline, and later arrays may follow the first (also
        // in ASCII files, whose stream then goes on after the voxels).
        exact_size: ov.dims.is_some() || ov.dtype.is_some(),
        series: true,
    })
}
