//! VTK XML image data (`.vti`, `<VTKFile type="ImageData">`): what ParaView's "Save Data" and
//! VTK's `vtkXMLImageDataWriter` write for a regular grid. The point data's `Scalars` array
//! (else its first array) is the volume, stored in any of the writer's modes:
//!
//! * appended raw (`<AppendedData encoding="raw">`, ParaView's default): each array is a
//!   `header_type` byte count, then the values, or, with `compressor="vtkZLibDataCompressor"`,
//!   a block table (block count, block size, last block's size, each block's compressed size)
//!   and the zlib-compressed blocks. Uncompressed arrays are read in place by offset, like raw
//!   files: out of core at any size; compressed ones are inflated block by block, forward;
//! * base64 (`format="binary"` inline, or appended with `encoding="base64"`): the same bytes
//!   base64-encoded, the block table encoded on its own when compressed;
//! * `format="ascii"`: numbers between the tags.
//!
//! A `.pvti` (`<VTKFile type="PImageData">`) is parsed here into its list of pieces
//! ([`ParallelSpec`]), which pvti.rs reads as one volume; a file of one piece of a larger image
//! (a `.pvti` set's piece files) opened alone is read as the piece's own volume, placed by its
//! extent. Refused by name: other dataset types, several pieces in one file, cell data only,
//! vector arrays, LZ4/LZMA compression, and types volt does not store.

use std::fs::File;
use std::io::{self, BufRead, BufReader, Read, Seek, SeekFrom};
use std::path::Path;

use super::layout::{self, Encoding, Layout, PieceSpec, Skip};
use super::{DType, Endian, InputError, Overrides, VolumeDesc};

const SUPPORTED_TYPES: &str = "UInt8 (u8), UInt16 (u16), Int16 (i16), UInt32 (u32), \
                               Float32 (f32), Float64 (f64)";

/// Longest tag read (attributes included): real ones are well under a kilobyte.
const TAG_CAP: usize = 1 << 16;
/// Largest uncompressed block accepted (VTK writes 32 KiB blocks; 1 MiB is common elsewhere).
const BLOCK_CAP: u64 = 256 << 20;

/// How one array's bytes are stored, for the decoder (`Encoding::VtkXml`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct VtkArray {
    /// Base64 text rather than bytes.
    pub base64: bool,
    /// zlib blocks behind a block table (else: a byte count, then the values).
    pub compressed: bool,
    /// `header_type="UInt64"` (else UInt32).
    pub header64: bool,
    /// The file's `byte_order`, which the header integers follow too.
    pub endian: Endian,
}

impl VtkArray {
    pub(crate) fn name(self) -> &'static str {
        match (self.base64, self.compressed) {
            (false, true) => "VTK zlib blocks",
            (true, true) => "VTK base64 zlib blocks",
            (true, false) => "VTK base64",
            (false, false) => "VTK raw",
        }
    }

    fn header_bytes(self) -> u64 {
        if self.header64 {
            8
        } else {
            4
        }
    }
}

fn vti_type(name: &str) -> Option<DType> {
    Some(match name {
        "UInt8" => DType::U8,
        "UInt16" => DType::U16,
        "Int16" => DType::I16,
        "UInt32" => DType::U32,
        "Float32" => DType::F32,
        "Float64" => DType::F64,
        _ => return None,
    })
}

/// Whether `head` starts like a VTK XML file: `<VTKFile` first, after an optional byte-order
/// mark, XML declaration, comments, a DOCTYPE and whitespace.
pub(crate) fn has_magic(head: &[u8]) -> bool {
    let mut s = head.strip_prefix(b"\xef\xbb\xbf").unwrap_or(head);
    loop {
        let t = s.trim_ascii_start();
        if t.starts_with(b"<VTKFile") {
            return true;
        }
        let close: &[u8] = if t.starts_with(b"<?") {
            b"?>"
        } else if t.starts_with(b"<!--") {
            b"-->"
        } else if t.starts_with(b"<!") {
            b">"
        } else {
            return false;
        };
        match t.windows(close.len()).position(|w| w == close) {
            Some(i) => s = &t[i + close.len()..],
            None => return false,
        }
    }
}

/// One XML tag as the scanner saw it.
struct Tag {
    name: String,
    attrs: Vec<(String, String)>,
    /// `</name>`
    closing: bool,
    /// `<name … />`
    empty: bool,
    /// Line of the `<`, 1-based.
    line: usize,
    /// File offset just past the `>`.
    after: u64,
}

impl Tag {
    fn attr(&self, key: &str) -> Option<&str> {
        self.attrs
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }
}

fn read_err(path: &Path, source: io::Error) -> InputError {
    InputError::Io {
        path: path.to_path_buf(),
        action: "cannot read",
        source,
    }
}

/// Reads tags forward through the file, skipping text (inline arrays included) between them.
struct Scanner<'p> {
    path: &'p Path,
    r: BufReader<File>,
    pos: u64,
    line: usize,
}

impl<'p> Scanner<'p> {
    fn err(&self, line: usize, message: String) -> InputError {
        InputError::Header {
            path: self.path.to_path_buf(),
            line,
            message,
        }
    }

    /// The next byte, None at the end of the file.
    fn byte(&mut self) -> Result<Option<u8>, InputError> {
        let b = {
            let path = self.path;
            let buf = self.r.fill_buf().map_err(|e| read_err(path, e))?;
            match buf.first() {
                Some(&b) => b,
                None => return Ok(None),
            }
        };
        self.r.consume(1);
        self.pos += 1;
        if b == b'\n' {
            self.line += 1;
        }
        Ok(Some(b))
    }

    /// Skips whitespace and returns the byte after it, not consumed; None at the end.
    fn peek_past_space(&mut self) -> Result<Option<u8>, InputError> {
        loop {
            let (used, found, lines) = {
                let path = self.path;
                let buf = self.r.fill_buf().map_err(|e| read_err(path, e))?;
                if buf.is_empty() {
                    return Ok(None);
                }
                match buf.iter().position(|b| !b.is_ascii_whitespace()) {
                    Some(i) => (
                        i,
                        Some(buf[i]),
                        buf[..i].iter().filter(|&&b| b == b'\n').count(),
                    ),
                    None => (buf.len(), None, buf.iter().filter(|&&b| b == b'\n').count()),
                }
            };
            self.r.consume(used);
            self.pos += used as u64;
            self.line += lines;
            if found.is_some() {
                return Ok(found);
            }
        }
    }

    /// Skips to just past the next `<`; false at the end of the file.
    fn skip_text(&mut self) -> Result<bool, InputError> {
        loop {
            let (used, found, lines) = {
                let path = self.path;
                let buf = self.r.fill_buf().map_err(|e| read_err(path, e))?;
                if buf.is_empty() {
                    return Ok(false);
                }
                match buf.iter().position(|&b| b == b'<') {
                    Some(i) => (
                        i + 1,
                        true,
                        buf[..i].iter().filter(|&&b| b == b'\n').count(),
                    ),
                    None => (
                        buf.len(),
                        false,
                        buf.iter().filter(|&&b| b == b'\n').count(),
                    ),
                }
            };
            self.r.consume(used);
            self.pos += used as u64;
            self.line += lines;
            if found {
                return Ok(true);
            }
        }
    }

    /// Reads until `end` has been consumed (a comment's `-->`, a declaration's `?>`).
    fn skip_past(&mut self, end: &[u8], line: usize) -> Result<(), InputError> {
        let mut tail: Vec<u8> = Vec::with_capacity(end.len());
        loop {
            let b = self.byte()?.ok_or_else(|| {
                self.err(
                    line,
                    format!("unterminated markup: no {:?}", String::from_utf8_lossy(end)),
                )
            })?;
            if tail.len() == end.len() {
                tail.remove(0);
            }
            tail.push(b);
            if tail == end {
                return Ok(());
            }
        }
    }

    /// The next element tag (comments, declarations and text skipped); None at the end.
    fn next_tag(&mut self) -> Result<Option<Tag>, InputError> {
        loop {
            if !self.skip_text()? {
                return Ok(None);
            }
            let line = self.line;
            let mut raw = Vec::new();
            loop {
                let b = self.byte()?.ok_or_else(|| {
                    self.err(line, "unterminated tag at the end of the file".into())
                })?;
                if raw.is_empty() && b == b'!' {
                    // A comment, else a declaration (`<!DOCTYPE …>`).
                    if self.byte()? == Some(b'-') {
                        self.skip_past(b"-->", line)?;
                    } else {
                        self.skip_past(b">", line)?;
                    }
                    break;
                }
                if raw.is_empty() && b == b'?' {
                    self.skip_past(b"?>", line)?;
                    break;
                }
                if b == b'>' {
                    return parse_tag(&raw, line, self.pos)
                        .map(Some)
                        .map_err(|m| self.err(line, m));
                }
                raw.push(b);
                if raw.len() > TAG_CAP {
                    return Err(self.err(line, format!("a tag longer than {TAG_CAP} bytes")));
                }
            }
        }
    }
}

fn parse_tag(raw: &[u8], line: usize, after: u64) -> Result<Tag, String> {
    let text = std::str::from_utf8(raw).map_err(|_| "a tag that is not UTF-8".to_string())?;
    let (closing, text) = match text.strip_prefix('/') {
        Some(t) => (true, t),
        None => (false, text),
    };
    let (empty, text) = match text.trim_end().strip_suffix('/') {
        Some(t) => (true, t),
        None => (false, text),
    };
    let text = text.trim();
    let name_end = text
        .find(|c: char| c.is_ascii_whitespace())
        .unwrap_or(text.len());
    let name = text[..name_end].to_string();
    if name.is_empty() {
        return Err("a tag without a name".into());
    }
    let mut attrs = Vec::new();
    let mut rest = text[name_end..].trim_start();
    while !rest.is_empty() {
        let eq = rest
            .find('=')
            .ok_or_else(|| format!("<{name}>: attribute without a value near {:?}", cut(rest)))?;
        let key = rest[..eq].trim().to_string();
        let after_eq = rest[eq + 1..].trim_start();
        let quote = after_eq
            .chars()
            .next()
            .filter(|&c| c == '"' || c == '\'')
            .ok_or_else(|| format!("<{name}>: attribute {key} without a quoted value"))?;
        let body = &after_eq[1..];
        let close = body
            .find(quote)
            .ok_or_else(|| format!("<{name}>: attribute {key}'s value is not closed"))?;
        attrs.push((key, unescape(&body[..close])));
        rest = body[close + 1..].trim_start();
    }
    Ok(Tag {
        name,
        attrs,
        closing,
        empty,
        line,
        after,
    })
}

fn cut(s: &str) -> String {
    s.chars().take(40).collect()
}

fn unescape(s: &str) -> String {
    if !s.contains('&') {
        return s.to_string();
    }
    s.replace("&quot;", "\"")
        .replace("&apos;", "'")
        .replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&amp;", "&")
}

/// The array the volume comes from, as its tag says.
struct Chosen {
    name: String,
    dtype_name: String,
    line: usize,
    format: String,
    /// `offset` of an appended array.
    offset: Option<u64>,
    /// File offset of an inline array's content.
    content: u64,
}

/// A VTK XML image file: one image's layout, or a parallel image's list of piece files.
pub(crate) enum Parsed {
    /// The image and its extent (the piece's, where the file holds a piece of a larger one).
    Image(Layout, [i64; 6]),
    Parallel(ParallelSpec),
}

/// What a `.pvti` (`<VTKFile type="PImageData">`) says: the whole image, its array, and the
/// `.vti` files that hold its pieces (super::pvti reads them as one volume).
#[derive(Clone, Debug)]
pub(crate) struct ParallelSpec {
    /// `WholeExtent`: the first and last point index along x, y, z.
    pub whole: [i64; 6],
    pub spacing: Option<[f64; 3]>,
    pub origin: Option<[f64; 3]>,
    pub dtype: DType,
    /// The point array read from each piece (`Scalars`, else the first `PDataArray`).
    pub array: String,
    pub pieces: Vec<ParallelPiece>,
}

/// One `<Piece Extent=… Source=…/>` of a `.pvti`.
#[derive(Clone, Debug)]
pub(crate) struct ParallelPiece {
    pub extent: [i64; 6],
    /// `Source`, relative to the `.pvti`'s folder unless absolute.
    pub source: std::path::PathBuf,
    /// Its line in the `.pvti`.
    pub line: usize,
}

/// Parses a `.vti` file into a layout (a `.pvti` is refused: see [`parse_any`]); the tests'
/// way to look at a layout.
#[cfg(test)]
pub(crate) fn parse(path: &Path, ov: &Overrides) -> Result<Layout, InputError> {
    match parse_any(path, ov)? {
        Parsed::Image(l, _) => Ok(l),
        Parsed::Parallel(_) => Err(InputError::Unsupported {
            path: path.to_path_buf(),
            message: "a parallel image (.pvti), where a .vti image was expected (a piece of a \
                      .pvti that names a .pvti)"
                .into(),
        }),
    }
}

/// A finite number list attribute of `n` values (`None` when absent).
fn numbers(path: &Path, tag: &Tag, key: &str, n: usize) -> Result<Option<Vec<f64>>, InputError> {
    let Some(v) = tag.attr(key) else {
        return Ok(None);
    };
    let parsed: Option<Vec<f64>> = v
        .split_ascii_whitespace()
        .map(|s| s.parse::<f64>().ok().filter(|x| x.is_finite()))
        .collect();
    match parsed {
        Some(p) if p.len() == n => Ok(Some(p)),
        _ => Err(layout::header_error(path)(
            tag.line,
            format!("{key}=\"{v}\" is not {n} finite numbers"),
        )),
    }
}

/// Parses a `.vti` image or a `.pvti` parallel image.
pub(crate) fn parse_any(path: &Path, ov: &Overrides) -> Result<Parsed, InputError> {
    parse_file(path, ov, None)
}

/// A piece of a `.pvti`: the `.vti` at `path`, its point array `array` (the `.pvti`'s choice,
/// whatever the piece's own `Scalars` says), and its extent. The file must be a regular file
/// that starts like VTK XML: a piece's name comes from inside a file, and a device, a pipe or
/// a huge file of something else must not keep the reader waiting or scanning.
pub(crate) fn parse_piece(path: &Path, array: &str) -> Result<(Layout, [i64; 6]), InputError> {
    let refuse = |message: &str| InputError::Invalid {
        path: path.to_path_buf(),
        message: message.to_string(),
    };
    let meta = std::fs::metadata(path).map_err(|source| InputError::Io {
        path: path.to_path_buf(),
        action: "cannot open",
        source,
    })?;
    if !meta.is_file() {
        return Err(refuse("is not a regular file: a piece must be a .vti file"));
    }
    let mut head = Vec::with_capacity(512);
    File::open(path)
        .and_then(|f| f.take(512).read_to_end(&mut head))
        .map_err(|source| InputError::Io {
            path: path.to_path_buf(),
            action: "cannot read",
            source,
        })?;
    if !has_magic(&head) {
        return Err(refuse("does not start like a VTK XML file (<VTKFile …>)"));
    }
    match parse_file(path, &Overrides::default(), Some(array))? {
        Parsed::Image(l, e) => Ok((l, e)),
        Parsed::Parallel(_) => Err(InputError::Unsupported {
            path: path.to_path_buf(),
            message: "a piece of a .pvti that is a .pvti itself".into(),
        }),
    }
}

fn parse_file(path: &Path, ov: &Overrides, array: Option<&str>) -> Result<Parsed, InputError> {
    let refuse = |message: &str| InputError::Invalid {
        path: path.to_path_buf(),
        message: message.to_string(),
    };
    if ov.record.is_some() {
        return Err(refuse(
            "--time applies to NetCDF, NRRD and MetaImage input and to raw files of several \
             volumes; a .vti file holds one time step",
        ));
    }
    if ov.header_bytes.is_some() {
        return Err(refuse(
            "--header-bytes applies to raw input; a .vti file says where its data is",
        ));
    }
    let file = File::open(path).map_err(|source| InputError::Io {
        path: path.to_path_buf(),
        action: "cannot open",
        source,
    })?;
    let size = file
        .metadata()
        .map_err(|source| InputError::Io {
            path: path.to_path_buf(),
            action: "cannot stat",
            source,
        })?
        .len();
    let mut sc = Scanner {
        path,
        r: BufReader::with_capacity(64 * 1024, file),
        pos: 0,
        line: 1,
    };
    let herr = layout::header_error(path);
    let unsupported = |line: usize, what: String| InputError::Unsupported {
        path: path.to_path_buf(),
        message: format!("{what} (line {line})"),
    };

    let root = sc
        .next_tag()?
        .ok_or_else(|| refuse("no <VTKFile> element: not a VTK XML file"))?;
    if root.name != "VTKFile" || root.closing {
        return Err(herr(
            root.line,
            format!("expected <VTKFile>, found <{}>", root.name),
        ));
    }
    match root.attr("type") {
        Some("ImageData") => {}
        Some("PImageData") => return parse_parallel(&mut sc, path).map(Parsed::Parallel),
        Some(t) => {
            return Err(unsupported(
                root.line,
                format!("VTKFile type=\"{t}\": only ImageData is a regular volume"),
            ))
        }
        None => return Err(herr(root.line, "<VTKFile> without a type attribute".into())),
    }
    let file_endian = match root.attr("byte_order").unwrap_or("LittleEndian") {
        "LittleEndian" => Endian::Little,
        "BigEndian" => Endian::Big,
        o => {
            return Err(herr(
                root.line,
                format!("byte_order=\"{o}\" (expected LittleEndian or BigEndian)"),
            ))
        }
    };
    let header64 = match root.attr("header_type").unwrap_or("UInt32") {
        "UInt32" => false,
        "UInt64" => true,
        o => {
            return Err(herr(
                root.line,
                format!("header_type=\"{o}\" (expected UInt32 or UInt64)"),
            ))
        }
    };
    let compressed = match root.attr("compressor") {
        None | Some("") => false,
        Some("vtkZLibDataCompressor") => true,
        Some(c) => {
            return Err(unsupported(
                root.line,
                format!(
                    "compressor=\"{c}\": only zlib (vtkZLibDataCompressor) or no compression \
                     is read; save with ZLib or None"
                ),
            ))
        }
    };

    let mut extent: Option<(usize, [i64; 6])> = None;
    let mut spacing: Option<(usize, [f64; 3])> = None;
    let mut origin: Option<[f64; 3]> = None;
    let mut direction: Option<[f64; 9]> = None;
    let mut pieces = 0usize;
    let mut piece_of: Option<[i64; 6]> = None;
    let mut section = "";
    let mut scalars: Option<String> = None;
    let mut point_arrays: Vec<String> = Vec::new();
    let mut cell_arrays = 0usize;
    let mut chosen: Option<Chosen> = None;
    let mut appended: Option<(usize, bool, u64)> = None;
    let numbers = |tag: &Tag, key: &str, n: usize| numbers(path, tag, key, n);
    while let Some(tag) = sc.next_tag()? {
        if tag.closing {
            if matches!(tag.name.as_str(), "PointData" | "CellData") {
                section = "";
            }
            continue;
        }
        match tag.name.as_str() {
            "ImageData" => {
                if let Some(e) = tag.attr("WholeExtent") {
                    extent = Some((
                        tag.line,
                        parse_extent(e).ok_or_else(|| {
                            herr(
                                tag.line,
                                format!(
                                    "WholeExtent=\"{e}\" is not six integers, each pair low ≤ high"
                                ),
                            )
                        })?,
                    ));
                }
                if let Some(s) = numbers(&tag, "Spacing", 3)? {
                    spacing = Some((tag.line, [s[0], s[1], s[2]]));
                }
                origin = numbers(&tag, "Origin", 3)?.map(|o| [o[0], o[1], o[2]]);
                direction = numbers(&tag, "Direction", 9)?.map(|d| std::array::from_fn(|i| d[i]));
            }
            "Piece" => {
                pieces += 1;
                if pieces > 1 {
                    return Err(unsupported(
                        tag.line,
                        "a second <Piece>: only images stored as one piece are read".into(),
                    ));
                }
                let whole = extent.map(|(_, e)| e);
                let e = tag.attr("Extent").map(|e| {
                    parse_extent(e).ok_or_else(|| {
                        herr(
                            tag.line,
                            format!("Extent=\"{e}\" is not six integers, each pair low ≤ high"),
                        )
                    })
                });
                // The data is the piece's: a piece of a parallel image (.pvti) names the whole
                // image's extent and its own part, which is read as a volume of its own.
                if let Some(e) = e.transpose()? {
                    if whole.is_some_and(|w| w != e) {
                        piece_of = whole;
                    }
                    extent = Some((tag.line, e));
                }
            }
            "PointData" if !tag.empty => {
                section = "point";
                scalars = array.map(str::to_string).or_else(|| {
                    tag.attr("Scalars")
                        .filter(|s| !s.is_empty())
                        .map(str::to_string)
                });
            }
            "CellData" if !tag.empty => section = "cell",
            "DataArray" if section == "cell" => cell_arrays += 1,
            "DataArray" if section == "point" => {
                let name = tag.attr("Name").unwrap_or("").to_string();
                point_arrays.push(name.clone());
                let wanted = chosen.is_none() && scalars.as_ref().is_none_or(|s| *s == name);
                if wanted {
                    let comps = tag.attr("NumberOfComponents").unwrap_or("1");
                    if comps.trim() != "1" {
                        return Err(unsupported(
                            tag.line,
                            format!(
                                "point array {name:?} has {comps} components; only scalar volumes \
                                 can be ingested"
                            ),
                        ));
                    }
                    let dtype_name = tag
                        .attr("type")
                        .ok_or_else(|| {
                            herr(tag.line, format!("DataArray {name:?} without a type"))
                        })?
                        .to_string();
                    let format = tag.attr("format").unwrap_or("ascii").to_string();
                    let offset = match tag.attr("offset") {
                        Some(o) => Some(o.trim().parse::<u64>().map_err(|_| {
                            herr(tag.line, format!("offset=\"{o}\" is not a byte offset"))
                        })?),
                        None => None,
                    };
                    let inline = format != "appended";
                    if inline && tag.empty {
                        return Err(herr(
                            tag.line,
                            format!("inline DataArray {name:?} holds no data"),
                        ));
                    }
                    // VTK writes what it knows of an array (its range: `<InformationKey
                    // name="L2_NORM_RANGE" …>` with `<Value>`s) as child elements before an
                    // inline array's data.
                    let mut content = tag.after;
                    while inline && sc.peek_past_space()? == Some(b'<') {
                        let child = sc.next_tag()?.ok_or_else(|| {
                            herr(tag.line, format!("DataArray {name:?} ends the file"))
                        })?;
                        if child.name != "InformationKey" || child.closing {
                            return Err(herr(
                                child.line,
                                format!(
                                    "<{}{}> where the data of DataArray {name:?} (line {}) \
                                     should begin",
                                    if child.closing { "/" } else { "" },
                                    child.name,
                                    tag.line
                                ),
                            ));
                        }
                        if !child.empty {
                            loop {
                                let t = sc.next_tag()?.ok_or_else(|| {
                                    herr(child.line, "<InformationKey> is not closed".into())
                                })?;
                                if t.closing && t.name == "InformationKey" {
                                    break;
                                }
                            }
                        }
                        content = sc.pos;
                    }
                    chosen = Some(Chosen {
                        name,
                        dtype_name,
                        line: tag.line,
                        format,
                        offset,
                        content,
                    });
                    if inline {
                        break;
                    }
                }
            }
            "AppendedData" => {
                let base64 = match tag.attr("encoding").unwrap_or("raw") {
                    "raw" => false,
                    "base64" => true,
                    o => {
                        return Err(herr(
                            tag.line,
                            format!("AppendedData encoding=\"{o}\" (expected raw or base64)"),
                        ))
                    }
                };
                // The data starts after an underscore, past any whitespace.
                loop {
                    match sc.byte()? {
                        Some(b'_') => break,
                        Some(b) if b.is_ascii_whitespace() => {}
                        _ => {
                            return Err(herr(
                                tag.line,
                                "<AppendedData> does not begin with `_`".into(),
                            ))
                        }
                    }
                }
                appended = Some((tag.line, base64, sc.pos));
                break;
            }
            _ => {}
        }
    }

    let (extent_line, e) =
        extent.ok_or_else(|| refuse("no <ImageData WholeExtent=…>: not an image data file"))?;
    let Some(c) = chosen else {
        let message = match (&scalars, point_arrays.is_empty(), cell_arrays) {
            (Some(s), false, _) if array.is_some() => format!(
                "no point array {s:?} (the .pvti's), only {}",
                point_arrays
                    .iter()
                    .map(|a| format!("{a:?}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            (Some(s), false, _) => format!(
                "the point data names Scalars=\"{s}\", but its arrays are {}",
                point_arrays
                    .iter()
                    .map(|a| format!("{a:?}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            (_, true, 1..) => "only cell data: a volume is the point data of the image's points \
                               (ParaView: Cell Data to Point Data, then save)"
                .into(),
            _ => "no point data array".into(),
        };
        return Err(InputError::Unsupported {
            path: path.to_path_buf(),
            message,
        });
    };
    let file_dims: [u64; 3] = std::array::from_fn(|a| (e[2 * a + 1] - e[2 * a]) as u64 + 1);
    let dims = ov.dims.unwrap_or(file_dims);
    let dtype = match (ov.dtype, vti_type(&c.dtype_name)) {
        (Some(t), _) | (None, Some(t)) => t,
        (None, None) => {
            return Err(InputError::UnsupportedType {
                path: path.to_path_buf(),
                name: c.dtype_name.clone(),
                line: Some(c.line),
                supported: SUPPORTED_TYPES,
            })
        }
    };
    let spacing = match spacing {
        Some((line, s)) if s.iter().any(|v| *v <= 0.0) => {
            return Err(unsupported(
                line,
                format!("Spacing {s:?}: a spacing must be positive (flipped axes are not read)"),
            ))
        }
        s => s.map(|(_, s)| s),
    };
    let mut notes = Vec::new();
    if let Some(w) = piece_of {
        notes.push(format!(
            "{}: the file holds the piece {e:?} of the image {w:?} (a .pvti piece): ingested as \
             a volume of its own, placed by its extent",
            path.display()
        ));
    }
    if let Some(d) = direction {
        let rows = [&d[0..3], &d[3..6], &d[6..9]];
        // Direction is row-major, its columns the axes' directions.
        let axes: Vec<[f64; 3]> = (0..3)
            .map(|k| [rows[0][k], rows[1][k], rows[2][k]])
            .collect();
        if !super::along_axes(&axes) {
            notes.push(format!(
                "{}: Direction {d:?} rotates or flips the axes; the volume is read as stored, \
                 axes along x, y, z",
                path.display()
            ));
        }
    }
    // World position of point (x0, y0, z0), the first voxel: VTK places point i at
    // Origin + i·Spacing, with the spacing in effect (a --spacing override too: the points keep
    // their indices, so a corner off index 0 moves with it) and Origin 0 where none is given.
    let spacing = ov.spacing.or(spacing);
    let origin = first_point(origin, &e, spacing);
    let desc = VolumeDesc {
        dims,
        dtype,
        endian: ov.endian.unwrap_or(file_endian),
        spacing,
        origin,
        format: "vti",
        source_name: path.display().to_string(),
        source_size: 0,
        notes,
    };
    let expected = layout::data_bytes(path, dims, dtype)?;
    let array = |base64| VtkArray {
        base64,
        compressed,
        header64,
        endian: file_endian,
    };
    let what = format!("point array {:?} (line {})", c.name, c.line);
    // Where a binary array's header (byte count or block table) starts, and how it is stored.
    let header = match c.format.as_str() {
        "ascii" => None,
        "binary" => Some((array(true), c.content)),
        "appended" => {
            let (_, base64, data) = appended.ok_or_else(|| {
                refuse(&format!(
                    "{what} is appended, but the file has no <AppendedData>"
                ))
            })?;
            let offset = c.offset.ok_or_else(|| {
                herr(
                    c.line,
                    format!("appended DataArray {:?} without an offset", c.name),
                )
            })?;
            let at = data
                .checked_add(offset)
                .filter(|&a| a < size)
                .ok_or_else(|| {
                    refuse(&format!(
                        "{what}: offset {offset} is past the end of the {size}-byte file"
                    ))
                })?;
            Some((array(base64), at))
        }
        f => {
            return Err(herr(
                c.line,
                format!("DataArray format=\"{f}\" (expected appended, binary or ascii)"),
            ))
        }
    };
    let (encoding, base, skip) = match header {
        None => (Encoding::Text, c.content, 0),
        Some((a, at)) => {
            // The scan's file, moved to the array's header.
            let stored = stored_bytes(path, sc.r.into_inner(), at, a, size)?;
            if stored != expected {
                let shape = format!("{}x{}x{} {}", dims[0], dims[1], dims[2], dtype);
                return Err(InputError::SizeMismatch {
                    path: path.to_path_buf(),
                    expected,
                    found: stored,
                    detail: format!(
                        "{what} holds {stored} bytes by its header, the extent (line {extent_line}) \
                         and type need {expected}: {shape}"
                    ),
                });
            }
            if !a.base64 && !a.compressed {
                // In place, by offset: the byte count, then the values.
                (Encoding::Raw, at + a.header_bytes(), 0)
            } else {
                // Uncompressed base64 decodes to the byte count, then the values.
                let skip = if a.compressed { 0 } else { a.header_bytes() };
                (Encoding::VtkXml(a), at, skip)
            }
        }
    };
    Ok(Parsed::Image(
        Layout {
            desc,
            encoding,
            pieces: vec![PieceSpec {
                path: path.to_path_buf(),
                base,
                line_skip: 0,
                skip: Skip::Bytes(skip),
            }],
            header: path.to_path_buf(),
            exact_size: false,
            // Other arrays and the closing tags follow the volume's.
            series: true,
        },
        e,
    ))
}

/// The rest of a `.pvti` after its `<VTKFile type="PImageData">`: `<PImageData WholeExtent
/// Origin Spacing>`, the point data's `<PDataArray>`s, and a `<Piece Extent Source/>` per piece.
fn parse_parallel(sc: &mut Scanner<'_>, path: &Path) -> Result<ParallelSpec, InputError> {
    let herr = layout::header_error(path);
    let extent_of = |tag: &Tag, key: &str| -> Result<Option<[i64; 6]>, InputError> {
        tag.attr(key)
            .map(|e| {
                parse_extent(e).ok_or_else(|| {
                    herr(
                        tag.line,
                        format!("{key}=\"{e}\" is not six integers, each pair low ≤ high"),
                    )
                })
            })
            .transpose()
    };
    let mut whole: Option<[i64; 6]> = None;
    let mut spacing: Option<(usize, [f64; 3])> = None;
    let mut origin: Option<[f64; 3]> = None;
    let mut section = "";
    let mut scalars: Option<String> = None;
    let mut arrays: Vec<String> = Vec::new();
    let mut chosen: Option<(String, DType)> = None;
    let mut pieces = Vec::new();
    let dir = path.parent().unwrap_or(Path::new(""));
    while let Some(tag) = sc.next_tag()? {
        if tag.closing {
            if matches!(tag.name.as_str(), "PPointData" | "PCellData") {
                section = "";
            }
            continue;
        }
        match tag.name.as_str() {
            "PImageData" => {
                whole = extent_of(&tag, "WholeExtent")?;
                if let Some(v) = numbers(path, &tag, "Spacing", 3)? {
                    spacing = Some((tag.line, [v[0], v[1], v[2]]));
                }
                origin = numbers(path, &tag, "Origin", 3)?.map(|o| [o[0], o[1], o[2]]);
            }
            "PPointData" if !tag.empty => {
                section = "point";
                scalars = tag
                    .attr("Scalars")
                    .filter(|s| !s.is_empty())
                    .map(str::to_string);
            }
            "PCellData" if !tag.empty => section = "cell",
            "PDataArray" if section == "point" => {
                let name = tag.attr("Name").unwrap_or("").to_string();
                arrays.push(name.clone());
                if chosen.is_none() && scalars.as_ref().is_none_or(|s| *s == name) {
                    let comps = tag.attr("NumberOfComponents").unwrap_or("1");
                    if comps.trim() != "1" {
                        return Err(InputError::Unsupported {
                            path: path.to_path_buf(),
                            message: format!(
                                "point array {name:?} has {comps} components; only scalar \
                                 volumes can be ingested (line {})",
                                tag.line
                            ),
                        });
                    }
                    let t = tag.attr("type").ok_or_else(|| {
                        herr(tag.line, format!("PDataArray {name:?} without a type"))
                    })?;
                    let dtype = vti_type(t).ok_or_else(|| InputError::UnsupportedType {
                        path: path.to_path_buf(),
                        name: t.to_string(),
                        line: Some(tag.line),
                        supported: SUPPORTED_TYPES,
                    })?;
                    chosen = Some((name, dtype));
                }
            }
            "Piece" => {
                // Refused while reading, before a hostile list fills memory.
                if pieces.len() == super::pvti::MAX_PIECES {
                    return Err(herr(
                        tag.line,
                        format!(
                            "more than {} pieces: more than a .pvti may name",
                            super::pvti::MAX_PIECES
                        ),
                    ));
                }
                let extent = extent_of(&tag, "Extent")?
                    .ok_or_else(|| herr(tag.line, "<Piece> without an Extent".into()))?;
                let source = tag
                    .attr("Source")
                    .filter(|s| !s.trim().is_empty())
                    .ok_or_else(|| herr(tag.line, "<Piece> without a Source file".into()))?;
                pieces.push(ParallelPiece {
                    extent,
                    source: dir.join(source.trim()),
                    line: tag.line,
                });
            }
            _ => {}
        }
    }
    let refuse = |message: String| InputError::Invalid {
        path: path.to_path_buf(),
        message,
    };
    let whole = whole.ok_or_else(|| {
        refuse("no <PImageData WholeExtent=…>: not a parallel image data file".into())
    })?;
    let (array, dtype) = chosen.ok_or_else(|| match (&scalars, arrays.is_empty()) {
        (Some(s), false) => refuse(format!(
            "the point data names Scalars=\"{s}\", but its arrays are {arrays:?}"
        )),
        _ => refuse("no point data array (<PPointData><PDataArray …/>)".into()),
    })?;
    if pieces.is_empty() {
        return Err(refuse(
            "no <Piece Extent=… Source=…/>: the image has no data".into(),
        ));
    }
    for p in &pieces {
        let inside = (0..3)
            .all(|a| p.extent[2 * a] >= whole[2 * a] && p.extent[2 * a + 1] <= whole[2 * a + 1]);
        if !inside {
            return Err(herr(
                p.line,
                format!(
                    "piece extent {:?} reaches outside the WholeExtent {whole:?}",
                    p.extent
                ),
            ));
        }
    }
    let spacing = match spacing {
        Some((line, s)) if s.iter().any(|v| *v <= 0.0) => {
            return Err(InputError::Unsupported {
                path: path.to_path_buf(),
                message: format!(
                    "Spacing {s:?}: a spacing must be positive (flipped axes are not read) \
                     (line {line})"
                ),
            })
        }
        s => s.map(|(_, s)| s),
    };
    Ok(ParallelSpec {
        whole,
        spacing,
        origin,
        dtype,
        array,
        pieces,
    })
}

/// World position of an extent's first point: VTK places point i at Origin + i·Spacing (Origin
/// 0 where none is given); `None` for the default origin at index 0.
pub(crate) fn first_point(
    origin: Option<[f64; 3]>,
    extent: &[i64; 6],
    spacing: Option<[f64; 3]>,
) -> Option<[f64; 3]> {
    let sp = spacing.unwrap_or([1.0; 3]);
    (origin.is_some() || (0..3).any(|a| extent[2 * a] != 0)).then(|| {
        let o = origin.unwrap_or([0.0; 3]);
        std::array::from_fn(|a| o[a] + extent[2 * a] as f64 * sp[a])
    })
}

fn parse_extent(s: &str) -> Option<[i64; 6]> {
    let v: Vec<i64> = s
        .split_ascii_whitespace()
        .map(|t| t.parse().ok())
        .collect::<Option<_>>()?;
    let e: [i64; 6] = v.try_into().ok()?;
    // Each axis low ≤ high, and a length that fits.
    (0..3)
        .all(|a| {
            e[2 * a] <= e[2 * a + 1]
                && e[2 * a + 1]
                    .checked_sub(e[2 * a])
                    .is_some_and(|d| d < i64::MAX)
        })
        .then_some(e)
}

/// The uncompressed byte count an array's header gives (for zlib blocks, from the block
/// table), checking the table against the file's size.
fn stored_bytes(
    path: &Path,
    mut f: File,
    at: u64,
    a: VtkArray,
    file_size: u64,
) -> Result<u64, InputError> {
    f.seek(SeekFrom::Start(at))
        .map_err(|source| InputError::Io {
            path: path.to_path_buf(),
            action: "cannot seek",
            source,
        })?;
    let mut r = source(BufReader::new(f), a);
    let bad = |message: String| InputError::Invalid {
        path: path.to_path_buf(),
        message,
    };
    let short = |e: io::Error| {
        if e.kind() == io::ErrorKind::UnexpectedEof {
            bad(format!(
                "the array's header at byte {at} is cut off by the end of the file"
            ))
        } else {
            bad(format!("the array's header at byte {at}: {e}"))
        }
    };
    if !a.compressed {
        return read_uint(&mut r, a).map_err(short);
    }
    let table = BlockTable::read_counts(&mut r, a).map_err(short)?;
    // Each block's compressed size takes a header integer in the file (base64: 4/3 of it).
    let per = a.header_bytes() * if a.base64 { 4 } else { 3 } / 3;
    if table.blocks.saturating_mul(per) > file_size {
        return Err(bad(format!(
            "the array at byte {at} claims {} zlib blocks, more than the {file_size}-byte file holds",
            table.blocks
        )));
    }
    Ok(table.total())
}

/// The decoded bytes of one `VtkArray` stream starting at the array's header (compressed) or
/// at its byte count (uncompressed, which the caller skips).
pub(crate) fn decoder<R: BufRead + Send + 'static>(r: R, a: VtkArray) -> Box<dyn Read + Send> {
    let r = source(r, a);
    if a.compressed {
        Box::new(Buffered::new(Blocks::new(r, a)))
    } else {
        r
    }
}

fn source<R: BufRead + Send + 'static>(r: R, a: VtkArray) -> Box<dyn Read + Send> {
    if a.base64 {
        Box::new(Buffered::new(Base64::new(r)))
    } else {
        Box::new(r)
    }
}

fn read_uint(r: &mut dyn Read, a: VtkArray) -> io::Result<u64> {
    if a.header64 {
        let mut b = [0u8; 8];
        r.read_exact(&mut b)?;
        Ok(match a.endian {
            Endian::Little => u64::from_le_bytes(b),
            Endian::Big => u64::from_be_bytes(b),
        })
    } else {
        let mut b = [0u8; 4];
        r.read_exact(&mut b)?;
        Ok(u64::from(match a.endian {
            Endian::Little => u32::from_le_bytes(b),
            Endian::Big => u32::from_be_bytes(b),
        }))
    }
}

/// An end of file inside `what` says so (a cut-off download or copy), other errors stay.
fn truncated(e: io::Error, what: &str) -> io::Error {
    if e.kind() == io::ErrorKind::UnexpectedEof {
        invalid(format!("the file ends inside {what} (truncated?)"))
    } else {
        e
    }
}

fn invalid(message: String) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidData, message)
}

/// A compressed array's block count and sizes (vtkXMLDataElement's compressed header).
struct BlockTable {
    blocks: u64,
    block: u64,
    /// The last block's size; 0 means a whole block.
    last: u64,
}

impl BlockTable {
    fn read_counts(r: &mut dyn Read, a: VtkArray) -> io::Result<BlockTable> {
        let blocks = read_uint(r, a)?;
        let block = read_uint(r, a)?;
        let last = read_uint(r, a)?;
        if blocks > 0 && (block == 0 || block > BLOCK_CAP) {
            return Err(invalid(format!(
                "block size {block} (expected 1 to {BLOCK_CAP} bytes)"
            )));
        }
        if last > block {
            return Err(invalid(format!(
                "the last block's {last} bytes exceed the block size {block}"
            )));
        }
        Ok(BlockTable {
            blocks,
            block,
            last,
        })
    }

    fn total(&self) -> u64 {
        if self.blocks == 0 {
            return 0;
        }
        let last = if self.last == 0 {
            self.block
        } else {
            self.last
        };
        (self.blocks - 1)
            .saturating_mul(self.block)
            .saturating_add(last)
    }

    fn size_of(&self, i: u64) -> u64 {
        if i + 1 == self.blocks && self.last != 0 {
            self.last
        } else {
            self.block
        }
    }
}

/// A decoder that produces its bytes a buffer at a time (`Blocks`, `Base64`).
trait Refill {
    /// Appends the next decoded bytes to the empty `out`; false (with nothing appended) at the
    /// end of the stream.
    fn refill(&mut self, out: &mut Vec<u8>) -> io::Result<bool>;
}

/// The `Read` of a `Refill` decoder. After an error the decoder's position in its stream is
/// lost, so every later read fails too rather than resuming misaligned.
struct Buffered<D> {
    d: D,
    out: Vec<u8>,
    pos: usize,
    failed: bool,
}

impl<D> Buffered<D> {
    fn new(d: D) -> Buffered<D> {
        Buffered {
            d,
            out: Vec::new(),
            pos: 0,
            failed: false,
        }
    }
}

impl<D: Refill> Read for Buffered<D> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if buf.is_empty() {
            return Ok(0);
        }
        if self.failed {
            return Err(invalid(
                "read again after an error in the array's data".into(),
            ));
        }
        while self.pos == self.out.len() {
            self.out.clear();
            self.pos = 0;
            match self.d.refill(&mut self.out) {
                Ok(true) => {}
                Ok(false) => return Ok(0),
                Err(e) => {
                    self.failed = true;
                    return Err(e);
                }
            }
        }
        let n = buf.len().min(self.out.len() - self.pos);
        buf[..n].copy_from_slice(&self.out[self.pos..self.pos + n]);
        self.pos += n;
        Ok(n)
    }
}

/// zlib blocks behind their table, inflated one at a time.
struct Blocks {
    r: Box<dyn Read + Send>,
    a: VtkArray,
    table: Option<BlockTable>,
    compressed: Vec<u64>,
    next: u64,
    input: Vec<u8>,
}

impl Blocks {
    fn new(r: Box<dyn Read + Send>, a: VtkArray) -> Blocks {
        Blocks {
            r,
            a,
            table: None,
            compressed: Vec::new(),
            next: 0,
            input: Vec::new(),
        }
    }
}

impl Refill for Blocks {
    /// Inflates the next block.
    fn refill(&mut self, out: &mut Vec<u8>) -> io::Result<bool> {
        if self.table.is_none() {
            let cut = |e: io::Error| truncated(e, "the block table");
            let t = BlockTable::read_counts(&mut self.r, self.a).map_err(cut)?;
            // Read as they come (not allocated up front from the count): a count that the
            // file cannot hold ends in an UnexpectedEof, not an allocation.
            for _ in 0..t.blocks {
                self.compressed
                    .push(read_uint(&mut self.r, self.a).map_err(cut)?);
            }
            self.table = Some(t);
        }
        let t = self.table.as_ref().expect("read above");
        if self.next >= t.blocks {
            return Ok(false);
        }
        let i = self.next;
        let want = t.size_of(i);
        let csize = self.compressed[i as usize];
        // zlib's worst case is a few bytes per 16 KiB over the input, and it inflates at most
        // about 1032:1; sizes far beyond either are a corrupt table, not data (and would
        // allocate for nothing).
        if csize > want + want / 8 + 1024 || want > csize.saturating_mul(1100) + 1024 {
            return Err(invalid(format!(
                "block {i}: {csize} compressed bytes for a {want}-byte block"
            )));
        }
        // Read, not allocated from the table: a file cut short allocates what it holds.
        self.input.clear();
        let n = (&mut self.r).take(csize).read_to_end(&mut self.input)?;
        if (n as u64) < csize {
            return Err(invalid(format!(
                "the file ends inside block {i} of {} (truncated?)",
                t.blocks
            )));
        }
        out.reserve(want as usize);
        let mut z = flate2::Decompress::new(true);
        let status = z
            .decompress_vec(&self.input, out, flate2::FlushDecompress::Finish)
            .map_err(|e| invalid(format!("block {i}: {e}")))?;
        if out.len() as u64 != want || status != flate2::Status::StreamEnd {
            return Err(invalid(format!(
                "block {i} inflates to {}{} bytes, the table says {want}",
                out.len(),
                if status == flate2::Status::StreamEnd {
                    ""
                } else {
                    " or more"
                }
            )));
        }
        self.next += 1;
        Ok(true)
    }
}

/// Base64 text decoded forward: whitespace ignored, padded groups allowed mid-stream (VTK
/// encodes a compressed array's block table and its blocks separately), ending at `<` (the
/// closing tag of an inline array) or the end of the file.
struct Base64<R> {
    r: R,
    quad: [u8; 4],
    filled: usize,
    done: bool,
}

impl<R: BufRead> Base64<R> {
    fn new(r: R) -> Base64<R> {
        Base64 {
            r,
            quad: [0; 4],
            filled: 0,
            done: false,
        }
    }

    fn value(c: u8) -> Option<u8> {
        Some(match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => return None,
        })
    }
}

impl<R: BufRead> Refill for Base64<R> {
    /// Decodes the next buffer of text (however much of it is whitespace).
    fn refill(&mut self, out: &mut Vec<u8>) -> io::Result<bool> {
        while out.is_empty() && !self.done {
            let text = self.r.fill_buf()?;
            if text.is_empty() {
                self.done = true;
                break;
            }
            let mut used = 0;
            for &c in text {
                used += 1;
                if c.is_ascii_whitespace() {
                    continue;
                }
                if c == b'<' {
                    self.done = true;
                    break;
                }
                if c != b'=' && Self::value(c).is_none() {
                    return Err(invalid(format!("byte {c:#04x} in base64 data")));
                }
                self.quad[self.filled] = c;
                self.filled += 1;
                if self.filled == 4 {
                    self.filled = 0;
                    let q = self.quad;
                    let pad = q.iter().rev().take_while(|&&c| c == b'=').count();
                    if pad > 2 || q[..4 - pad].contains(&b'=') {
                        return Err(invalid("misplaced `=` in base64 data".into()));
                    }
                    let v: [u32; 4] =
                        std::array::from_fn(|k| u32::from(Self::value(q[k]).unwrap_or(0)));
                    let bits = (v[0] << 18) | (v[1] << 12) | (v[2] << 6) | v[3];
                    let bytes = [(bits >> 16) as u8, (bits >> 8) as u8, bits as u8];
                    out.extend_from_slice(&bytes[..3 - pad]);
                }
            }
            self.r.consume(used);
        }
        if self.done && self.filled != 0 {
            self.filled = 0;
            return Err(invalid("base64 data ends inside a group of four".into()));
        }
        Ok(!out.is_empty())
    }
}
