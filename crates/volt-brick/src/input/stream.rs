//! Sources that can only be decoded forward: gzip, bzip2, zlib, text and VTK XML base64 or
//! zlib-block data.

use std::collections::VecDeque;
use std::fs::File;
use std::io::{self, BufRead, BufReader, Read, Seek, SeekFrom};
use std::ops::Range;
use std::path::Path;

use super::layout::{Encoding, Piece};
use super::{alloc, check_box, to_native, DType, Endian, InputError, VolumeDesc, VolumeSource};

/// Decoded bytes we are willing to keep as a cache of recent layers.
pub(crate) const CACHE_BYTES: u64 = 256 << 20;
/// At most this many layers are cached, however small.
const CACHE_LAYERS: u64 = 4;
/// Bytes read from the file at a time by a decoder.
pub(crate) const READ_BUFFER: usize = 256 * 1024;

/// What one stream source may hold: its cache of decoded layers, and its read buffer (with
/// its buffer for skipping decoded bytes, at most [`DISCARD_CHUNK`]). The defaults are a
/// single input's; the pieces of a `.pvti`, many open at once, share them.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Budget {
    pub cache_bytes: u64,
    pub read_buffer: usize,
}

impl Budget {
    pub(crate) const DEFAULT: Budget = Budget {
        cache_bytes: CACHE_BYTES,
        read_buffer: READ_BUFFER,
    };
}
/// Chunk used to throw away decoded bytes we skip over.
const DISCARD_CHUNK: usize = 64 * 1024;

type Decoder = Box<dyn Read + Send>;

/// Opens `path` at `offset` and wraps it in the decoder for `encoding`.
fn open_decoder(
    path: &Path,
    encoding: Encoding,
    offset: u64,
    dtype: DType,
    endian: Endian,
    read_buffer: usize,
) -> Result<Decoder, InputError> {
    let io_err = |action, source| InputError::Io {
        path: path.to_path_buf(),
        action,
        source,
    };
    let mut file = File::open(path).map_err(|e| io_err("cannot open", e))?;
    file.seek(SeekFrom::Start(offset))
        .map_err(|e| io_err("cannot seek", e))?;
    let mut r = BufReader::with_capacity(read_buffer, file);
    Ok(match encoding {
        // Multi-member decoders: concatenated gzip/bzip2 members (pigz, pbzip2, `cat a.gz b.gz`)
        // are one logical stream, as zlib's gzread and teem treat them.
        Encoding::Gzip => Box::new(flate2::bufread::MultiGzDecoder::new(r)),
        Encoding::Bzip2 => Box::new(bzip2::bufread::MultiBzDecoder::new(r)),
        Encoding::Zlib => {
            // MetaIO inflates with automatic header detection, so gzip-wrapped data occurs too.
            let head = r.fill_buf().map_err(|e| io_err("cannot read", e))?;
            if head.starts_with(&[0x1f, 0x8b]) {
                Box::new(flate2::bufread::MultiGzDecoder::new(r))
            } else {
                Box::new(flate2::bufread::ZlibDecoder::new(r))
            }
        }
        Encoding::Text => Box::new(TextDecoder::new(r, dtype, endian)),
        Encoding::VtkXml(a) => super::vti::decoder(r, a),
        Encoding::Raw => Box::new(r),
    })
}

/// Decodes a whole stream to learn its decoded length (needed for `byte skip: -1`).
pub(crate) fn count_decoded(
    path: &Path,
    encoding: Encoding,
    offset: u64,
    dtype: DType,
    endian: Endian,
) -> Result<u64, InputError> {
    let mut r = open_decoder(path, encoding, offset, dtype, endian, READ_BUFFER)?;
    let mut buf = vec![0u8; DISCARD_CHUNK];
    let mut total = 0u64;
    loop {
        match r.read(&mut buf) {
            Ok(0) => return Ok(total),
            Ok(n) => total += n as u64,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(source) => {
                return Err(InputError::Decode {
                    path: path.to_path_buf(),
                    encoding: encoding.name(),
                    offset: total,
                    source,
                })
            }
        }
    }
}

/// A decoder positioned inside one piece.
struct Cursor {
    piece: usize,
    reader: Decoder,
    /// Voxel bytes of the piece already consumed (decoded offset is `skip + pos`).
    pos: u64,
}

/// Streams voxels out of compressed or text data files.
pub(crate) struct StreamSource {
    desc: VolumeDesc,
    encoding: Encoding,
    pieces: Vec<Piece>,
    starts: Vec<u64>,
    cursor: Option<Cursor>,
    /// Recently decoded whole layers (file byte order), oldest first.
    cache: VecDeque<(u64, Vec<u8>)>,
    cache_cap: usize,
    discard: Vec<u8>,
    read_buffer: usize,
}

impl StreamSource {
    pub(crate) fn new(
        desc: VolumeDesc,
        encoding: Encoding,
        pieces: Vec<Piece>,
        budget: Budget,
    ) -> StreamSource {
        let starts = pieces
            .iter()
            .scan(0u64, |acc, p| {
                let s = *acc;
                *acc += p.len;
                Some(s)
            })
            .collect();
        let layer = desc.dims[0] * desc.dims[1] * desc.dtype.size() as u64;
        let cache_cap = (budget.cache_bytes / layer.max(1)).min(CACHE_LAYERS) as usize;
        StreamSource {
            desc,
            encoding,
            pieces,
            starts,
            cursor: None,
            cache: VecDeque::new(),
            cache_cap,
            discard: Vec::new(),
            read_buffer: budget.read_buffer.max(1),
        }
    }

    /// Reads voxel-stream bytes `off..off + buf.len()` (file byte order). Moves the decoder
    /// forward; restarts it (from the start of the piece holding `off`) only when `off` is
    /// behind it.
    fn read_stream(&mut self, mut off: u64, mut buf: &mut [u8]) -> Result<(), InputError> {
        if self.discard.is_empty() {
            self.discard = vec![0u8; DISCARD_CHUNK.min(self.read_buffer)];
        }
        let enc = self.encoding;
        while !buf.is_empty() {
            let idx = self.starts.partition_point(|&s| s <= off) - 1;
            let within = off - self.starts[idx];
            let piece = &self.pieces[idx];
            // The cursor is taken out and put back only on success: after an error its
            // position is unknown, and reusing it would return shifted data.
            let mut c = match self.cursor.take() {
                Some(c) if c.piece == idx && c.pos <= within => c,
                old => {
                    // Drop the old decoder first: it may hold the only handle to a big file.
                    drop(old);
                    let mut reader = open_decoder(
                        &piece.path,
                        enc,
                        piece.offset,
                        self.desc.dtype,
                        self.desc.endian,
                        self.read_buffer,
                    )?;
                    skip_decoded(&mut *reader, piece, enc, 0, piece.skip, &mut self.discard)?;
                    Cursor {
                        piece: idx,
                        reader,
                        pos: 0,
                    }
                }
            };
            if c.pos < within {
                skip_decoded(
                    &mut *c.reader,
                    piece,
                    enc,
                    piece.skip.saturating_add(c.pos),
                    within - c.pos,
                    &mut self.discard,
                )?;
                c.pos = within;
            }
            let n = (piece.len - within).min(buf.len() as u64) as usize;
            let (now, rest) = buf.split_at_mut(n);
            read_full(
                &mut *c.reader,
                now,
                piece,
                enc,
                piece.skip.saturating_add(c.pos),
            )?;
            c.pos += n as u64;
            // (A time series step is followed by the later steps, a VTK array by the later
            // arrays: nothing to check there short of decoding them all.)
            if c.pos == piece.len && piece.ends {
                check_end(&mut *c.reader, piece, enc)?;
            }
            self.cursor = Some(c);
            off += n as u64;
            buf = rest;
        }
        Ok(())
    }

    fn cached(&self, z: u64) -> Option<&[u8]> {
        self.cache
            .iter()
            .find(|(k, _)| *k == z)
            .map(|(_, v)| v.as_slice())
    }

    /// Makes sure layer `z` is in the cache (decoding it if needed).
    fn cache_layer(&mut self, z: u64, layer: usize) -> Result<(), InputError> {
        if self.cached(z).is_some() {
            return Ok(());
        }
        let mut buf = if self.cache.len() >= self.cache_cap {
            self.cache.pop_front().map(|(_, v)| v).unwrap_or_default()
        } else {
            Vec::new()
        };
        if buf.len() != layer {
            buf = alloc(&self.pieces[0].path, layer, "a decoded layer")?;
        }
        self.read_stream(z * layer as u64, &mut buf)?;
        self.cache.push_back((z, buf));
        Ok(())
    }
}

/// Reads exactly `buf.len()` decoded bytes; `decoded` is the decoded offset, for messages.
fn read_full(
    r: &mut dyn Read,
    mut buf: &mut [u8],
    piece: &Piece,
    enc: Encoding,
    mut decoded: u64,
) -> Result<(), InputError> {
    while !buf.is_empty() {
        match r.read(buf) {
            Ok(0) => {
                return Err(InputError::StreamShort {
                    path: piece.path.clone(),
                    encoding: enc.name(),
                    expected: piece.skip.saturating_add(piece.len),
                    found: decoded,
                })
            }
            Ok(n) => {
                decoded += n as u64;
                buf = &mut buf[n..];
            }
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(source) => {
                return Err(InputError::Decode {
                    path: piece.path.clone(),
                    encoding: enc.name(),
                    offset: decoded,
                    source,
                })
            }
        }
    }
    Ok(())
}

fn skip_decoded(
    r: &mut dyn Read,
    piece: &Piece,
    enc: Encoding,
    mut decoded: u64,
    mut n: u64,
    scratch: &mut [u8],
) -> Result<(), InputError> {
    while n > 0 {
        let k = n.min(scratch.len() as u64) as usize;
        read_full(r, &mut scratch[..k], piece, enc, decoded)?;
        decoded += k as u64;
        n -= k as u64;
    }
    Ok(())
}

/// After the last voxel of a piece the stream must end: extra data means the header's dims
/// or type are wrong, and a corrupt trailer (e.g. a gzip CRC mismatch) means the voxels
/// we returned cannot be trusted.
fn check_end(r: &mut dyn Read, piece: &Piece, enc: Encoding) -> Result<(), InputError> {
    let mut one = [0u8; 1];
    loop {
        return match r.read(&mut one) {
            Ok(0) => Ok(()),
            Ok(_) => Err(InputError::StreamLong {
                path: piece.path.clone(),
                encoding: enc.name(),
                expected: piece.skip.saturating_add(piece.len),
            }),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(source) => Err(InputError::Decode {
                path: piece.path.clone(),
                encoding: enc.name(),
                offset: piece.skip.saturating_add(piece.len),
                source,
            }),
        };
    }
}

impl VolumeSource for StreamSource {
    fn desc(&self) -> &VolumeDesc {
        &self.desc
    }

    fn read_box(
        &mut self,
        z: Range<u64>,
        y: Range<u64>,
        x: Range<u64>,
        out: &mut [u8],
    ) -> Result<(), InputError> {
        let (_, ny, nx) = check_box(&self.desc, &z, &y, &x, out.len())?;
        if out.is_empty() {
            return Ok(());
        }
        let s = self.desc.dtype.size();
        let [dx, dy, _] = self.desc.dims;
        // A box fits in memory (it is `out`), and so does a layer once a full-row box does.
        let row = dx as usize * s;
        let layer = row as u64 * dy;
        let out_row = nx * s;
        let out_layer = ny * out_row;
        if x.start == 0 && x.end == dx && y.start == 0 && y.end == dy {
            let layer = layer as usize;
            let mut zi = z.start;
            while zi < z.end {
                let k = (zi - z.start) as usize;
                if let Some(c) = self.cached(zi) {
                    out[k * layer..(k + 1) * layer].copy_from_slice(c);
                    zi += 1;
                    continue;
                }
                // Decode the run of uncached layers straight into `out`.
                let mut zj = zi + 1;
                while zj < z.end && self.cached(zj).is_none() {
                    zj += 1;
                }
                let kj = (zj - z.start) as usize;
                self.read_stream(zi * layer as u64, &mut out[k * layer..kj * layer])?;
                zi = zj;
            }
        } else if self.cache_cap > 0 {
            // Decode whole layers into the cache and copy the box out: keeps the decoder at
            // layer boundaries, and a later box of the same layers needs no restart.
            let layer = layer as usize;
            for (k, zi) in z.clone().enumerate() {
                self.cache_layer(zi, layer)?;
                let Some(src) = self.cached(zi) else {
                    return Err(InputError::Invalid {
                        path: self.pieces[0].path.clone(),
                        message: "internal error: decoded layer missing from cache".into(),
                    });
                };
                let dst = &mut out[k * out_layer..(k + 1) * out_layer];
                for (r, d) in dst.chunks_exact_mut(out_row).enumerate() {
                    let at = (y.start as usize + r) * row + x.start as usize * s;
                    d.copy_from_slice(&src[at..at + out_row]);
                }
            }
        } else {
            // Layers too big to cache: decode forward row by row into `out`, discarding the
            // bytes between, so no buffer beyond `out` is needed.
            for (k, zi) in z.clone().enumerate() {
                let dst = &mut out[k * out_layer..(k + 1) * out_layer];
                for (r, d) in dst.chunks_exact_mut(out_row).enumerate() {
                    let off = zi * layer + (y.start + r as u64) * row as u64 + x.start * s as u64;
                    self.read_stream(off, d)?;
                }
            }
        }
        to_native(out, self.desc.dtype, self.desc.endian);
        Ok(())
    }
}

/// Turns whitespace- (or comma-) separated numbers into binary voxels in `endian` order.
struct TextDecoder<R> {
    inner: R,
    dtype: DType,
    endian: Endian,
    value: [u8; 8],
    value_len: usize,
    value_pos: usize,
    token: Vec<u8>,
}

/// Longest number we accept; anything longer is not a number.
const MAX_TOKEN: usize = 128;

impl<R: BufRead> TextDecoder<R> {
    fn new(inner: R, dtype: DType, endian: Endian) -> Self {
        TextDecoder {
            inner,
            dtype,
            endian,
            value: [0; 8],
            value_len: 0,
            value_pos: 0,
            token: Vec::new(),
        }
    }

    /// Reads the next token into `self.token`; false at end of input.
    fn next_token(&mut self) -> io::Result<bool> {
        self.token.clear();
        loop {
            let buf = self.inner.fill_buf()?;
            if buf.is_empty() {
                return Ok(!self.token.is_empty());
            }
            let mut used = 0;
            let mut complete = false;
            for &b in buf {
                used += 1;
                if b.is_ascii_whitespace() || b == b',' {
                    if !self.token.is_empty() {
                        complete = true;
                        break;
                    }
                } else if self.token.len() >= MAX_TOKEN {
                    return Err(io::Error::new(
                        io::ErrorKind::InvalidData,
                        "text data has a token longer than 128 characters",
                    ));
                } else {
                    self.token.push(b);
                }
            }
            self.inner.consume(used);
            if complete {
                return Ok(true);
            }
        }
    }

    fn encode(&mut self) -> io::Result<()> {
        let text = String::from_utf8_lossy(&self.token);
        let bad = || {
            io::Error::new(
                io::ErrorKind::InvalidData,
                format!("{text:?} is not a valid {} value", self.dtype),
            )
        };
        let big = self.endian == Endian::Big;
        macro_rules! put {
            ($v:expr) => {{
                let b = if big {
                    $v.to_be_bytes()
                } else {
                    $v.to_le_bytes()
                };
                self.value[..b.len()].copy_from_slice(&b);
                self.value_len = b.len();
            }};
        }
        match self.dtype {
            DType::F32 => put!(text.parse::<f64>().map_err(|_| bad())? as f32),
            DType::F64 => put!(text.parse::<f64>().map_err(|_| bad())?),
            int => {
                // Integers written as "3.0" or "1e2" still count when integral.
                let v = match text.parse::<i64>() {
                    Ok(v) => v,
                    Err(_) => {
                        let f = text.parse::<f64>().map_err(|_| bad())?;
                        if f.fract() != 0.0 || !(-9.0e18..9.0e18).contains(&f) {
                            return Err(bad());
                        }
                        f as i64
                    }
                };
                match int {
                    DType::U8 => put!(u8::try_from(v).map_err(|_| bad())?),
                    DType::U16 => put!(u16::try_from(v).map_err(|_| bad())?),
                    DType::I16 => put!(i16::try_from(v).map_err(|_| bad())?),
                    _ => put!(u32::try_from(v).map_err(|_| bad())?),
                }
            }
        }
        self.value_pos = 0;
        Ok(())
    }
}

impl<R: BufRead> Read for TextDecoder<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let mut n = 0;
        while n < buf.len() {
            if self.value_pos == self.value_len {
                if !self.next_token()? {
                    break;
                }
                self.encode()?;
            }
            let k = (buf.len() - n).min(self.value_len - self.value_pos);
            buf[n..n + k].copy_from_slice(&self.value[self.value_pos..self.value_pos + k]);
            self.value_pos += k;
            n += k;
        }
        Ok(n)
    }
}
