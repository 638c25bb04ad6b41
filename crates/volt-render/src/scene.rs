//! Scene files: what to render and how (image, camera path, transfer function, shading,
//! geometry tweaks, quality knobs). `docs/SCENE.md` is the specification of the JSON format;
//! this module parses and validates it and resolves it against a volume into a
//! [`ResolvedScene`].
//!
//! Every field is optional. Every field is public so a command line can override what the
//! file says before calling [`Scene::resolve`] (which validates again).

use std::borrow::Cow;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::camera::{
    self, Camera, CameraError, CameraPath, Interpolation, Keyframe, KeyframePath, Orbit,
};
use crate::transfer::{self, OpacityPoint, TransferError, TransferFunction};

/// Image width used when none is given, pixels.
pub const DEFAULT_WIDTH: u32 = 1024;
/// Image height used when none is given, pixels.
pub const DEFAULT_HEIGHT: u32 = 1024;
/// Largest accepted image side, pixels.
pub const MAX_IMAGE_SIDE: u32 = 65_536;
/// Frames from a keyframe to the next when the keyframe does not say.
pub const DEFAULT_KEYFRAME_FRAMES: usize = 30;
/// Frames of an orbit when the scene does not say.
pub const DEFAULT_ORBIT_FRAMES: usize = 120;
/// Uploads per frame in `capped` mode when the scene does not say.
pub const DEFAULT_CAPPED_UPLOADS: u32 = 256;
/// Smallest accepted ray step, voxels of the sampled level. A step sets the work per ray
/// (samples = length / step): at 1/1024 a ray through a 4096-voxel level takes about four
/// million samples, hours a frame, and finer steps stop adding accuracy because ray
/// positions are `f32` (an ulp is about 1/2048 voxel at 4096 voxels from the origin). The
/// project's finest use is the 1/8-voxel reference of docs/ACCURACY.md, far above this.
pub const MIN_STEP: f64 = 1.0 / 1024.0;
/// Default early ray termination: stop once accumulated opacity reaches this.
pub const DEFAULT_EARLY_TERMINATION: f64 = 0.99;

/// A scene file. See `docs/SCENE.md` for every field, default and unit.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scene {
    /// Output image.
    pub image: Image,
    /// Camera or camera path; `None`: the default three-quarter view of the whole volume.
    pub camera: Option<CameraSpec>,
    /// Colour map, range and opacity.
    pub transfer_function: TransferFunctionSpec,
    /// Gradient shading.
    pub shading: Shading,
    /// Geometry overrides.
    pub volume: Volume,
    /// How missing voxels look.
    pub missing: Missing,
    /// Speed/accuracy knobs.
    pub quality: Quality,
    /// Directory that relative paths (the preset) are resolved against: the scene file's
    /// directory when loaded with [`Scene::load`]. Not part of the file.
    #[serde(skip)]
    pub base_dir: PathBuf,
    /// The file the scene came from, for error messages. Not part of the file.
    #[serde(skip)]
    pub source_path: Option<PathBuf>,
}

/// `image`: output size and background.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Image {
    /// Width in pixels (default 1024).
    pub width: u32,
    /// Height in pixels (default 1024).
    pub height: u32,
    /// Straight RGBA composited behind the volume (default opaque black `[0, 0, 0, 1]`).
    pub background: [f32; 4],
}

impl Default for Image {
    fn default() -> Self {
        Image {
            width: DEFAULT_WIDTH,
            height: DEFAULT_HEIGHT,
            background: [0.0, 0.0, 0.0, 1.0],
        }
    }
}

/// `camera`: one of three forms, told apart by which fields are present: `orbit`,
/// `keyframes` (+ `interpolation`), or a single camera (`position`, `look_at`, `up`,
/// `fov_y_deg`, `orthographic`). Mixing forms is an error.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSpec {
    /// Single camera: eye position, world units (default: the default view's position,
    /// shifted so that it looks at `look_at`).
    pub position: Option<[f64; 3]>,
    /// Single camera: point looked at (default: the volume centre).
    pub look_at: Option<[f64; 3]>,
    /// Single camera: up hint (default `[0, 0, 1]`).
    pub up: Option<[f64; 3]>,
    /// Single camera: vertical field of view, degrees (default 30).
    pub fov_y_deg: Option<f64>,
    /// Single camera: orthographic view height in world units (default: perspective).
    pub orthographic: Option<f64>,
    /// Orbit form.
    pub orbit: Option<OrbitSpec>,
    /// Keyframe form.
    pub keyframes: Option<Vec<KeyframeSpec>>,
    /// Keyframe form: `"catmull-rom"` (default) or `"linear"`.
    pub interpolation: Option<Interpolation>,
}

/// `camera.orbit`: a full turn around the volume centre.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OrbitSpec {
    /// Frames per turn (default 120).
    pub frames: usize,
    /// Degrees above the xy plane, `[-90, 90]` (default 30).
    pub elevation_deg: f64,
    /// Multiplies the distance at which the volume's bounding sphere just fits (default 1).
    pub distance_factor: f64,
    /// Azimuth of frame 0, degrees (default 45).
    pub start_azimuth_deg: f64,
    /// Vertical field of view, degrees (default 30).
    pub fov_y_deg: f64,
    /// Orthographic projection (default false).
    pub orthographic: bool,
}

impl Default for OrbitSpec {
    fn default() -> Self {
        let o = Orbit::default();
        OrbitSpec {
            frames: DEFAULT_ORBIT_FRAMES,
            elevation_deg: o.elevation_deg,
            distance_factor: o.distance_factor,
            start_azimuth_deg: o.start_azimuth_deg,
            fov_y_deg: o.fov_y_deg,
            orthographic: o.orthographic,
        }
    }
}

impl From<&OrbitSpec> for Orbit {
    fn from(o: &OrbitSpec) -> Self {
        Orbit {
            frames: o.frames,
            elevation_deg: o.elevation_deg,
            distance_factor: o.distance_factor,
            start_azimuth_deg: o.start_azimuth_deg,
            fov_y_deg: o.fov_y_deg,
            orthographic: o.orthographic,
        }
    }
}

/// One entry of `camera.keyframes`. Omitted fields repeat the previous keyframe's value (the
/// first keyframe falls back to the single-camera defaults), so a script can change only what
/// moves.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KeyframeSpec {
    /// Eye position, world units.
    pub position: Option<[f64; 3]>,
    /// Point looked at.
    pub look_at: Option<[f64; 3]>,
    /// Up hint.
    pub up: Option<[f64; 3]>,
    /// Vertical field of view, degrees.
    pub fov_y_deg: Option<f64>,
    /// Orthographic view height, world units.
    pub orthographic: Option<f64>,
    /// Frames from this keyframe to the next (default 30; last keyframe: frames showing it,
    /// default 1).
    pub frames: Option<usize>,
}

/// `transfer_function`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TransferFunctionSpec {
    /// Built-in colour map name (default `"viridis"` when no preset is given).
    pub colormap: Option<String>,
    /// ParaView JSON preset file, relative to the scene file's directory.
    pub preset: Option<PathBuf>,
    /// Which preset of the file (default: the first).
    pub preset_name: Option<String>,
    /// `[lo, hi]` in data units the colour map is stretched over (default: the data range).
    pub range: Option<[f64; 2]>,
    /// `[[value, alpha], …]`, values in data units, alpha per `unit_length` (default: the
    /// preset's opacity if it has one, else a ramp from 0 at `lo` to 0.05 at `hi`).
    pub opacity: Option<Vec<OpacityPoint>>,
    /// Length (level-0 voxel index units) a segment must have to get the opacities above
    /// (default 1).
    pub unit_length: f64,
    /// Alias of `missing.color` for ParaView users; give at most one of the two.
    pub nan_color: Option<[f32; 4]>,
}

impl Default for TransferFunctionSpec {
    fn default() -> Self {
        TransferFunctionSpec {
            colormap: None,
            preset: None,
            preset_name: None,
            range: None,
            opacity: None,
            unit_length: 1.0,
            nan_color: None,
        }
    }
}

impl TransferFunctionSpec {
    /// Replace the opacity points from a `V:A,V:A,…` string (the `--opacity` syntax).
    pub fn set_opacity_str(&mut self, text: &str) -> Result<(), TransferError> {
        self.opacity = Some(transfer::parse_opacity_points(text)?);
        Ok(())
    }
}

/// `shading`: Blinn–Phong with a headlight, gradient from central differences.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Shading {
    /// Shade at all (default false: emission–absorption only).
    pub enabled: bool,
    /// Ambient weight (default 0.3).
    pub ambient: f32,
    /// Diffuse weight (default 0.7).
    pub diffuse: f32,
    /// Specular weight (default 0.2).
    pub specular: f32,
    /// Specular exponent (default 32).
    pub shininess: f32,
}

impl Default for Shading {
    fn default() -> Self {
        Shading {
            enabled: false,
            ambient: 0.3,
            diffuse: 0.7,
            specular: 0.2,
            shininess: 32.0,
        }
    }
}

/// `volume`: geometry overrides.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Volume {
    /// Voxel spacing to use instead of the file's, world units per level-0 voxel.
    pub spacing_override: Option<[f64; 3]>,
    /// Multiplies world z (default 1).
    pub vertical_exaggeration: f64,
}

impl Default for Volume {
    fn default() -> Self {
        Volume {
            spacing_override: None,
            vertical_exaggeration: 1.0,
        }
    }
}

impl Volume {
    /// World units per level-0 voxel along each axis: the override or `file_spacing`, with z
    /// multiplied by the vertical exaggeration.
    pub fn world_scale(&self, file_spacing: [f64; 3]) -> [f64; 3] {
        let s = self.spacing_override.unwrap_or(file_spacing);
        [s[0], s[1], s[2] * self.vertical_exaggeration]
    }

    /// How many times longer a voxel is along its longest world axis than along its shortest,
    /// with the axes `(longest, shortest)` (0 = x). Far above 1 the file's axes are usually in
    /// different units (NetCDF coordinates in degrees of longitude and metres of depth), and
    /// the picture is a needle or a sheet.
    pub fn anisotropy(&self, file_spacing: [f64; 3]) -> (f64, usize, usize) {
        let s = self.world_scale(file_spacing);
        let long = (0..3).fold(0, |m, a| if s[a] > s[m] { a } else { m });
        let short = (0..3).fold(0, |m, a| if s[a] < s[m] { a } else { m });
        (s[long] / s[short], long, short)
    }

    /// World position of a level-0 voxel index-space point `p` (voxel `i` spans `[i, i+1)`):
    /// `(origin + p·spacing)`, then z times the exaggeration.
    pub fn world_point(&self, p: [f64; 3], file_spacing: [f64; 3], origin: [f64; 3]) -> [f64; 3] {
        let s = self.spacing_override.unwrap_or(file_spacing);
        [
            origin[0] + p[0] * s[0],
            origin[1] + p[1] * s[1],
            (origin[2] + p[2] * s[2]) * self.vertical_exaggeration,
        ]
    }

    /// World bounding box `(min, max)` of a volume of `dims` level-0 voxels: the corners of
    /// index space `[0, dims]`, which is what [`Scene::resolve`] expects.
    pub fn world_bbox(
        &self,
        dims: [u64; 3],
        file_spacing: [f64; 3],
        origin: [f64; 3],
    ) -> ([f64; 3], [f64; 3]) {
        let a = self.world_point([0.0; 3], file_spacing, origin);
        let b = self.world_point(dims.map(|d| d as f64), file_spacing, origin);
        (
            [a[0].min(b[0]), a[1].min(b[1]), a[2].min(b[2])],
            [a[0].max(b[0]), a[1].max(b[1]), a[2].max(b[2])],
        )
    }
}

/// `missing`: how voxels without data (NaN, fill values, land) look.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Missing {
    /// Straight RGBA, alpha per `unit_length` like the transfer function (default fully
    /// transparent `[0, 0, 0, 0]`: missing voxels are empty space).
    pub color: Option<[f32; 4]>,
}

/// How the working set is refined per frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RefinementMode {
    /// Split and collapse until no exchange pays (batch renders).
    #[default]
    Converged,
    /// At most `uploads_per_frame` uploads per frame (interactive-style runs).
    Capped,
}

/// `quality`: the knobs that trade speed for accuracy.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Quality {
    /// A node is not split once its voxels project under this many pixels (default 1).
    pub pixel_error: f64,
    /// Ray step in voxels of the level being sampled (default 0.5).
    pub step: f64,
    /// Stop a ray once its accumulated opacity reaches this (default 0.99, i.e. remaining
    /// transmittance below 0.01); `null`: never (accuracy runs).
    pub early_termination: Option<f64>,
    /// Device brick cache size, MiB (default `null`: the renderer picks from free device
    /// memory and reports its choice).
    pub cache_mib: Option<u64>,
    /// Brick uploads per frame (default `null`: unlimited in `converged` mode, 256 in `capped`).
    pub uploads_per_frame: Option<u32>,
    /// `"converged"` (default) or `"capped"`.
    pub mode: RefinementMode,
}

impl Default for Quality {
    fn default() -> Self {
        Quality {
            pixel_error: 1.0,
            step: 0.5,
            early_termination: Some(DEFAULT_EARLY_TERMINATION),
            cache_mib: None,
            uploads_per_frame: None,
            mode: RefinementMode::Converged,
        }
    }
}

/// A scene with every default filled in, ready for a renderer.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedScene {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Background, straight RGBA.
    pub background: [f32; 4],
    /// One camera per frame.
    pub camera: CameraPath,
    /// The transfer function (its NaN colour is `missing_color`).
    pub transfer: TransferFunction,
    /// Colour of missing voxels, straight RGBA, alpha per `transfer.unit_length()`.
    pub missing_color: [f32; 4],
    /// Shading.
    pub shading: Shading,
    /// Geometry overrides (see [`Volume::world_bbox`]).
    pub volume: Volume,
    /// Quality knobs; `uploads_per_frame` is filled in for `capped` mode.
    pub quality: Quality,
}

/// Errors of scene files.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// The scene file could not be read.
    // The causes below are in the messages and not also `source`s: a chain printed whole
    // (anyhow's `{:#}`) would say them twice.
    #[error("{}: cannot read scene file: {error}", .path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        error: std::io::Error,
    },
    /// Malformed JSON, an unknown field or a value of the wrong type (serde_json's message).
    #[error("{}:{line}:{column}: {message}", origin(.path))]
    Json {
        /// The file (`None` for a string).
        path: Option<PathBuf>,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// What is wrong.
        message: String,
    },
    /// Well-formed but contradictory or out-of-range content.
    #[error("{}: {field}: {message}", place(.path, *.line, *.column))]
    Invalid {
        /// The file (`None` for a string or a scene built in code).
        path: Option<PathBuf>,
        /// 1-based line of the offending field, when the scene came from text.
        line: Option<usize>,
        /// 1-based column (characters) of the offending field, when the scene came from text.
        column: Option<usize>,
        /// Dotted path of the field, e.g. `camera.keyframes[2].frames`.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// The colour map or preset could not be used.
    #[error("{}: {field}: {error}", place(.path, *.line, *.column))]
    Transfer {
        /// The scene file.
        path: Option<PathBuf>,
        /// 1-based line of the field in the scene file, when known.
        line: Option<usize>,
        /// 1-based column of the field in the scene file, when known.
        column: Option<usize>,
        /// Dotted path of the field.
        field: String,
        /// The underlying error (which carries the preset's own path, line and column).
        error: Box<TransferError>,
    },
}

impl SceneError {
    /// Line in the scene file, if known.
    pub fn line(&self) -> Option<usize> {
        match self {
            SceneError::Json { line, .. } => Some(*line),
            SceneError::Invalid { line, .. } | SceneError::Transfer { line, .. } => *line,
            SceneError::Io { .. } => None,
        }
    }

    /// Column in the scene file, if known.
    pub fn column(&self) -> Option<usize> {
        match self {
            SceneError::Json { column, .. } => Some(*column),
            SceneError::Invalid { column, .. } | SceneError::Transfer { column, .. } => *column,
            SceneError::Io { .. } => None,
        }
    }

    /// The offending field's dotted path, for content errors.
    pub fn field(&self) -> Option<&str> {
        match self {
            SceneError::Invalid { field, .. } | SceneError::Transfer { field, .. } => Some(field),
            _ => None,
        }
    }
}

fn origin(path: &Option<PathBuf>) -> Cow<'_, str> {
    match path {
        Some(p) => p.to_string_lossy(),
        None => Cow::Borrowed("<scene>"),
    }
}

fn place(path: &Option<PathBuf>, line: Option<usize>, column: Option<usize>) -> String {
    match (line, column) {
        (Some(l), Some(c)) => format!("{}:{l}:{c}", origin(path)),
        _ => origin(path).into_owned(),
    }
}

/// A content error before it is given a position.
#[derive(Debug)]
enum Problem {
    Invalid {
        field: String,
        message: String,
    },
    Transfer {
        field: String,
        source: TransferError,
    },
}

fn bad(field: impl Into<String>, message: impl Into<String>) -> Problem {
    Problem::Invalid {
        field: field.into(),
        message: message.into(),
    }
}

/// A camera at `position` that is also the point it looks at (the volume centre unless
/// look_at is given): no view direction.
fn looks_at_itself(field: String, position: [f64; 3]) -> Problem {
    bad(
        field,
        format!(
            "{position:?} is the point looked at (the volume centre unless look_at is given): \
             the view direction is undefined"
        ),
    )
}

fn check_finite3(field: &str, v: &[f64; 3]) -> Result<(), Problem> {
    if v.iter().all(|c| c.is_finite()) {
        Ok(())
    } else {
        Err(bad(field, "must be three finite numbers"))
    }
}

fn check_rgba(field: &str, c: &[f32; 4]) -> Result<(), Problem> {
    if c.iter().all(|x| (0.0..=1.0).contains(x)) {
        Ok(())
    } else {
        Err(bad(
            field,
            format!("components must be within [0, 1], got {c:?}"),
        ))
    }
}

fn check_fov(field: &str, fov: f64) -> Result<(), Problem> {
    if fov > 0.0 && fov < 180.0 {
        Ok(())
    } else {
        Err(bad(
            field,
            format!("must be within (0, 180) degrees, got {fov}"),
        ))
    }
}

fn check_ortho(field: &str, h: f64) -> Result<(), Problem> {
    if h.is_finite() && h > 0.0 {
        Ok(())
    } else {
        Err(bad(
            field,
            format!("view height must be finite and positive, got {h}"),
        ))
    }
}

fn check_up(field: &str, up: &[f64; 3]) -> Result<(), Problem> {
    check_finite3(field, up)?;
    if up.iter().all(|&c| c == 0.0) {
        return Err(bad(field, "must not be the zero vector"));
    }
    Ok(())
}

fn check_positive(field: &str, v: f64, what: &str) -> Result<(), Problem> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(bad(field, format!("must be positive{what}, got {v}")))
    }
}

impl CameraSpec {
    fn validate(&self) -> Result<(), Problem> {
        if self.orbit.is_some() && self.keyframes.is_some() {
            return Err(bad(
                "camera.keyframes",
                "camera.orbit and camera.keyframes are mutually exclusive: give one",
            ));
        }
        let single = [
            ("position", self.position.is_some()),
            ("look_at", self.look_at.is_some()),
            ("up", self.up.is_some()),
            ("fov_y_deg", self.fov_y_deg.is_some()),
            ("orthographic", self.orthographic.is_some()),
        ];
        let form = if self.orbit.is_some() {
            Some(("orbit", "the orbit has its own fov_y_deg and orthographic"))
        } else if self.keyframes.is_some() {
            Some(("keyframes", "set it on the keyframes"))
        } else {
            None
        };
        if let Some((form, hint)) = form {
            if let Some((name, _)) = single.iter().find(|(_, set)| *set) {
                return Err(bad(
                    format!("camera.{name}"),
                    format!("a single-camera field cannot be combined with camera.{form} ({hint})"),
                ));
            }
        }
        if self.interpolation.is_some() && self.keyframes.is_none() {
            return Err(bad(
                "camera.interpolation",
                "only applies to camera.keyframes",
            ));
        }
        if let Some(p) = &self.position {
            check_finite3("camera.position", p)?;
        }
        if let Some(p) = &self.look_at {
            check_finite3("camera.look_at", p)?;
        }
        if let (Some(p), Some(l)) = (&self.position, &self.look_at) {
            if p == l {
                return Err(bad(
                    "camera.look_at",
                    "equals camera.position: the view direction is undefined",
                ));
            }
        }
        if let Some(u) = &self.up {
            check_up("camera.up", u)?;
        }
        if let Some(f) = self.fov_y_deg {
            check_fov("camera.fov_y_deg", f)?;
        }
        if let Some(h) = self.orthographic {
            check_ortho("camera.orthographic", h)?;
        }
        if let Some(o) = &self.orbit {
            if o.frames == 0 {
                return Err(bad("camera.orbit.frames", "must be at least 1"));
            }
            if !(-90.0..=90.0).contains(&o.elevation_deg) {
                return Err(bad(
                    "camera.orbit.elevation_deg",
                    format!("must be within [-90, 90], got {}", o.elevation_deg),
                ));
            }
            check_positive("camera.orbit.distance_factor", o.distance_factor, "")?;
            if !o.start_azimuth_deg.is_finite() {
                return Err(bad("camera.orbit.start_azimuth_deg", "must be finite"));
            }
            check_fov("camera.orbit.fov_y_deg", o.fov_y_deg)?;
        }
        if let Some(ks) = &self.keyframes {
            if ks.is_empty() {
                return Err(bad("camera.keyframes", "needs at least one keyframe"));
            }
            let ortho0 = ks[0].orthographic.is_some();
            // Omitted fields repeat the previous keyframe's: the position and look_at in
            // effect, with the keyframe that gave each, so that a position equal to an
            // inherited look_at (or the reverse) is caught like an explicit one.
            let mut position: Option<([f64; 3], usize)> = None;
            let mut look_at: Option<([f64; 3], usize)> = None;
            for (i, k) in ks.iter().enumerate() {
                let f = |name: &str| format!("camera.keyframes[{i}].{name}");
                if k.frames == Some(0) {
                    return Err(bad(
                        f("frames"),
                        "must be at least 1 (a keyframe with 0 frames would never be shown)",
                    ));
                }
                if let Some(p) = &k.position {
                    check_finite3(&f("position"), p)?;
                }
                if let Some(p) = &k.look_at {
                    check_finite3(&f("look_at"), p)?;
                }
                if let (Some(p), Some(l)) = (&k.position, &k.look_at) {
                    if p == l {
                        return Err(bad(
                            f("look_at"),
                            "equals position: the view direction is undefined",
                        ));
                    }
                }
                position = k.position.map(|p| (p, i)).or(position);
                look_at = k.look_at.map(|l| (l, i)).or(look_at);
                if let (Some((p, pi)), Some((l, li))) = (position, look_at) {
                    if p == l {
                        let (field, from) = if pi == i {
                            (f("position"), format!("the look_at of keyframe {li}"))
                        } else {
                            (f("look_at"), format!("the position of keyframe {pi}"))
                        };
                        return Err(bad(
                            field,
                            format!(
                                "{p:?} equals {from}, which this keyframe inherits: the view \
                                 direction is undefined"
                            ),
                        ));
                    }
                }
                if let Some(u) = &k.up {
                    check_up(&f("up"), u)?;
                }
                if let Some(v) = k.fov_y_deg {
                    check_fov(&f("fov_y_deg"), v)?;
                }
                if let Some(h) = k.orthographic {
                    check_ortho(&f("orthographic"), h)?;
                    if !ortho0 {
                        return Err(bad(
                            f("orthographic"),
                            "keyframe 0 is perspective: all keyframes must use the same projection (give keyframe 0 an orthographic height)",
                        ));
                    }
                }
            }
        }
        Ok(())
    }
}

impl Scene {
    /// Parse and validate a scene from JSON text; relative paths in it are resolved against
    /// `base_dir`. Errors carry line and column: serde_json's for malformed JSON, unknown fields
    /// and wrong types, the offending field's for contradictory content. A preset file is read
    /// here too, so that its errors surface before any rendering.
    pub fn from_json_str(text: &str, base_dir: impl AsRef<Path>) -> Result<Scene, SceneError> {
        Self::parse(text, base_dir.as_ref(), None)
    }

    /// Read, parse and validate a scene file (see [`Scene::from_json_str`]); relative paths in
    /// it are resolved against its directory.
    pub fn load(path: impl AsRef<Path>) -> Result<Scene, SceneError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|error| SceneError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        let base = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        Self::parse(&text, base, Some(path))
    }

    fn parse(text: &str, base_dir: &Path, path: Option<&Path>) -> Result<Scene, SceneError> {
        let path_buf = path.map(Path::to_path_buf);
        // serde reads a struct from a JSON array too (its elements as the fields in order):
        // the scene is one object, so anything else at the top level is refused where it is.
        let start = text.len() - text.trim_start().len();
        if let Some(c) = text[start..].chars().next().filter(|&c| c != '{') {
            let before = &text[..start];
            let line_start = before.rfind('\n').map_or(0, |i| i + 1);
            let what = match c {
                '[' => "an array",
                '"' => "a string",
                _ => "not an object",
            };
            return Err(SceneError::Json {
                path: path_buf,
                line: before.matches('\n').count() + 1,
                column: text[line_start..start].chars().count() + 1,
                message: format!("a scene is one JSON object {{ … }}, this is {what}"),
            });
        }
        let mut scene: Scene = serde_json::from_str(text).map_err(|e| SceneError::Json {
            path: path_buf.clone(),
            line: e.line(),
            column: e.column(),
            message: bare_message(&e),
        })?;
        scene.base_dir = base_dir.to_path_buf();
        scene.source_path = path_buf.clone();
        let with_position = |p: Problem| {
            let field = match &p {
                Problem::Invalid { field, .. } | Problem::Transfer { field, .. } => field.clone(),
            };
            let pos = locate(text, &field);
            scene_error(p, path_buf.clone(), pos)
        };
        scene.check().map_err(&with_position)?;
        scene.check_files().map_err(&with_position)?;
        Ok(scene)
    }

    /// Check the content: ranges of numbers, contradictions between fields, colour map names.
    /// Reads no file. Errors carry the field but no line (see [`Scene::from_json_str`]).
    pub fn validate(&self) -> Result<(), SceneError> {
        self.check()
            .map_err(|p| scene_error(p, self.source_path.clone(), None))
    }

    fn check(&self) -> Result<(), Problem> {
        let im = &self.image;
        for (name, v) in [("image.width", im.width), ("image.height", im.height)] {
            if v == 0 || v > MAX_IMAGE_SIDE {
                return Err(bad(
                    name,
                    format!("must be between 1 and {MAX_IMAGE_SIDE} pixels, got {v}"),
                ));
            }
        }
        check_rgba("image.background", &im.background)?;
        if let Some(c) = &self.camera {
            c.validate()?;
        }

        let tf = &self.transfer_function;
        if tf.colormap.is_some() && tf.preset.is_some() {
            return Err(bad(
                "transfer_function.preset",
                "transfer_function.colormap and transfer_function.preset are mutually exclusive: give one",
            ));
        }
        if let Some(name) = &tf.colormap {
            if let Err(e) = transfer::builtin_colormap(name) {
                return Err(Problem::Transfer {
                    field: "transfer_function.colormap".into(),
                    source: e,
                });
            }
        }
        if tf.preset_name.is_some() && tf.preset.is_none() {
            return Err(bad(
                "transfer_function.preset_name",
                "needs transfer_function.preset",
            ));
        }
        if let Some([lo, hi]) = tf.range {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(bad(
                    "transfer_function.range",
                    format!("must be [lo, hi] with finite lo < hi, got [{lo}, {hi}]"),
                ));
            }
        }
        if let Some(points) = &tf.opacity {
            if points.is_empty() {
                return Err(bad(
                    "transfer_function.opacity",
                    "needs at least one [value, alpha] point (omit it for the default ramp)",
                ));
            }
            for (i, p) in points.iter().enumerate() {
                let field = format!("transfer_function.opacity[{i}]");
                if !p.x.is_finite() {
                    return Err(bad(field, "value must be finite"));
                }
                if !(0.0..=1.0).contains(&p.alpha) {
                    return Err(bad(
                        field,
                        format!("alpha must be within [0, 1], got {}", p.alpha),
                    ));
                }
                if i > 0 && p.x < points[i - 1].x {
                    return Err(bad(
                        field,
                        format!(
                            "values must not decrease: {} comes after {}",
                            p.x,
                            points[i - 1].x
                        ),
                    ));
                }
            }
        }
        check_positive(
            "transfer_function.unit_length",
            tf.unit_length,
            " (level-0 voxels)",
        )?;
        if let Some(c) = &tf.nan_color {
            check_rgba("transfer_function.nan_color", c)?;
        }
        if let Some(c) = &self.missing.color {
            check_rgba("missing.color", c)?;
        }
        if let (Some(a), Some(b)) = (&tf.nan_color, &self.missing.color) {
            if a != b {
                return Err(bad(
                    "transfer_function.nan_color",
                    "contradicts missing.color (both say how missing voxels look): give one",
                ));
            }
        }

        let sh = &self.shading;
        for (name, v) in [
            ("shading.ambient", sh.ambient),
            ("shading.diffuse", sh.diffuse),
            ("shading.specular", sh.specular),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(name, format!("must be finite and >= 0, got {v}")));
            }
        }
        check_positive("shading.shininess", f64::from(sh.shininess), "")?;

        if let Some(s) = &self.volume.spacing_override {
            if !s.iter().all(|c| c.is_finite() && *c > 0.0) {
                return Err(bad(
                    "volume.spacing_override",
                    format!("must be three finite positive numbers, got {s:?}"),
                ));
            }
        }
        check_positive(
            "volume.vertical_exaggeration",
            self.volume.vertical_exaggeration,
            "",
        )?;

        let q = &self.quality;
        check_positive("quality.pixel_error", q.pixel_error, " (pixels)")?;
        check_positive("quality.step", q.step, " (in voxels of the sampled level)")?;
        if q.step < MIN_STEP {
            // A tiny step is not wrong but practically never finishes (see MIN_STEP).
            return Err(bad(
                "quality.step",
                format!(
                    "must be at least 1/1024 = {MIN_STEP} voxel (finer steps take hours a frame \
                     and add no accuracy), got {}",
                    q.step
                ),
            ));
        }
        if let Some(e) = q.early_termination {
            if !(e > 0.0 && e <= 1.0) {
                return Err(bad(
                    "quality.early_termination",
                    format!("must be an opacity within (0, 1], or null for off; got {e}"),
                ));
            }
        }
        if q.cache_mib == Some(0) {
            return Err(bad(
                "quality.cache_mib",
                "must be at least 1 (or null for automatic)",
            ));
        }
        if q.uploads_per_frame == Some(0) {
            return Err(bad(
                "quality.uploads_per_frame",
                "must be at least 1 (or null for the default)",
            ));
        }
        Ok(())
    }

    fn preset_path(&self) -> Option<PathBuf> {
        self.transfer_function
            .preset
            .as_ref()
            .map(|p| self.base_dir.join(p))
    }

    fn load_colormap(&self) -> Result<transfer::Colormap, Problem> {
        let tf = &self.transfer_function;
        if let Some(path) = self.preset_path() {
            transfer::load_paraview_preset(&path, tf.preset_name.as_deref()).map_err(|source| {
                Problem::Transfer {
                    field: "transfer_function.preset".into(),
                    source,
                }
            })
        } else {
            let name = tf.colormap.as_deref().unwrap_or(transfer::DEFAULT_COLORMAP);
            transfer::builtin_colormap(name).map_err(|source| Problem::Transfer {
                field: "transfer_function.colormap".into(),
                source,
            })
        }
    }

    fn check_files(&self) -> Result<(), Problem> {
        self.load_colormap().map(|_| ())
    }

    /// Colour of missing voxels: `missing.color`, else `transfer_function.nan_color`, else
    /// transparent.
    pub fn missing_color(&self) -> [f32; 4] {
        self.missing
            .color
            .or(self.transfer_function.nan_color)
            .unwrap_or([0.0; 4])
    }

    /// Fill in every default for a volume whose valid values span `data_range` and whose world
    /// bounding box (spacing override and vertical exaggeration applied, see
    /// [`Volume::world_bbox`]) is `bbox`. Validates first, and reads the preset file, if any.
    pub fn resolve(
        &self,
        data_range: (f64, f64),
        bbox: ([f64; 3], [f64; 3]),
    ) -> Result<ResolvedScene, SceneError> {
        self.validate()?;
        let err = |p: Problem| scene_error(p, self.source_path.clone(), None);
        let (lo, hi) = bbox;
        if !(lo.iter().chain(hi.iter()).all(|c| c.is_finite())) {
            return Err(err(bad(
                "volume",
                format!("the volume's world bounding box {lo:?}..{hi:?} is not finite"),
            )));
        }
        let aspect = f64::from(self.image.width) / f64::from(self.image.height);
        let camera = self.resolve_camera(bbox, aspect).map_err(err)?;
        let transfer = self.resolve_transfer(data_range).map_err(err)?;
        let mut quality = self.quality;
        if quality.mode == RefinementMode::Capped && quality.uploads_per_frame.is_none() {
            quality.uploads_per_frame = Some(DEFAULT_CAPPED_UPLOADS);
        }
        Ok(ResolvedScene {
            width: self.image.width,
            height: self.image.height,
            background: self.image.background,
            camera,
            transfer,
            missing_color: self.missing_color(),
            shading: self.shading,
            volume: self.volume,
            quality,
        })
    }

    fn resolve_transfer(&self, data_range: (f64, f64)) -> Result<TransferFunction, Problem> {
        let spec = &self.transfer_function;
        let range = match spec.range {
            Some([lo, hi]) => (lo, hi),
            None => widen(data_range).ok_or_else(|| {
                bad(
                    "transfer_function.range",
                    format!(
                        "not given, and the data range [{}, {}] is not usable (an all-missing volume?): set it",
                        data_range.0, data_range.1
                    ),
                )
            })?,
        };
        let cmap = self.load_colormap()?;
        let as_problem = |source| Problem::Transfer {
            field: "transfer_function".into(),
            source,
        };
        TransferFunction::from_colormap(&cmap, range, spec.opacity.clone())
            .and_then(|t| t.with_unit_length(spec.unit_length))
            .map(|t| t.with_nan_color(self.missing_color()))
            .map_err(as_problem)
    }

    fn resolve_camera(
        &self,
        bbox: ([f64; 3], [f64; 3]),
        aspect: f64,
    ) -> Result<CameraPath, Problem> {
        let (lo, hi) = bbox;
        let centre = [
            0.5 * (lo[0] + hi[0]),
            0.5 * (lo[1] + hi[1]),
            0.5 * (lo[2] + hi[2]),
        ];
        // The default view, moved to look at `look_at` from the same direction and distance.
        let default_position = |look_at: [f64; 3], fov: f64| {
            let fit = camera::fit_view(
                lo,
                hi,
                fov,
                aspect,
                camera::DEFAULT_AZIMUTH_DEG,
                camera::DEFAULT_ELEVATION_DEG,
            );
            [
                look_at[0] + fit.position[0] - fit.look_at[0],
                look_at[1] + fit.position[1] - fit.look_at[1],
                look_at[2] + fit.position[2] - fit.look_at[2],
            ]
        };
        let Some(spec) = &self.camera else {
            return Ok(CameraPath::Fixed(camera::fit_view(
                lo,
                hi,
                camera::DEFAULT_FOV_Y_DEG,
                aspect,
                camera::DEFAULT_AZIMUTH_DEG,
                camera::DEFAULT_ELEVATION_DEG,
            )));
        };
        if let Some(o) = &spec.orbit {
            return CameraPath::orbit(&Orbit::from(o), lo, hi, aspect)
                .map_err(|e| bad("camera.orbit", e.to_string()));
        }
        if let Some(ks) = &spec.keyframes {
            let mut out: Vec<Keyframe> = Vec::with_capacity(ks.len());
            for (i, k) in ks.iter().enumerate() {
                let prev = out.last().map(|k| k.camera);
                let fov_y_deg = k
                    .fov_y_deg
                    .or(prev.map(|c| c.fov_y_deg))
                    .unwrap_or(camera::DEFAULT_FOV_Y_DEG);
                let look_at = k.look_at.or(prev.map(|c| c.look_at)).unwrap_or(centre);
                let position = k
                    .position
                    .or(prev.map(|c| c.position))
                    .unwrap_or_else(|| default_position(look_at, fov_y_deg));
                if position == look_at {
                    // Only reachable through the default look_at (the volume centre), which
                    // validation cannot know.
                    return Err(looks_at_itself(
                        format!("camera.keyframes[{i}].position"),
                        position,
                    ));
                }
                let last = i + 1 == ks.len();
                out.push(Keyframe {
                    camera: Camera {
                        position,
                        look_at,
                        up: k.up.or(prev.map(|c| c.up)).unwrap_or(camera::DEFAULT_UP),
                        fov_y_deg,
                        orthographic: k.orthographic.or(prev.and_then(|c| c.orthographic)),
                    },
                    frames: k
                        .frames
                        .unwrap_or(if last { 1 } else { DEFAULT_KEYFRAME_FRAMES }),
                });
            }
            return KeyframePath::new(out, spec.interpolation.unwrap_or_default())
                .map(CameraPath::Keyframes)
                .map_err(|e| match e {
                    CameraError::ZeroFrames { index } => {
                        bad(format!("camera.keyframes[{index}].frames"), e.to_string())
                    }
                    CameraError::MixedProjection { index, .. } => bad(
                        format!("camera.keyframes[{index}].orthographic"),
                        e.to_string(),
                    ),
                    e => bad("camera.keyframes", e.to_string()),
                });
        }
        let fov_y_deg = spec.fov_y_deg.unwrap_or(camera::DEFAULT_FOV_Y_DEG);
        let look_at = spec.look_at.unwrap_or(centre);
        if spec.position == Some(look_at) {
            return Err(looks_at_itself("camera.position".into(), look_at));
        }
        Ok(CameraPath::Fixed(Camera {
            position: spec
                .position
                .unwrap_or_else(|| default_position(look_at, fov_y_deg)),
            look_at,
            up: spec.up.unwrap_or(camera::DEFAULT_UP),
            fov_y_deg,
            orthographic: spec.orthographic,
        }))
    }
}

/// The data range as a transfer-function range; a constant volume (lo == hi) is widened by
/// 0.1 % of its magnitude (at least 1e-3) each way so the range is usable in `f32`.
fn widen((lo, hi): (f64, f64)) -> Option<(f64, f64)> {
    if !(lo.is_finite() && hi.is_finite()) || lo > hi {
        return None;
    }
    if lo < hi {
        return Some((lo, hi));
    }
    let d = lo.abs().max(1.0) * 1e-3;
    Some((lo - d, hi + d))
}

fn scene_error(p: Problem, path: Option<PathBuf>, pos: Option<(usize, usize)>) -> SceneError {
    let (line, column) = (pos.map(|p| p.0), pos.map(|p| p.1));
    match p {
        Problem::Invalid { field, message } => SceneError::Invalid {
            path,
            line,
            column,
            field,
            message,
        },
        Problem::Transfer { field, source } => SceneError::Transfer {
            path,
            line,
            column,
            field,
            error: Box::new(source),
        },
    }
}

fn bare_message(e: &serde_json::Error) -> String {
    let s = e.to_string();
    let suffix = format!(" at line {} column {}", e.line(), e.column());
    s.strip_suffix(&suffix).map(str::to_string).unwrap_or(s)
}

enum Seg<'a> {
    Key(&'a str),
    Index(usize),
}

/// `camera.keyframes[2].frames` → Key(camera), Key(keyframes), Index(2), Key(frames).
fn parse_field(field: &str) -> Vec<Seg<'_>> {
    let mut out = Vec::new();
    for part in field.split('.') {
        let (key, mut rest) = match part.find('[') {
            Some(i) => (&part[..i], &part[i..]),
            None => (part, ""),
        };
        if !key.is_empty() {
            out.push(Seg::Key(key));
        }
        while let Some(stripped) = rest.strip_prefix('[') {
            let Some(end) = stripped.find(']') else { break };
            if let Ok(n) = stripped[..end].parse() {
                out.push(Seg::Index(n));
            }
            rest = &stripped[end + 1..];
        }
    }
    out
}

/// Line and column (1-based, columns in characters) of `field` in JSON `text`: the start of its
/// key, or of the array element, or of the deepest enclosing value present when the field
/// itself is absent (a default). The text has already been parsed by serde_json, so this
/// scanner only needs to be correct for valid JSON; it gives up (None) on anything else.
fn locate(text: &str, field: &str) -> Option<(usize, usize)> {
    let path = parse_field(field);
    let mut s = Scanner {
        b: text.as_bytes(),
        i: 0,
    };
    let offset = s.find(&path)?;
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    Some((line, text[line_start..offset].chars().count() + 1))
}

struct Scanner<'a> {
    b: &'a [u8],
    i: usize,
}

impl<'a> Scanner<'a> {
    fn peek(&self) -> Option<u8> {
        self.b.get(self.i).copied()
    }

    fn ws(&mut self) {
        while matches!(self.peek(), Some(b' ' | b'\t' | b'\r' | b'\n')) {
            self.i += 1;
        }
    }

    /// At a `"`: skip the string, returning its raw (still escaped) contents.
    fn string(&mut self) -> Option<&'a [u8]> {
        if self.peek()? != b'"' {
            return None;
        }
        let start = self.i + 1;
        let mut j = start;
        while j < self.b.len() {
            match self.b[j] {
                b'\\' => j += 2,
                b'"' => {
                    self.i = j + 1;
                    return Some(&self.b[start..j]);
                }
                _ => j += 1,
            }
        }
        None
    }

    fn skip_value(&mut self) -> Option<()> {
        self.ws();
        match self.peek()? {
            b'"' => self.string().map(|_| ()),
            b'{' | b'[' => {
                let mut depth = 0usize;
                loop {
                    match self.peek()? {
                        b'"' => {
                            self.string()?;
                            continue;
                        }
                        b'{' | b'[' => depth += 1,
                        b'}' | b']' => {
                            depth -= 1;
                            if depth == 0 {
                                self.i += 1;
                                return Some(());
                            }
                        }
                        _ => {}
                    }
                    self.i += 1;
                }
            }
            _ => {
                while !matches!(
                    self.peek(),
                    None | Some(b',' | b']' | b'}' | b' ' | b'\t' | b'\r' | b'\n')
                ) {
                    self.i += 1;
                }
                Some(())
            }
        }
    }

    /// With the cursor before a value: the offset where `path` is best found inside it.
    fn find(&mut self, path: &[Seg]) -> Option<usize> {
        self.ws();
        let start = self.i;
        let Some(seg) = path.first() else {
            return Some(start);
        };
        match (seg, self.peek()?) {
            (Seg::Key(k), b'{') => {
                self.i += 1;
                loop {
                    self.ws();
                    if self.peek()? != b'"' {
                        return Some(start);
                    }
                    let key_start = self.i;
                    let key = self.string()?;
                    self.ws();
                    if self.peek()? != b':' {
                        return None;
                    }
                    self.i += 1;
                    if key == k.as_bytes() {
                        if path.len() == 1 {
                            return Some(key_start);
                        }
                        return Some(self.find(&path[1..]).unwrap_or(key_start));
                    }
                    self.skip_value()?;
                    self.ws();
                    if self.peek()? != b',' {
                        return Some(start);
                    }
                    self.i += 1;
                }
            }
            (Seg::Index(n), b'[') => {
                self.i += 1;
                let mut k = 0usize;
                loop {
                    self.ws();
                    if self.peek()? == b']' {
                        return Some(start);
                    }
                    if k == *n {
                        let element = self.i;
                        return Some(self.find(&path[1..]).unwrap_or(element));
                    }
                    self.skip_value()?;
                    self.ws();
                    if self.peek()? != b',' {
                        return Some(start);
                    }
                    self.i += 1;
                    k += 1;
                }
            }
            _ => Some(start),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BBOX: ([f64; 3], [f64; 3]) = ([0.0; 3], [100.0, 80.0, 20.0]);

    fn parse(text: &str) -> Result<Scene, SceneError> {
        Scene::from_json_str(text, ".")
    }

    fn err(text: &str) -> SceneError {
        parse(text).expect_err(text)
    }

    /// A ParaView "Export presets" file, for the docs example that names one.
    const COOL_TO_WARM: &str = r#"[
	{
		"ColorSpace" : "Diverging",
		"Creator" : "Kenneth Moreland",
		"Name" : "Cool to Warm",
		"NanColor" : [ 1, 1, 0 ],
		"RGBPoints" : [ 0, 0.23, 0.299, 0.754, 0.5, 0.865, 0.865, 0.865, 1, 0.706, 0.016, 0.15, ],
	},
]"#;

    #[test]
    fn empty_scene_resolves_to_documented_defaults() {
        let s = parse("{}").unwrap();
        assert_eq!(
            s,
            Scene {
                base_dir: ".".into(),
                ..Scene::default()
            }
        );
        let r = s.resolve((-2.0, 30.0), BBOX).unwrap();
        assert_eq!((r.width, r.height), (1024, 1024));
        assert_eq!(r.background, [0.0, 0.0, 0.0, 1.0]);
        assert_eq!(r.camera.frames(), 1);
        let c = r.camera.camera_at(0);
        assert_eq!(c.look_at, [50.0, 40.0, 10.0]);
        assert_eq!(c.fov_y_deg, 30.0);
        assert_eq!(r.transfer.name(), "viridis");
        assert_eq!(r.transfer.range(), (-2.0, 30.0));
        assert_eq!(r.transfer.opacity(30.0), transfer::DEFAULT_MAX_OPACITY);
        assert_eq!(r.transfer.unit_length(), 1.0);
        assert_eq!(r.missing_color, [0.0; 4]);
        assert_eq!(r.transfer.sample(f32::NAN), [0.0; 4]);
        assert!(!r.shading.enabled);
        assert_eq!(r.quality.step, 0.5);
        assert_eq!(r.quality.early_termination, Some(0.99));
        assert_eq!(r.quality.mode, RefinementMode::Converged);
        assert_eq!(r.quality.uploads_per_frame, None);
        assert_eq!(r.volume.vertical_exaggeration, 1.0);
    }

    #[test]
    fn early_termination_null_turns_it_off() {
        let s = parse(r#"{"quality": {"early_termination": null, "mode": "capped"}}"#).unwrap();
        let r = s.resolve((0.0, 1.0), BBOX).unwrap();
        assert_eq!(r.quality.early_termination, None);
        assert_eq!(r.quality.uploads_per_frame, Some(DEFAULT_CAPPED_UPLOADS));
    }

    #[test]
    fn json_errors_have_line_and_column() {
        // Unknown field on line 3.
        let e = err("{\n  \"image\": {\"width\": 64},\n  \"colour\": 1\n}");
        assert_eq!((e.line(), e.column()), (Some(3), Some(10)), "{e}");
        let msg = e.to_string();
        assert!(
            msg.starts_with("<scene>:3:10: unknown field `colour`"),
            "{msg}"
        );
        assert!(msg.contains("transfer_function"), "{msg}"); // the expected names are listed
                                                             // Unknown nested field.
        let e = err("{\"quality\": {\"stepp\": 1}}");
        assert!(e.to_string().contains("unknown field `stepp`"), "{e}");
        assert_eq!(e.line(), Some(1));
        // Wrong type.
        let e = err("{\n\"image\": {\"width\": \"wide\"}}");
        assert_eq!(e.line(), Some(2));
        assert!(e.to_string().contains("invalid type"), "{e}");
        // Malformed.
        let e = err("{\"image\": {\"width\": 64,}}");
        assert!(matches!(e, SceneError::Json { line: 1, .. }), "{e}");
        let e = err("");
        assert!(matches!(e, SceneError::Json { .. }), "{e}");
        // Not an object at the top level (serde would take an array as the fields in order).
        for (text, pos) in [
            ("[]", (1, 1)),
            ("\n  [{\"width\": 7}]", (2, 3)),
            ("7", (1, 1)),
        ] {
            let e = err(text);
            assert_eq!(
                (e.line(), e.column()),
                (Some(pos.0), Some(pos.1)),
                "{text}: {e}"
            );
            assert!(e.to_string().contains("one JSON object"), "{text}: {e}");
        }
        // Wrong enum value.
        let e = err(r#"{"camera": {"keyframes": [{}], "interpolation": "cubic"}}"#);
        assert!(e.to_string().contains("catmull-rom"), "{e}");
    }

    #[test]
    fn contradictions_are_reported_at_the_field() {
        let text = r#"{
  "camera": {
    "orbit": {"frames": 10},
    "keyframes": [{"position": [1, 2, 3]}]
  }
}"#;
        let e = err(text);
        assert_eq!(e.field(), Some("camera.keyframes"));
        assert_eq!((e.line(), e.column()), (Some(4), Some(5)), "{e}");
        assert!(e.to_string().contains("mutually exclusive"), "{e}");

        let text = r#"{"camera": {"keyframes": [
    {"position": [0, 0, 0], "frames": 5},
    {"position": [1, 0, 0], "frames": 0},
    {"position": [2, 0, 0]}
]}}"#;
        let e = err(text);
        assert_eq!(e.field(), Some("camera.keyframes[1].frames"));
        assert_eq!((e.line(), e.column()), (Some(3), Some(29)), "{e}");
        assert!(e.to_string().contains("at least 1"), "{e}");

        for (text, field, needle) in [
            (r#"{"image": {"width": 0}}"#, "image.width", "between 1 and"),
            (
                r#"{"transfer_function": {"range": [5, 5]}}"#,
                "transfer_function.range",
                "lo < hi",
            ),
            (r#"{"quality": {"step": -0.5}}"#, "quality.step", "positive"),
            (
                r#"{"quality": {"step": 1e-9}}"#,
                "quality.step",
                "at least 1/1024",
            ),
            (
                r#"{"camera": {"orbit": {}, "fov_y_deg": 20}}"#,
                "camera.fov_y_deg",
                "cannot be combined with camera.orbit",
            ),
            (
                r#"{"camera": {"interpolation": "linear"}}"#,
                "camera.interpolation",
                "only applies",
            ),
            (
                r#"{"camera": {"keyframes": [{"position": [0, 0, 1]}, {"orthographic": 3}]}}"#,
                "camera.keyframes[1].orthographic",
                "same projection",
            ),
            (
                r#"{"camera": {"position": [1, 1, 1], "look_at": [1, 1, 1]}}"#,
                "camera.look_at",
                "undefined",
            ),
            (
                r#"{"camera": {"fov_y_deg": 180}}"#,
                "camera.fov_y_deg",
                "(0, 180)",
            ),
            (
                r#"{"transfer_function": {"colormap": "viridis", "preset": "x.json"}}"#,
                "transfer_function.preset",
                "mutually exclusive",
            ),
            (
                r#"{"transfer_function": {"preset_name": "Jet"}}"#,
                "transfer_function.preset_name",
                "needs transfer_function.preset",
            ),
            (
                r#"{"transfer_function": {"opacity": [[0, 0], [1, 1.5]]}}"#,
                "transfer_function.opacity[1]",
                "within [0, 1]",
            ),
            (
                r#"{"transfer_function": {"nan_color": [1, 0, 0, 1]}, "missing": {"color": [0, 0, 0, 0]}}"#,
                "transfer_function.nan_color",
                "contradicts",
            ),
            (
                r#"{"quality": {"early_termination": 1.5}}"#,
                "quality.early_termination",
                "(0, 1]",
            ),
            (
                r#"{"volume": {"vertical_exaggeration": 0}}"#,
                "volume.vertical_exaggeration",
                "positive",
            ),
            (
                r#"{"volume": {"spacing_override": [1, 0, 1]}}"#,
                "volume.spacing_override",
                "positive",
            ),
        ] {
            let e = err(text);
            assert_eq!(e.field(), Some(field), "{text}: {e}");
            assert!(e.to_string().contains(needle), "{text}: {e}");
            assert_eq!(e.line(), Some(1), "{text}: {e}");
            assert!(e.column().unwrap() > 1, "{text}: {e}");
        }
    }

    #[test]
    fn a_position_equal_to_an_inherited_look_at_is_refused_at_the_keyframe() {
        // the reviewer's case: keyframe 1 moves onto the look_at it inherits from keyframe 0
        let text = "{\"camera\":{\"keyframes\":[{\"position\":[1,2,3],\"look_at\":[5,5,5]},\n  {\"position\":[5,5,5]}]}}";
        let e = err(text);
        assert_eq!(e.field(), Some("camera.keyframes[1].position"), "{e}");
        assert_eq!((e.line(), e.column()), (Some(2), Some(4)), "{e}");
        let msg = e.to_string();
        assert!(
            msg.contains("look_at of keyframe 0") && msg.contains("undefined"),
            "{msg}"
        );
        // the reverse: a look_at onto the inherited position
        let e = err(
            r#"{"camera":{"keyframes":[{"position":[1,2,3]},{"look_at":[1,2,3]},{"frames":2}]}}"#,
        );
        assert_eq!(e.field(), Some("camera.keyframes[1].look_at"), "{e}");
        assert!(e.to_string().contains("position of keyframe 0"), "{e}");
        // moving away again is fine
        parse(r#"{"camera":{"keyframes":[{"position":[1,2,3],"look_at":[5,5,5]},{"position":[6,5,5]}]}}"#)
            .unwrap();
        // a position at the default look_at, the volume centre: refused when resolved
        let s = parse(r#"{"camera":{"keyframes":[{"position":[0,0,0]},{"position":[50,40,10]}]}}"#)
            .unwrap();
        let e = s.resolve((0.0, 1.0), BBOX).unwrap_err();
        assert_eq!(e.field(), Some("camera.keyframes[1].position"), "{e}");
        let s = parse(r#"{"camera":{"position":[50,40,10]}}"#).unwrap();
        let e = s.resolve((0.0, 1.0), BBOX).unwrap_err();
        assert_eq!(e.field(), Some("camera.position"), "{e}");
    }

    #[test]
    fn unknown_colormap_in_scene_lists_names() {
        let e = err("{\"transfer_function\": {\n  \"colormap\": \"jet\"}}");
        assert_eq!((e.line(), e.column()), (Some(2), Some(3)), "{e}");
        let msg = e.to_string();
        assert!(msg.contains("viridis") && msg.contains("thermal"), "{msg}");
    }

    #[test]
    fn files_and_presets_relative_to_the_scene() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("presets")).unwrap();
        std::fs::write(dir.path().join("presets/cw.json"), COOL_TO_WARM).unwrap();
        let scene_path = dir.path().join("scene.json");
        std::fs::write(
            &scene_path,
            r#"{"transfer_function": {"preset": "presets/cw.json", "range": [10, 20]}}"#,
        )
        .unwrap();
        let s = Scene::load(&scene_path).unwrap();
        let r = s.resolve((0.0, 1.0), BBOX).unwrap();
        assert_eq!(r.transfer.name(), "Cool to Warm");
        assert_eq!(r.transfer.range(), (10.0, 20.0));
        assert_eq!(r.transfer.color_points()[1].x, 15.0);
        // The preset's yellow NaN colour does not paint missing voxels.
        assert_eq!(r.missing_color, [0.0; 4]);

        // A preset that is missing, or has no such name: error at the field, with the path.
        std::fs::write(
            &scene_path,
            "{\"transfer_function\": {\n \"preset\": \"presets/cw.json\", \"preset_name\": \"Jet\"}}",
        )
        .unwrap();
        let e = Scene::load(&scene_path).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("scene.json:2:2: transfer_function.preset"),
            "{msg}"
        );
        assert!(msg.contains("Cool to Warm"), "{msg}");
        std::fs::write(
            &scene_path,
            r#"{"transfer_function": {"preset": "nope.json"}}"#,
        )
        .unwrap();
        let e = Scene::load(&scene_path).unwrap_err();
        assert!(e.to_string().contains("nope.json"), "{e}");

        // Errors of the scene file itself name it.
        std::fs::write(&scene_path, "{\"image\": 5}").unwrap();
        let e = Scene::load(&scene_path).unwrap_err();
        assert!(e.to_string().contains("scene.json:1:"), "{e}");
        let e = Scene::load(dir.path().join("absent.json")).unwrap_err();
        assert!(matches!(e, SceneError::Io { .. }), "{e}");
    }

    #[test]
    fn keyframes_inherit_and_default_frames() {
        let s = parse(
            r#"{"camera": {"keyframes": [
                {"position": [200, 0, 0], "look_at": [0, 0, 0], "fov_y_deg": 40},
                {"position": [0, 200, 0]},
                {"fov_y_deg": 20, "frames": 3}
            ], "interpolation": "linear"}}"#,
        )
        .unwrap();
        let r = s.resolve((0.0, 1.0), BBOX).unwrap();
        let CameraPath::Keyframes(k) = &r.camera else {
            panic!("{:?}", r.camera)
        };
        assert_eq!(k.frames(), 30 + 30 + 3);
        assert_eq!(k.interpolation(), Interpolation::Linear);
        let ks = k.keyframes();
        assert_eq!(ks[1].camera.look_at, [0.0; 3]);
        assert_eq!(ks[1].camera.fov_y_deg, 40.0);
        assert_eq!(ks[2].camera.position, [0.0, 200.0, 0.0]);
        assert_eq!(ks[2].camera.fov_y_deg, 20.0);
        assert_eq!(r.camera.camera_at(30).position, [0.0, 200.0, 0.0]);
        assert_eq!(r.camera.camera_at(45).fov_y_deg, 30.0);
    }

    #[test]
    fn orbit_and_overrides() {
        let mut s = parse(r#"{"camera": {"orbit": {"frames": 36, "elevation_deg": 10}}}"#).unwrap();
        // A command line edits the public fields, then resolves (which validates again).
        s.image.width = 400;
        s.image.height = 400;
        s.transfer_function.set_opacity_str("0:0,1:0.5").unwrap();
        s.quality.step = 0.25;
        let r = s.resolve((0.0, 1.0), BBOX).unwrap();
        assert_eq!(r.camera.frames(), 36);
        assert_eq!(r.transfer.opacity(1.0), 0.5);
        assert_eq!(r.quality.step, 0.25);
        s.quality.step = -1.0;
        let e = s.resolve((0.0, 1.0), BBOX).unwrap_err();
        assert_eq!(e.field(), Some("quality.step"));
        assert_eq!(e.line(), None);
    }

    #[test]
    fn data_range_edge_cases() {
        let s = parse("{}").unwrap();
        let r = s.resolve((5.0, 5.0), BBOX).unwrap();
        let (lo, hi) = r.transfer.range();
        assert!(lo < 5.0 && hi > 5.0);
        let e = s.resolve((f64::NAN, f64::NAN), BBOX).unwrap_err();
        assert_eq!(e.field(), Some("transfer_function.range"));
        let e = s
            .resolve((0.0, 1.0), ([0.0; 3], [f64::INFINITY; 3]))
            .unwrap_err();
        assert_eq!(e.field(), Some("volume"));
    }

    #[test]
    fn serialised_scene_parses_back() {
        let text = r#"{"camera": {"keyframes": [{"position": [1, 2, 3], "frames": 4}, {}]},
            "transfer_function": {"opacity": [[0, 0], [1, 0.5]], "range": [0, 1]},
            "quality": {"early_termination": null}, "missing": {"color": [1, 0, 0, 1]}}"#;
        let s = parse(text).unwrap();
        let again = parse(&serde_json::to_string_pretty(&s).unwrap()).unwrap();
        assert_eq!(s, again);
    }

    #[test]
    fn world_geometry() {
        let v = Volume {
            spacing_override: None,
            vertical_exaggeration: 100.0,
        };
        assert_eq!(v.world_scale([10.0, 10.0, 0.5]), [10.0, 10.0, 50.0]);
        let (lo, hi) = v.world_bbox([3602, 2394, 80], [10.0, 10.0, 0.5], [0.0, 0.0, -40.0]);
        assert_eq!(lo, [0.0, 0.0, -4000.0]);
        assert_eq!(hi, [36020.0, 23940.0, 0.0]);
        // 10 × 10 × 50 after the exaggeration: z the longest axis, x (the first of the two
        // shortest) the shortest.
        assert_eq!(v.anisotropy([10.0, 10.0, 0.5]), (5.0, 2, 0));
        // Degrees of longitude and latitude against metres of depth (a NetCDF ocean).
        let plain = Volume::default();
        assert_eq!(plain.anisotropy([2.8125, 1.40625, 230.0]).1, 2);
        assert_eq!(plain.anisotropy([2.8125, 1.40625, 230.0]).2, 1);
        assert!((plain.anisotropy([2.8125, 1.40625, 230.0]).0 - 163.555).abs() < 1e-3);
        assert_eq!(plain.anisotropy([0.5, 2.0, 1.0]), (4.0, 1, 0));
        assert_eq!(plain.anisotropy([1.0; 3]), (1.0, 0, 0));
    }

    #[test]
    fn locate_finds_fields() {
        let text = "{\"a\": {\"b\": [1, {\"c\": \"x,}]\"}, {\"d\": 2}]},\n \"e\": 3}";
        assert_eq!(locate(text, "e"), Some((2, 2)));
        assert_eq!(locate(text, "a.b[2].d"), Some((1, 33)));
        assert_eq!(locate(text, "a.b[1]"), Some((1, 17)));
        // Absent: the deepest enclosing value that exists.
        assert_eq!(locate(text, "a.zz"), Some((1, 7)));
        assert_eq!(locate(text, "a.b[9]"), Some((1, 13)));
    }

    fn json_blocks(md: &str) -> Vec<(usize, String)> {
        let mut out = Vec::new();
        let mut current: Option<(usize, String)> = None;
        for (i, line) in md.lines().enumerate() {
            match &mut current {
                None if line.trim() == "```json" => current = Some((i + 1, String::new())),
                None => {}
                Some(_) if line.trim() == "```" => out.push(current.take().unwrap()),
                Some((_, text)) => {
                    text.push_str(line);
                    text.push('\n');
                }
            }
        }
        out
    }

    #[test]
    fn scene_md_examples_parse_and_resolve() {
        let md_path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/SCENE.md");
        let md = std::fs::read_to_string(md_path).expect("docs/SCENE.md");
        let blocks = json_blocks(&md);
        assert!(blocks.len() >= 3, "found {} json blocks", blocks.len());
        // The keyframed example names a preset next to the scene file.
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("presets")).unwrap();
        std::fs::write(dir.path().join("presets/cool-to-warm.json"), COOL_TO_WARM).unwrap();
        for (line, text) in &blocks {
            let s = Scene::from_json_str(text, dir.path())
                .unwrap_or_else(|e| panic!("docs/SCENE.md block at line {line}: {e}"));
            let r = s
                .resolve((-2.0, 32.0), ([0.0; 3], [36020.0, 23940.0, 800.0]))
                .unwrap_or_else(|e| panic!("docs/SCENE.md block at line {line}: {e}"));
            assert!(r.camera.frames() >= 1);
        }
    }
}
