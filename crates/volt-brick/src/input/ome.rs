//! OME-XML, the metadata of OME-TIFF files (the first page's description, or a companion
//! `.companion.ome` file): what one image's `Pixels` element says about the planes (the first
//! image, or the one `--series` picks where a file holds several: positions, wells, tiles).
//!
//! * `SizeZ`, `SizeC`, `SizeT` and `DimensionOrder` (`XY` then Z, C and T in any order, the
//!   first of them fastest): plane `(z, c, t)` is number `z·s_z + c·s_c + t·s_t` in that order.
//! * `PhysicalSizeX/Y/Z` (and their units, only to warn when they differ).
//! * `TiffData` elements, which say where the planes are: `PlaneCount` planes from
//!   `(FirstZ, FirstC, FirstT)` on, in the dimension order, lie in IFDs `IFD`, `IFD + 1`, … of
//!   the file its `UUID` child names by `FileName` (tiff.rs resolves the names). By the schema,
//!   `IFD` defaults to 0, and `PlaneCount` to 1 where `IFD` is given and to all of the file's
//!   planes where it is not. A multi-file OME-TIFF (one file per time step or channel, as
//!   Bio-Formats and Micro-Manager write them) is read through them.
//! * `BinaryOnly` (`MetadataFile`): the file's metadata is in that file (a companion
//!   `.companion.ome`, or the set's master TIFF).
//!
//! Parsed with `roxmltree` (no DTDs, no external entities); element names are matched without
//! their namespace prefix.

use std::path::{Component, Path};

/// Nodes (elements, texts, comments) a document may have: its tree costs about 100 bytes a
/// node beyond the text, so at most ~200 MB for the 16 MiB a description may be (real OME-XML
/// has a few per plane; at ~150 bytes a TiffData, 16 MiB holds about 110 k planes' map).
const MAX_NODES: u32 = 1 << 21;

/// Where `TiffData` says some planes are.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct TiffData {
    /// `UUID`'s `FileName`, relative to the folder of the file that holds the XML.
    pub file: Option<String>,
    /// `UUID`'s text (`urn:uuid:…`).
    pub uuid: Option<String>,
    pub ifd: Option<u64>,
    /// `FirstZ`, `FirstC`, `FirstT`.
    pub first: [u64; 3],
    pub count: Option<u64>,
    /// Its line in the XML, for messages.
    pub line: u32,
}

/// What the OME-XML says.
#[derive(Clone, Debug, Default)]
pub(crate) struct Ome {
    /// The root element's `UUID`: this file's, where the XML is a TIFF's description.
    pub uuid: Option<String>,
    /// `BinaryOnly`'s `MetadataFile`: the metadata is there, not here.
    pub binary_only: Option<String>,
    /// Whether there is a `Pixels` element (not in a `BinaryOnly` file).
    pub has_pixels: bool,
    /// Planes along z, channel and time, and how plane numbers step along each.
    pub sizes: [u64; 3],
    pub strides: [u64; 3],
    pub spacing: Option<[f64; 3]>,
    /// `SizeX`, `SizeY` and `Type` (`uint16`, `float`, …), to check the planes against.
    pub size_xy: Option<[u64; 2]>,
    pub pixel_type: Option<String>,
    pub tiff_data: Vec<TiffData>,
    pub notes: Vec<String>,
}

impl Ome {
    /// Planes in all (z × channels × time steps).
    pub fn planes(&self) -> u64 {
        self.sizes.iter().fold(1u64, |a, &s| a.saturating_mul(s))
    }
}

/// Whether a description is OME-XML (as opposed to ImageJ's or a plain one).
pub(crate) fn is_ome(d: &str) -> bool {
    d.trim_start().starts_with('<') && d.contains("OME")
}

/// Attributes one element may have: roxmltree checks each new attribute against the element's
/// others, so an element of tens of thousands takes seconds (real ones have a dozen).
const MAX_ATTRIBUTES: usize = 1024;

/// Namespace declarations a document may have, and distinct prefixes among them: roxmltree
/// copies the bindings in scope (at most one per prefix) to every element that declares one,
/// so these bound that copying to about 64 K × 65 entries. (Bio-Formats writes a declaration
/// per `OriginalMetadata` element, thousands in a large file, all of one default namespace.)
const MAX_NAMESPACE_DECLARATIONS: usize = 1 << 16;
const MAX_NAMESPACE_PREFIXES: usize = 64;

/// Refuses, in one pass over the text, what would make roxmltree slow or large: elements of
/// more than [`MAX_ATTRIBUTES`] attributes, more namespace declarations or prefixes than
/// above. Attributes are the `=` of a tag outside its quoted values; comments, CDATA sections
/// and processing instructions are passed over (a `>` or `=` in them, or in a value, is text).
fn prescan(d: &str) -> Result<(), String> {
    let b = d.as_bytes();
    let skip_to = |from: usize, end: &str| {
        d[from..]
            .find(end)
            .map_or(b.len(), |k| from + k + end.len())
    };
    let (mut declarations, mut prefixes) = (0usize, Vec::<&[u8]>::new());
    let mut i = 0;
    while let Some(k) = d[i..].find('<') {
        i += k + 1;
        let rest = &b[i..];
        if rest.starts_with(b"!--") {
            i = skip_to(i + 3, "-->");
            continue;
        }
        if rest.starts_with(b"![CDATA[") {
            i = skip_to(i + 8, "]]>");
            continue;
        }
        if rest.starts_with(b"?") {
            i = skip_to(i + 1, "?>");
            continue;
        }
        // a tag (or a declaration, which roxmltree refuses): to its `>` outside quotes; the
        // word before each `=` (read forwards: a scan back from each `=` would be quadratic)
        let (mut attributes, mut quote) = (0usize, None);
        let (mut word_start, mut last_word) = (i, (i, i));
        while i < b.len() {
            let c = b[i];
            match quote {
                Some(q) if c == q => {
                    quote = None;
                    word_start = i + 1;
                }
                Some(_) => {}
                None if c == b'"' || c == b'\'' => quote = Some(c),
                None if c == b'>' => break,
                None if c.is_ascii_whitespace() => {
                    if word_start < i {
                        last_word = (word_start, i);
                    }
                    word_start = i + 1;
                }
                None if c == b'=' => {
                    attributes += 1;
                    if attributes > MAX_ATTRIBUTES {
                        return Err(format!(
                            "its OME-XML has an element of more than {MAX_ATTRIBUTES} attributes"
                        ));
                    }
                    // (`name = 'v'`: the word before the spaces)
                    let name = if word_start < i {
                        &b[word_start..i]
                    } else {
                        &b[last_word.0..last_word.1]
                    };
                    word_start = i + 1;
                    if let Some(prefix) = name
                        .strip_prefix(b"xmlns")
                        .filter(|p| p.is_empty() || p[0] == b':')
                    {
                        declarations += 1;
                        if !prefixes.contains(&prefix) {
                            prefixes.push(prefix);
                        }
                        if declarations > MAX_NAMESPACE_DECLARATIONS
                            || prefixes.len() > MAX_NAMESPACE_PREFIXES
                        {
                            return Err(format!(
                                "its OME-XML declares more than {MAX_NAMESPACE_DECLARATIONS} \
                                 namespaces or {MAX_NAMESPACE_PREFIXES} prefixes"
                            ));
                        }
                    }
                }
                None => {}
            }
            i += 1;
        }
    }
    Ok(())
}

/// Parses OME-XML, taking image `series` (`--series`; the first without it). Errors are
/// messages about the XML (the caller names the file). XML that is not well-formed is an
/// error, not a plain stack: read without its metadata, a stack of channels or time steps
/// would silently become z layers.
pub(crate) fn parse(d: &str, series: Option<u64>) -> Result<Ome, String> {
    prescan(d)?;
    let opts = roxmltree::ParsingOptions {
        allow_dtd: false,
        nodes_limit: MAX_NODES,
        ..Default::default()
    };
    let doc = match roxmltree::Document::parse_with_options(d, opts) {
        Ok(doc) => doc,
        Err(roxmltree::Error::NodesLimitReached) => {
            return Err(format!(
                "its OME-XML has more than {MAX_NODES} nodes: more than this reader holds"
            ))
        }
        Err(e) => {
            return Err(format!(
                "its OME-XML cannot be parsed ({e}): the order of its planes is unknown"
            ))
        }
    };
    let root = doc.root_element();
    let mut m = Ome {
        sizes: [1; 3],
        strides: [1; 3],
        ..Default::default()
    };
    m.uuid = root.attribute("UUID").map(str::to_owned);
    m.binary_only = root
        .children()
        .find(|n| n.is_element() && local(n) == "BinaryOnly")
        .map(|n| n.attribute("MetadataFile").unwrap_or_default().to_owned());
    // Images are the root's children; a document without any is searched for a Pixels.
    let images: Vec<_> = root
        .children()
        .filter(|n| n.is_element() && local(n) == "Image")
        .collect();
    let k = series.unwrap_or(0);
    let p = match (images.len() as u64, series) {
        (0, None) => pixels_of(root),
        (0, Some(_)) if m.binary_only.is_some() => None,
        (n, Some(_)) if k >= n => {
            return Err(format!(
                "--series {k}: the OME-XML holds {n} image{}{}",
                if n == 1 { "" } else { "s" },
                if n > 0 {
                    format!(" (0..{})", n - 1)
                } else {
                    String::new()
                }
            ))
        }
        _ => pixels_of(images[k as usize]),
    };
    let Some(p) = p else {
        return Ok(m);
    };
    if images.len() > 1 && series.is_none() {
        m.notes.push(format!(
            "the OME-XML holds {} images: image 0 read (--series N picks another)",
            images.len()
        ));
    }
    m.has_pixels = true;
    let line = |n: &roxmltree::Node| doc.text_pos_at(n.range().start).row;
    let count =
        |n: &roxmltree::Node, k: &str, default: Option<u64>| -> Result<Option<u64>, String> {
            match n.attribute(k) {
                None => Ok(default),
                Some(s) => {
                    s.trim().parse::<u64>().map(Some).map_err(|_| {
                        format!("OME {k}={s:?} (line {}) is not a whole number", line(n))
                    })
                }
            }
        };
    let size = |k: &str| -> Result<u64, String> {
        match count(&p, k, Some(1))? {
            Some(0) => Err(format!(
                "OME {k}=0 (line {}): a size is at least 1",
                line(&p)
            )),
            v => Ok(v.unwrap_or(1)),
        }
    };
    m.sizes = [size("SizeZ")?, size("SizeC")?, size("SizeT")?];
    if p.has_attribute("SizeX") && p.has_attribute("SizeY") {
        m.size_xy = Some([size("SizeX")?, size("SizeY")?]);
    }
    m.pixel_type = p.attribute("Type").map(str::to_owned);
    let order = p.attribute("DimensionOrder").unwrap_or("XYZCT");
    let rest = order
        .strip_prefix("XY")
        .filter(|r| r.len() == 3 && ['Z', 'C', 'T'].iter().all(|a| r.contains(*a)));
    let Some(rest) = rest else {
        return Err(format!(
            "OME DimensionOrder {order:?} is not XY followed by Z, C and T"
        ));
    };
    let mut stride = 1u64;
    for a in rest.chars() {
        let k = match a {
            'Z' => 0,
            'C' => 1,
            _ => 2,
        };
        m.strides[k] = stride;
        stride = stride.saturating_mul(m.sizes[k]);
    }
    let ps = ["PhysicalSizeX", "PhysicalSizeY", "PhysicalSizeZ"]
        .map(|k| super::tiff::positive(p.attribute(k)));
    if ps.iter().any(Option::is_some) {
        m.spacing = Some(ps.map(|v| v.unwrap_or(1.0)));
        for (k, v) in ps.iter().enumerate() {
            if v.is_none() {
                m.notes.push(format!(
                    "the OME-XML gives no PhysicalSize{}: taken as 1; pass --spacing",
                    ["X", "Y", "Z"][k]
                ));
            }
        }
        let units = [
            "PhysicalSizeXUnit",
            "PhysicalSizeYUnit",
            "PhysicalSizeZUnit",
        ]
        .map(|k| p.attribute(k).unwrap_or("µm"));
        if units.iter().any(|u| *u != units[0]) {
            m.notes.push(format!(
                "the OME-XML gives the voxel size in different units per axis ({}): the numbers \
                 are used as they are",
                units.join(", ")
            ));
        }
    }
    // TiffData's lines, counted on from the last one (roxmltree's `text_pos_at` counts from the
    // start each time: quadratic over a map of a TiffData per plane)
    let (mut at, mut at_line) = (0usize, 1u32);
    for t in p
        .children()
        .filter(|n| n.is_element() && local(n) == "TiffData")
    {
        let start = t.range().start;
        at_line += d.as_bytes()[at..start]
            .iter()
            .filter(|&&b| b == b'\n')
            .count() as u32;
        at = start;
        let uuid = t.children().find(|n| n.is_element() && local(n) == "UUID");
        let first = [
            count(&t, "FirstZ", Some(0))?.unwrap_or(0),
            count(&t, "FirstC", Some(0))?.unwrap_or(0),
            count(&t, "FirstT", Some(0))?.unwrap_or(0),
        ];
        m.tiff_data.push(TiffData {
            file: uuid
                .and_then(|u| u.attribute("FileName"))
                .map(str::to_owned),
            uuid: uuid
                .and_then(|u| u.text())
                .map(|s| s.trim().to_owned())
                .filter(|s| !s.is_empty()),
            ifd: count(&t, "IFD", None)?,
            first,
            count: count(&t, "PlaneCount", None)?,
            line: at_line,
        });
    }
    if k > 0 && m.tiff_data.is_empty() {
        return Err(format!(
            "--series {k}: the OME-XML's image {k} has no TiffData: it does not say where its \
             planes are"
        ));
    }
    Ok(m)
}

fn local<'a>(n: &roxmltree::Node<'a, '_>) -> &'a str {
    n.tag_name().name()
}

/// The first `Pixels` element at or below `n`.
fn pixels_of<'a, 'i>(n: roxmltree::Node<'a, 'i>) -> Option<roxmltree::Node<'a, 'i>> {
    n.descendants()
        .find(|c| c.is_element() && local(c) == "Pixels")
}

/// A `FileName` as a path relative to the XML's folder: no root, no prefix (`C:`), so that a
/// file's metadata names files beside it or below it, or above it by `..` as datasets moved
/// together do; absolute names are refused, since they break when a dataset is moved.
pub(crate) fn relative_name(name: &str) -> Result<&Path, String> {
    let p = Path::new(name);
    if name.is_empty() {
        return Err("an empty file name".into());
    }
    if p.components()
        .any(|c| matches!(c, Component::RootDir | Component::Prefix(_)))
    {
        return Err(format!(
            "FileName {name:?} is absolute: OME names the files of a dataset relative to the \
             file that lists them"
        ));
    }
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixels_sizes_order_and_tiff_data() {
        let d = r#"<?xml version="1.0" encoding="UTF-8"?>
<OME xmlns="http://www.openmicroscopy.org/Schemas/OME/2016-06" UUID="urn:uuid:a">
  <Image ID="Image:0"><ome:Pixels xmlns:ome="http://www.openmicroscopy.org/Schemas/OME/2016-06"
      DimensionOrder="XYCTZ" SizeX="7" SizeY="5" SizeZ="4" SizeC="2" SizeT="3"
      PhysicalSizeX="0.5" PhysicalSizeZ="2" PhysicalSizeZUnit="nm">
    <ome:TiffData FirstT="1" IFD="3" PlaneCount="2"><ome:UUID FileName="b&amp;c.ome.tif">urn:uuid:b</ome:UUID></ome:TiffData>
    <TiffData/>
  </ome:Pixels></Image>
  <Image ID="Image:1"><Pixels DimensionOrder="XYZCT" SizeZ="9"/></Image>
</OME>"#;
        let m = parse(d, None).unwrap();
        assert_eq!(m.uuid.as_deref(), Some("urn:uuid:a"));
        assert!(m.has_pixels && m.binary_only.is_none());
        // the first image's Pixels only; C fastest, then T, then Z
        assert_eq!(m.sizes, [4, 2, 3]);
        assert_eq!(m.strides, [6, 1, 2]);
        assert_eq!(m.planes(), 24);
        assert_eq!(m.spacing, Some([0.5, 1.0, 2.0]));
        // two images (the first read); no PhysicalSizeY; units differ
        assert_eq!(m.notes.len(), 3, "{:?}", m.notes);
        assert_eq!(
            m.tiff_data,
            vec![
                TiffData {
                    file: Some("b&c.ome.tif".into()),
                    uuid: Some("urn:uuid:b".into()),
                    ifd: Some(3),
                    first: [0, 0, 1],
                    count: Some(2),
                    line: 6,
                },
                TiffData {
                    file: None,
                    uuid: None,
                    ifd: None,
                    first: [0, 0, 0],
                    count: None,
                    line: 7,
                },
            ]
        );
    }

    #[test]
    fn series_pick_an_image() {
        let d = "<OME><Image><Pixels SizeZ='2'><TiffData PlaneCount='2'/></Pixels></Image>\
                 <Image><Pixels SizeZ='3'><TiffData IFD='2' PlaneCount='3'/></Pixels></Image>\
                 <Image><Pixels SizeZ='4'/></Image></OME>";
        let m = parse(d, None).unwrap();
        assert_eq!((m.sizes[0], m.tiff_data[0].ifd), (2, None));
        assert!(
            m.notes[0].contains("3 images: image 0 read"),
            "{:?}",
            m.notes
        );
        let m = parse(d, Some(1)).unwrap();
        assert_eq!((m.sizes[0], m.tiff_data[0].ifd), (3, Some(2)));
        assert!(m.notes.is_empty());
        for (k, says) in [
            (2, "image 2 has no TiffData"),
            (3, "--series 3: the OME-XML holds 3 images (0..2)"),
        ] {
            match parse(d, Some(k)) {
                Err(e) => assert!(e.contains(says), "{e}"),
                other => panic!("{k}: {other:?}"),
            }
        }
    }

    #[test]
    fn binary_only_and_errors() {
        let m = parse(
            "<OME UUID='urn:uuid:x'><BinaryOnly MetadataFile='set.companion.ome' UUID='urn:uuid:y'/></OME>",
            None,
        )
        .unwrap();
        assert_eq!(m.binary_only.as_deref(), Some("set.companion.ome"));
        assert!(!m.has_pixels);
        for (d, want) in [
            ("<OME><Image><Pixels SizeZ='0'/></Image></OME>", "SizeZ=0"),
            (
                "<OME><Image><Pixels SizeC='two'/></Image></OME>",
                "SizeC=\"two\"",
            ),
            (
                "<OME><Image><Pixels DimensionOrder='XYZZT'/></Image></OME>",
                "DimensionOrder",
            ),
            (
                "<OME><Image><Pixels><TiffData IFD='-1'/></Pixels></Image></OME>",
                "IFD=\"-1\" (line 1)",
            ),
            ("<OME><Image><Pixels></Image></OME>", "cannot be parsed"),
            (
                "<!DOCTYPE OME [<!ENTITY e SYSTEM 'file:///etc/passwd'>]><OME>&e;</OME>",
                "cannot be parsed",
            ),
        ] {
            let e = parse(d, None).unwrap_err();
            assert!(e.contains(want), "{d}: {e}");
        }
    }

    #[test]
    fn large_descriptions_parse_in_linear_time_or_are_refused() {
        // 16 MiB of "Pixels" without a tag, and of `<` (the old hand-written search took
        // minutes on each)
        let d = format!("<OME>{}", "Pixels ".repeat((16 << 20) / 7));
        assert!(parse(&d, None).unwrap_err().contains("cannot be parsed"));
        let d = format!("{}OME", "<".repeat(16 << 20));
        assert!(parse(&d, None).unwrap_err().contains("cannot be parsed"));
        // more elements than the tree may hold: refused by name, not held
        let d = format!("<OME>{}</OME>", "<Plane/>".repeat(MAX_NODES as usize + 1));
        assert!(parse(&d, None).unwrap_err().contains("nodes"));
        // an element of many attributes (roxmltree's duplicate check is quadratic in them)
        let attrs: String = (0..=MAX_ATTRIBUTES).map(|i| format!(" a{i}='1'")).collect();
        let d = format!("<OME><Image{attrs}/></OME>");
        assert!(parse(&d, None).unwrap_err().contains("attributes"));
        // ... also where a `>` in a value would end the tag for a simple scan
        let attrs: String = (0..=MAX_ATTRIBUTES).map(|i| format!(" a{i}='>'")).collect();
        let d = format!("<OME><Image{attrs}/></OME>");
        assert!(parse(&d, None).unwrap_err().contains("attributes"));
        // but `=` and `>` in text, comments, CDATA and values are not attributes
        let text = "=".repeat(2 * MAX_ATTRIBUTES);
        let d = format!(
            "<OME><!-- <a {text}> --><![CDATA[<a {text}>]]><?pi {text}?><Image Name='{text}'>\
             {text}<Pixels SizeZ='2'/></Image></OME>"
        );
        assert_eq!(parse(&d, None).unwrap().sizes[0], 2);
        // namespaces: nested declarations of new prefixes (roxmltree copies those in scope to
        // each declaring element) are refused; thousands of one default namespace are not
        let nested: String = (0..=MAX_NAMESPACE_PREFIXES)
            .map(|i| format!("<e xmlns:p{i}='u'>"))
            .collect();
        let d = format!("<OME>{nested}</OME>");
        assert!(parse(&d, None).unwrap_err().contains("prefixes"));
        let many = "<OriginalMetadata xmlns='openmicroscopy.org/OriginalMetadata'/>".repeat(5000);
        let d = format!("<OME xmlns='x'><Image><Pixels SizeZ='3'/></Image>{many}</OME>");
        assert_eq!(parse(&d, None).unwrap().sizes[0], 3);
        let spaced: String = (0..=MAX_NAMESPACE_PREFIXES)
            .map(|i| format!("<e xmlns:p{i} = 'u'>"))
            .collect();
        let d = format!("<OME>{spaced}</OME>");
        assert!(parse(&d, None).unwrap_err().contains("prefixes"));
        // a long word before many `=` (a scan back from each would be quadratic)
        let d = format!(
            "<OME><a {}{}/></OME>",
            "x".repeat(16 << 20),
            "=".repeat(1000)
        );
        assert!(parse(&d, None).is_err());
        let many = "<a xmlns='u'/>".repeat(MAX_NAMESPACE_DECLARATIONS + 1);
        let d = format!("<OME>{many}</OME>");
        assert!(parse(&d, None).unwrap_err().contains("namespaces"));
        // a plane map of 200 k TiffData on one line (their lines counted from the start each
        // time took minutes)
        let td = "<TiffData IFD='0' PlaneCount='1'/>".repeat(200_000);
        let d = format!("<OME><Image><Pixels SizeZ='200000'>{td}</Pixels></Image></OME>");
        let m = parse(&d, None).unwrap();
        assert_eq!((m.tiff_data.len(), m.tiff_data[199_999].line), (200_000, 1));
        // and lines counted on from one TiffData to the next
        let d =
            "<OME><Image><Pixels SizeZ='2'>\n\n<TiffData/>\n\n<TiffData/></Pixels></Image></OME>";
        let lines: Vec<u32> = parse(d, None)
            .unwrap()
            .tiff_data
            .iter()
            .map(|t| t.line)
            .collect();
        assert_eq!(lines, [3, 5]);
    }

    #[test]
    fn file_names_are_relative() {
        assert_eq!(relative_name("a/b.tif").unwrap(), Path::new("a/b.tif"));
        assert!(relative_name("../t1/b.tif").is_ok());
        assert!(relative_name("/data/b.tif")
            .unwrap_err()
            .contains("absolute"));
        assert!(relative_name("").is_err());
    }
}
