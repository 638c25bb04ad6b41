//! Which frames this process renders and where they go: output patterns (`frame_%04d.png`),
//! frame ranges, shards (from `--shard I/N` or Slurm array variables) and resume.

use std::path::{Path, PathBuf};

/// Errors in frame selection and output naming.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum FramesError {
    /// Several frames but no `%0Nd` in the output path.
    #[error("{frames} frames need a numbered output pattern such as 'out/frame_%04d.png' (got '{pattern}')")]
    NeedsPattern {
        /// Frames to render.
        frames: usize,
        /// The output given.
        pattern: String,
    },
    /// A malformed pattern, range or shard.
    #[error("{0}")]
    Invalid(String),
}

/// An output path, with or without a printf-style frame number (`%d`, `%04d`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OutputPattern {
    prefix: String,
    suffix: String,
    width: Option<usize>,
}

impl OutputPattern {
    /// Parses `out/frame_%04d.png` (one `%0Nd` or `%d`; `%%` is a literal `%`).
    pub fn parse(s: &str) -> Result<OutputPattern, FramesError> {
        let mut prefix = String::new();
        let mut rest = s;
        while let Some(i) = rest.find('%') {
            prefix.push_str(&rest[..i]);
            let tail = &rest[i + 1..];
            if let Some(t) = tail.strip_prefix('%') {
                prefix.push('%');
                rest = t;
                continue;
            }
            let digits: String = tail.chars().take_while(|c| c.is_ascii_digit()).collect();
            if tail[digits.len()..].starts_with('d') {
                let w = if digits.is_empty() {
                    0
                } else {
                    digits.parse().unwrap_or(0)
                };
                if w > 12 {
                    return Err(FramesError::Invalid(format!(
                        "output pattern '{s}': width {w} is too large"
                    )));
                }
                let after = &tail[digits.len() + 1..];
                if after.replace("%%", "").contains('%') {
                    return Err(FramesError::Invalid(format!(
                        "output pattern '{s}' may hold one %d (or %0Nd) and literal %% only"
                    )));
                }
                return Ok(OutputPattern {
                    prefix,
                    suffix: after.replace("%%", "%"),
                    width: Some(w),
                });
            }
            return Err(FramesError::Invalid(format!(
                "output pattern '{s}': only %d, %0Nd and %% are understood"
            )));
        }
        prefix.push_str(rest);
        Ok(OutputPattern {
            prefix,
            suffix: String::new(),
            width: None,
        })
    }

    /// Whether the pattern numbers frames.
    pub fn is_numbered(&self) -> bool {
        self.width.is_some()
    }

    /// The path of frame `i`.
    pub fn path(&self, i: usize) -> PathBuf {
        match self.width {
            None => PathBuf::from(&self.prefix),
            Some(w) => PathBuf::from(format!("{}{:0w$}{}", self.prefix, i, self.suffix, w = w)),
        }
    }
}

/// Shard `index` of `count` (0-based index).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    /// This shard.
    pub index: usize,
    /// Number of shards.
    pub count: usize,
}

impl Shard {
    /// The whole job.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// Parses `I/N` with 0 ≤ I < N.
    pub fn parse(s: &str) -> Result<Shard, FramesError> {
        let bad =
            || FramesError::Invalid(format!("--shard must be I/N with 0 <= I < N, got '{s}'"));
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }

    /// The shard of a Slurm array task. With `SLURM_ARRAY_TASK_MIN`, `MAX` (and `STEP`, 1 if
    /// absent) the task ids form `min, min+step, …, max`: shard `(id − min)/step` of
    /// `(max − min)/step + 1`. Without them, `SLURM_ARRAY_TASK_COUNT` with ids from 0. Ids that
    /// are not such a range (`--array=1,4,9`) are refused: their shards cannot be known.
    pub fn from_env(get: impl Fn(&str) -> Option<String>) -> Result<Option<Shard>, FramesError> {
        let Some(id) = get("SLURM_ARRAY_TASK_ID") else {
            return Ok(None);
        };
        let num = |k: &str| -> Result<Option<usize>, FramesError> {
            get(k)
                .map(|v| {
                    v.trim()
                        .parse::<usize>()
                        .map_err(|_| FramesError::Invalid(format!("{k}={v} is not a number")))
                })
                .transpose()
        };
        let id: usize = id.trim().parse().map_err(|_| {
            FramesError::Invalid(format!("SLURM_ARRAY_TASK_ID={id} is not a number"))
        })?;
        let step = num("SLURM_ARRAY_TASK_STEP")?.unwrap_or(1).max(1);
        let count_env = num("SLURM_ARRAY_TASK_COUNT")?;
        let (min, count) = match (num("SLURM_ARRAY_TASK_MIN")?, num("SLURM_ARRAY_TASK_MAX")?) {
            (Some(min), Some(max)) if max >= min => (min, (max - min) / step + 1),
            (Some(min), Some(max)) => {
                return Err(FramesError::Invalid(format!(
                    "SLURM_ARRAY_TASK_MAX {max} is below SLURM_ARRAY_TASK_MIN {min}"
                )))
            }
            _ => match count_env {
                Some(c) => (0, c),
                None => {
                    return Err(FramesError::Invalid(
                        "SLURM_ARRAY_TASK_ID is set but neither SLURM_ARRAY_TASK_MIN/MAX nor SLURM_ARRAY_TASK_COUNT".into(),
                    ))
                }
            },
        };
        if let Some(c) = count_env {
            if c != count {
                return Err(FramesError::Invalid(format!(
                    "array task ids are not a regular range (min {min}, step {step}, {count} ids, but SLURM_ARRAY_TASK_COUNT={c}): use --shard I/N"
                )));
            }
        }
        let off = id
            .checked_sub(min)
            .filter(|o| o % step == 0)
            .ok_or_else(|| {
                FramesError::Invalid(format!(
                    "array task {id} is not in the range {min}..=max step {step}"
                ))
            })?;
        let index = off / step;
        if count == 0 || index >= count {
            return Err(FramesError::Invalid(format!(
                "array task {id} is outside the array (min {min}, step {step}, count {count})"
            )));
        }
        Ok(Some(Shard { index, count }))
    }
}

/// Parses `A..B` (end exclusive), `A..=B`, `A..` or a single frame `A`.
pub fn parse_range(s: &str, total: usize) -> Result<std::ops::Range<usize>, FramesError> {
    let bad = || {
        FramesError::Invalid(format!(
            "--frames must be A..B, A..=B, A.. or A (got '{s}')"
        ))
    };
    let r = if let Some((a, b)) = s.split_once("..") {
        let a: usize = if a.is_empty() {
            0
        } else {
            a.parse().map_err(|_| bad())?
        };
        let b: usize = if let Some(b) = b.strip_prefix('=') {
            b.parse::<usize>().map_err(|_| bad())? + 1
        } else if b.is_empty() {
            total
        } else {
            b.parse().map_err(|_| bad())?
        };
        a..b
    } else {
        let a: usize = s.parse().map_err(|_| bad())?;
        a..a + 1
    };
    if r.start >= r.end || r.end > total {
        return Err(FramesError::Invalid(format!(
            "--frames {s} is outside the camera path's {total} frames (0..{total})"
        )));
    }
    Ok(r)
}

/// The frames of `range` that belong to `shard` (round robin, so that neighbouring frames,
/// which cost about the same, spread evenly over the shards).
pub fn shard_frames(range: std::ops::Range<usize>, shard: Shard) -> Vec<usize> {
    range.filter(|f| f % shard.count == shard.index).collect()
}

/// Frames handed out one at a time to whichever worker (GPU) asks first, so that a slow frame
/// holds up only the worker rendering it.
#[derive(Debug)]
pub struct FrameQueue {
    frames: Vec<usize>,
    next: std::sync::atomic::AtomicUsize,
}

impl FrameQueue {
    /// A queue of `frames`, in order.
    pub fn new(frames: Vec<usize>) -> FrameQueue {
        FrameQueue {
            frames,
            next: std::sync::atomic::AtomicUsize::new(0),
        }
    }

    /// The next frame to render, or `None` when all have been handed out.
    pub fn next(&self) -> Option<usize> {
        let i = self.next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        self.frames.get(i).copied()
    }
}

/// Parses `--devices`: `all` (every visible device) or a list `0,1,…` of ordinals, each of
/// which must be below `visible`.
pub fn parse_devices(s: &str, visible: usize) -> Result<Vec<usize>, FramesError> {
    if s.trim() == "all" {
        if visible == 0 {
            return Err(FramesError::Invalid(
                "--devices all: no CUDA device is visible".into(),
            ));
        }
        return Ok((0..visible).collect());
    }
    let mut out = Vec::new();
    for p in s.split(',').map(str::trim) {
        let d: usize = p.parse().map_err(|_| {
            FramesError::Invalid(format!(
                "--devices must be `all` or ordinals 0,1,…, got {s:?}"
            ))
        })?;
        if d >= visible {
            return Err(FramesError::Invalid(format!(
                "--devices: device {d} is absent ({visible} visible: 0..{visible}; CUDA_VISIBLE_DEVICES applies)"
            )));
        }
        if out.contains(&d) {
            return Err(FramesError::Invalid(format!(
                "--devices: device {d} listed twice"
            )));
        }
        out.push(d);
    }
    Ok(out)
}

/// The file name of the provenance sidecar of shard `index` of `count` for the frames of
/// `pattern` (`-o`): `<name>.provenance-<i>of<N>.json`, where `<name>` is the frame file
/// name up to its frame number (`frame_%04d.png` → `frame`), or its stem for one frame
/// (`view.png` → `view`), so that renders of other patterns into one folder keep their own
/// records; `volt-render` when that leaves nothing (`%04d.png`).
pub fn provenance_file(pattern: &str, index: usize, count: usize) -> String {
    let file = Path::new(pattern)
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = match file.find('%') {
        Some(i) => &file[..i],
        None => Path::new(&file)
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or(""),
    };
    let name = name.trim_end_matches(['_', '-', '.', ' ']);
    let name = if name.is_empty() { "volt-render" } else { name };
    format!("{name}.provenance-{index}of{count}.json")
}

/// Whether `p` is a complete PNG frame of `width`×`height`: it decodes to the end (every
/// chunk's CRC, the image data and IEND). Frames are written under a temporary name and
/// renamed, but a file at the path may still come from elsewhere (a copy cut short, another
/// run's size), and `--resume` must not keep such a file as a frame.
pub fn is_complete_png(p: &Path, width: u32, height: u32) -> bool {
    let decode = || -> Option<bool> {
        let f = std::fs::File::open(p).ok()?;
        let mut r = png::Decoder::new(std::io::BufReader::new(f))
            .read_info()
            .ok()?;
        let info = r.info();
        if (info.width, info.height) != (width, height) {
            return Some(false);
        }
        let mut buf = vec![0; r.output_buffer_size()];
        r.next_frame(&mut buf).ok()?;
        r.finish().ok()?;
        Some(true)
    };
    std::fs::metadata(p).is_ok_and(|m| m.is_file()) && decode() == Some(true)
}

/// Whether `p` is a complete float image as [`crate::image::Image::write_npy`] writes for a
/// `width`×`height` frame: a regular file of exactly the header plus `width·height·16` bytes.
pub fn is_complete_npy(p: &Path, width: u32, height: u32) -> bool {
    let want = crate::image::npy_len(width, height);
    std::fs::metadata(p).is_ok_and(|m| m.is_file() && m.len() == want)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns() {
        let p = OutputPattern::parse("out/frame_%04d.png").unwrap();
        assert!(p.is_numbered());
        assert_eq!(p.path(7), PathBuf::from("out/frame_0007.png"));
        assert_eq!(
            OutputPattern::parse("a%db").unwrap().path(12),
            PathBuf::from("a12b")
        );
        let p = OutputPattern::parse("view.png").unwrap();
        assert!(!p.is_numbered());
        assert_eq!(p.path(3), PathBuf::from("view.png"));
        assert_eq!(
            OutputPattern::parse("100%%_%02d.png").unwrap().path(1),
            PathBuf::from("100%_01.png")
        );
        assert!(OutputPattern::parse("a%s.png").is_err());
        assert!(OutputPattern::parse("a%d%d.png").is_err());
    }

    #[test]
    fn shards_and_slurm() {
        assert_eq!(Shard::parse("1/4").unwrap(), Shard { index: 1, count: 4 });
        assert!(Shard::parse("4/4").is_err());
        assert!(Shard::parse("x").is_err());
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| {
                pairs
                    .iter()
                    .find(|(a, _)| *a == k)
                    .map(|(_, v)| v.to_string())
            }
        };
        assert_eq!(Shard::from_env(env(&[])).unwrap(), None);
        assert_eq!(
            Shard::from_env(env(&[
                ("SLURM_ARRAY_TASK_ID", "2"),
                ("SLURM_ARRAY_TASK_COUNT", "4")
            ]))
            .unwrap(),
            Some(Shard { index: 2, count: 4 })
        );
        // ids 10..=13: count from min/max
        assert_eq!(
            Shard::from_env(env(&[
                ("SLURM_ARRAY_TASK_ID", "12"),
                ("SLURM_ARRAY_TASK_MIN", "10"),
                ("SLURM_ARRAY_TASK_MAX", "13")
            ]))
            .unwrap(),
            Some(Shard { index: 2, count: 4 })
        );
        assert!(Shard::from_env(env(&[
            ("SLURM_ARRAY_TASK_ID", "5"),
            ("SLURM_ARRAY_TASK_COUNT", "4")
        ]))
        .is_err());
    }

    #[test]
    fn the_queue_hands_each_frame_to_one_worker_and_fast_workers_take_more() {
        let q = FrameQueue::new((0..40).collect());
        let done = std::sync::Mutex::new(Vec::new());
        std::thread::scope(|s| {
            for (w, ms) in [(0usize, 1u64), (1, 4), (2, 12)] {
                let (q, done) = (&q, &done);
                s.spawn(move || {
                    while let Some(f) = q.next() {
                        std::thread::sleep(std::time::Duration::from_millis(ms));
                        done.lock().unwrap().push((w, f));
                    }
                });
            }
        });
        let done = done.into_inner().unwrap();
        let mut frames: Vec<usize> = done.iter().map(|&(_, f)| f).collect();
        frames.sort();
        assert_eq!(frames, (0..40).collect::<Vec<_>>());
        let count = |w| done.iter().filter(|&&(x, _)| x == w).count();
        assert!(
            count(0) > count(2),
            "dynamic hand-out: {} vs {}",
            count(0),
            count(2)
        );
        assert_eq!(q.next(), None);
    }

    #[test]
    fn provenance_files_are_named_after_the_frames() {
        assert_eq!(
            provenance_file("out/frame_%04d.png", 0, 1),
            "frame.provenance-0of1.json"
        );
        assert_eq!(
            provenance_file("f-%03d.png", 2, 4),
            "f.provenance-2of4.json"
        );
        assert_eq!(
            provenance_file("view.png", 0, 1),
            "view.provenance-0of1.json"
        );
        assert_eq!(
            provenance_file("a/%04d.png", 0, 1),
            "volt-render.provenance-0of1.json"
        );
        assert_ne!(
            provenance_file("a_%04d.png", 0, 1),
            provenance_file("b_%04d.png", 0, 1)
        );
    }

    #[test]
    fn only_whole_frames_of_the_size_count_as_complete() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f.png");
        assert!(!is_complete_png(&p, 6, 4), "absent");
        let im = crate::image::Image::filled(6, 4, [0.5, 0.25, 0.0, 1.0]);
        im.write_png(&p).unwrap();
        assert!(is_complete_png(&p, 6, 4));
        assert!(!is_complete_png(&p, 4, 6), "another size");
        let bytes = std::fs::read(&p).unwrap();
        for cut in [0, 8, 40, bytes.len() - 12, bytes.len() - 1] {
            std::fs::write(&p, &bytes[..cut]).unwrap();
            assert!(!is_complete_png(&p, 6, 4), "cut to {cut} bytes");
        }
        std::fs::write(&p, b"garbage, not a PNG at all").unwrap();
        assert!(!is_complete_png(&p, 6, 4));
        let q = dir.path().join("f.npy");
        assert!(!is_complete_npy(&q, 6, 4));
        im.write_npy(&q).unwrap();
        assert!(is_complete_npy(&q, 6, 4));
        assert!(!is_complete_npy(&q, 6, 5));
        let bytes = std::fs::read(&q).unwrap();
        std::fs::write(&q, &bytes[..bytes.len() - 1]).unwrap();
        assert!(!is_complete_npy(&q, 6, 4));
    }

    #[test]
    fn devices() {
        assert_eq!(parse_devices("all", 3).unwrap(), vec![0, 1, 2]);
        assert_eq!(parse_devices("1, 0", 2).unwrap(), vec![1, 0]);
        let e = parse_devices("0,2", 2).unwrap_err().to_string();
        assert!(e.contains("device 2 is absent"), "{e}");
        assert!(parse_devices("0,0", 2).is_err());
        assert!(parse_devices("all", 0).is_err());
        assert!(parse_devices("x", 2).is_err());
    }

    #[test]
    fn ranges_and_sharding_cover_every_frame_once() {
        assert_eq!(parse_range("2..5", 10).unwrap(), 2..5);
        assert_eq!(parse_range("2..=5", 10).unwrap(), 2..6);
        assert_eq!(parse_range("3..", 10).unwrap(), 3..10);
        assert_eq!(parse_range("4", 10).unwrap(), 4..5);
        assert!(parse_range("8..12", 10).is_err());
        assert!(parse_range("5..5", 10).is_err());
        let mut all: Vec<usize> = (0..3)
            .flat_map(|i| shard_frames(0..10, Shard { index: i, count: 3 }))
            .collect();
        all.sort();
        assert_eq!(all, (0..10).collect::<Vec<_>>());
    }
}
