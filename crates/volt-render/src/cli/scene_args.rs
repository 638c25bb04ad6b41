//! The scene options shared by `volt-render` and `volt-render trade`: a scene file and the
//! command-line overrides of its image, camera and transfer function.

use std::path::PathBuf;

use anyhow::{bail, Context};
use volt_render::scene::{OrbitSpec, Scene};
use volt_render::transfer;

/// Scene file and overrides.
#[derive(clap::Args, Debug)]
pub struct SceneArgs {
    /// Scene file (JSON, docs/SCENE.md).
    #[arg(long)]
    pub scene: Option<PathBuf>,
    /// Image size WxH.
    #[arg(long)]
    pub size: Option<String>,
    /// Orbit of N frames, optionally at ELEVATION degrees: N[:ELEVATION].
    #[arg(long)]
    pub orbit: Option<String>,
    /// Built-in colormap (viridis, plasma, inferno, cividis, grayscale, thermal).
    #[arg(long, conflicts_with = "tf")]
    pub colormap: Option<String>,
    /// ParaView JSON preset file.
    #[arg(long)]
    pub tf: Option<PathBuf>,
    /// Opacity points V:A,V:A,… in data units.
    #[arg(long, allow_hyphen_values = true)]
    pub opacity: Option<String>,
    /// Value range LO,HI of the transfer function (default: the data range).
    #[arg(long, allow_hyphen_values = true)]
    pub range: Option<String>,
    /// Gradient shading on.
    #[arg(long)]
    pub shading: bool,
    /// Voxel spacing X,Y,Z to draw with instead of the file's (world units per voxel;
    /// `1,1,1` draws voxels as cubes).
    #[arg(long)]
    pub spacing: Option<String>,
    /// Vertical exaggeration: multiplies world z (e.g. 100 for an ocean in metres).
    #[arg(long, allow_hyphen_values = true)]
    pub exaggeration: Option<f64>,
}

/// Parses a comma-separated list of numbers (`--range`, `--spacing`).
fn numbers(s: &str) -> Result<Vec<f64>, std::num::ParseFloatError> {
    s.split(',').map(|x| x.trim().parse::<f64>()).collect()
}

/// Parses `WxH`.
pub fn parse_size(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("--size must be WxH (e.g. 1920x1080), got {s:?}"))?;
    let w: u32 = w
        .trim()
        .parse()
        .with_context(|| format!("--size: bad width {w:?}"))?;
    let h: u32 = h
        .trim()
        .parse()
        .with_context(|| format!("--size: bad height {h:?}"))?;
    if w == 0 || h == 0 || w > 65536 || h > 65536 {
        bail!("--size {w}x{h}: width and height must be 1..=65536");
    }
    Ok((w, h))
}

impl SceneArgs {
    /// The scene file (or the defaults) with the overrides applied; not yet validated, so
    /// that callers can add their own overrides first.
    pub fn scene(&self) -> anyhow::Result<Scene> {
        let SceneArgs {
            scene,
            size,
            orbit,
            colormap,
            tf,
            opacity,
            range,
            shading,
            spacing,
            exaggeration,
        } = self;
        let mut sc = match scene {
            Some(p) => Scene::load(p)?,
            None => Scene::from_json_str("{}", ".")?,
        };
        if let Some(s) = size {
            let (w, h) = parse_size(s)?;
            sc.image.width = w;
            sc.image.height = h;
        }
        if let Some(o) = orbit {
            let (n, e) = match o.split_once(':') {
                Some((n, e)) => (n, Some(e)),
                None => (o.as_str(), None),
            };
            let frames: usize = n
                .trim()
                .parse()
                .with_context(|| format!("--orbit: bad frame count {n:?}"))?;
            if frames == 0 {
                bail!("--orbit needs at least one frame");
            }
            let mut spec = OrbitSpec {
                frames,
                ..OrbitSpec::default()
            };
            if let Some(e) = e {
                spec.elevation_deg = e
                    .trim()
                    .parse()
                    .with_context(|| format!("--orbit: bad elevation {e:?}"))?;
            }
            let cam = sc.camera.get_or_insert_with(Default::default);
            cam.keyframes = None;
            cam.orbit = Some(spec);
        }
        let t = &mut sc.transfer_function;
        if let Some(c) = colormap {
            transfer::builtin_colormap(c)?;
            t.colormap = Some(c.clone());
            t.preset = None;
        }
        if let Some(p) = tf {
            transfer::load_paraview_preset(p, None).context("--tf")?; // the error names the file
            t.preset = Some(std::fs::canonicalize(p).unwrap_or_else(|_| p.clone()));
            t.colormap = None;
        }
        if let Some(o) = opacity {
            t.set_opacity_str(o)?;
        }
        if let Some(rg) = range {
            let v = numbers(rg).with_context(|| format!("--range must be LO,HI, got {rg:?}"))?;
            if v.len() != 2 || v[0].partial_cmp(&v[1]) != Some(std::cmp::Ordering::Less) {
                bail!("--range must be LO,HI with LO < HI, got {rg:?}");
            }
            t.range = Some([v[0], v[1]]);
        }
        if *shading {
            sc.shading.enabled = true;
        }
        if let Some(sp) = spacing {
            let v = numbers(sp).with_context(|| format!("--spacing must be X,Y,Z, got {sp:?}"))?;
            match v[..] {
                [x, y, z] if [x, y, z].iter().all(|c| c.is_finite() && *c > 0.0) => {
                    sc.volume.spacing_override = Some([x, y, z]);
                }
                _ => bail!("--spacing must be three positive numbers X,Y,Z, got {sp:?}"),
            }
        }
        if let Some(e) = *exaggeration {
            if !(e.is_finite() && e > 0.0) {
                bail!("--exaggeration must be a positive number, got {e}");
            }
            sc.volume.vertical_exaggeration = e;
        }
        Ok(sc)
    }
}
