//! Cameras, primary rays and camera paths.
//!
//! Everything is in world units (level-0 voxel index × spacing, z × vertical exaggeration; see
//! `docs/SCENE.md`) and `f64`: a camera a million volume sizes away must still produce distinct,
//! finite rays. World +z is up by default.
//!
//! View directions are given as azimuth and elevation around a centre (see
//! [`view_direction`]): azimuth 0° puts the camera on the −y side looking towards +y with +x to
//! the right; azimuth grows counter-clockwise seen from above (90°: camera on the +x side);
//! elevation is the angle above the xy plane.

use serde::{Deserialize, Serialize};

/// Vertical field of view used when none is given, degrees.
pub const DEFAULT_FOV_Y_DEG: f64 = 30.0;
/// Up vector used when none is given.
pub const DEFAULT_UP: [f64; 3] = [0.0, 0.0, 1.0];
/// Azimuth of the default three-quarter view, degrees.
pub const DEFAULT_AZIMUTH_DEG: f64 = 45.0;
/// Elevation of the default three-quarter view, degrees.
pub const DEFAULT_ELEVATION_DEG: f64 = 30.0;

// Field of view is clamped into this range when rays are made, so that a bad value can never
// produce an infinite or NaN direction (validation of user input happens in the scene).
const MIN_FOV_DEG: f64 = 1e-9;
const MAX_FOV_DEG: f64 = 179.999;

type V3 = [f64; 3];

fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn lerp3(a: V3, b: V3, t: f64) -> V3 {
    add(a, scale(sub(b, a), t))
}
fn finite3(a: V3) -> bool {
    a.iter().all(|c| c.is_finite())
}
/// Length without overflow or underflow for any finite vector.
fn norm(a: V3) -> f64 {
    let m = a.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    if m == 0.0 || !m.is_finite() {
        return m;
    }
    let s = scale(a, 1.0 / m);
    m * dot(s, s).sqrt()
}
/// Unit vector, or `None` for a zero or non-finite vector. Scaling by the largest component
/// first keeps vectors like 1e-300 or 1e300 normalisable.
fn normalize(a: V3) -> Option<V3> {
    let m = a.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    if m == 0.0 || !m.is_finite() {
        return None;
    }
    let s = scale(a, 1.0 / m);
    Some(scale(s, 1.0 / dot(s, s).sqrt()))
}
fn distance(a: V3, b: V3) -> f64 {
    norm(sub(a, b))
}

/// A pinhole (perspective) or orthographic camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    /// Eye position, world units.
    pub position: [f64; 3],
    /// Point looked at, world units.
    pub look_at: [f64; 3],
    /// Up hint; only its component perpendicular to the view direction matters. When it is
    /// parallel to the view direction (or zero), the world axis least aligned with the view is
    /// used instead (z, then y, then x on ties).
    pub up: [f64; 3],
    /// Vertical field of view, degrees (ignored when orthographic).
    pub fov_y_deg: f64,
    /// `Some(h)`: orthographic with a view `h` world units high; `None`: perspective.
    #[serde(default)]
    pub orthographic: Option<f64>,
}

/// A primary ray: `origin + t·dir`, `t ≥ 0`, `dir` of unit length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    /// Start of the ray, world units (the eye, or a point of the image plane when orthographic).
    pub origin: [f64; 3],
    /// Unit direction.
    pub dir: [f64; 3],
}

impl Ray {
    /// The point at parameter `t` (world units along the ray).
    pub fn at(&self, t: f64) -> [f64; 3] {
        add(self.origin, scale(self.dir, t))
    }
}

/// Orthonormal camera frame: `right × up = −forward` (right-handed, looking down −z in camera
/// space, as OpenGL).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Basis {
    /// Image +x.
    pub right: [f64; 3],
    /// Image up (the image's y grows downwards, against this).
    pub up: [f64; 3],
    /// View direction.
    pub forward: [f64; 3],
}

/// Up vector perpendicular to `forward`, falling back to a world axis when `up` is unusable.
fn orthogonal_up(forward: V3, up: V3) -> V3 {
    if let Some(u) = normalize(up) {
        let perp = sub(u, scale(forward, dot(u, forward)));
        // Below this the hint is parallel for practical purposes and the direction of `perp`
        // is mostly rounding noise.
        if norm(perp) > 1e-9 {
            if let Some(p) = normalize(perp) {
                return p;
            }
        }
    }
    let axes = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]];
    let mut best = axes[0];
    let mut best_dot = f64::INFINITY;
    for a in axes {
        let d = dot(a, forward).abs();
        if d < best_dot - 1e-12 {
            best = a;
            best_dot = d;
        }
    }
    let perp = sub(best, scale(forward, dot(best, forward)));
    normalize(perp).unwrap_or([0.0, 0.0, 1.0])
}

fn basis_from(forward: V3, up: V3) -> Basis {
    let up = orthogonal_up(forward, up);
    let right = normalize(cross(forward, up)).unwrap_or([1.0, 0.0, 0.0]);
    // Re-derive up so the frame is orthonormal to rounding.
    let up = cross(right, forward);
    Basis { right, up, forward }
}

/// The field of view actually used: clamped to 1e-9°…179.999° (NaN → the default), shared with
/// the GPU ray generator so both backends cast the same rays.
pub fn sane_fov(fov_y_deg: f64) -> f64 {
    if fov_y_deg.is_nan() {
        DEFAULT_FOV_Y_DEG
    } else {
        fov_y_deg.clamp(MIN_FOV_DEG, MAX_FOV_DEG)
    }
}

impl Camera {
    /// A perspective camera with the default up vector and field of view.
    pub fn looking_at(position: [f64; 3], look_at: [f64; 3]) -> Camera {
        Camera {
            position,
            look_at,
            up: DEFAULT_UP,
            fov_y_deg: DEFAULT_FOV_Y_DEG,
            orthographic: None,
        }
    }

    /// The camera frame. When `position == look_at` the camera looks along +y (the default
    /// azimuth-0 direction) rather than producing NaN.
    pub fn basis(&self) -> Basis {
        let forward = normalize(sub(self.look_at, self.position)).unwrap_or([0.0, 1.0, 0.0]);
        basis_from(forward, self.up)
    }

    /// Distance from the eye to the point looked at.
    pub fn view_distance(&self) -> f64 {
        distance(self.look_at, self.position)
    }

    /// The ray through pixel `(px, py)` of a `width × height` image: the ray passes through the
    /// pixel's centre `(px + 0.5, py + 0.5)` (pass fractional offsets for jitter); image y grows
    /// downwards. Perspective rays start at the eye; orthographic rays start on the plane through
    /// the eye perpendicular to the view and all share its direction. Always finite for a finite
    /// camera, whatever the field of view (clamped to 1e-9°…179.999°) or orientation.
    pub fn ray(&self, px: f64, py: f64, width: u32, height: u32) -> Ray {
        let b = self.basis();
        let (w, h) = (f64::from(width.max(1)), f64::from(height.max(1)));
        let aspect = w / h;
        // Screen coordinates in [-1, 1], +1 at the right and top edges.
        let sx = (px + 0.5) / w * 2.0 - 1.0;
        let sy = 1.0 - (py + 0.5) / h * 2.0;
        match self.orthographic {
            Some(height_world) => {
                let half = if height_world.is_finite() && height_world > 0.0 {
                    0.5 * height_world
                } else {
                    0.5
                };
                let offset = add(scale(b.right, sx * half * aspect), scale(b.up, sy * half));
                Ray {
                    origin: add(self.position, offset),
                    dir: b.forward,
                }
            }
            None => {
                let t = (0.5 * sane_fov(self.fov_y_deg)).to_radians().tan();
                let d = add(
                    b.forward,
                    add(scale(b.right, sx * t * aspect), scale(b.up, sy * t)),
                );
                Ray {
                    origin: self.position,
                    dir: normalize(d).unwrap_or(b.forward),
                }
            }
        }
    }

    /// World-space size of one pixel (vertically) at `point` in an image `height` pixels high:
    /// what a voxel must exceed to be worth refining. Perspective: `2·z·tan(fov/2)/height` with
    /// `z` the depth of `point` along the view (points at or behind the eye get the size at a
    /// depth of 1e-9 of the view distance); orthographic: `h/height`.
    pub fn pixel_footprint(&self, point: [f64; 3], height: u32) -> f64 {
        let h = f64::from(height.max(1));
        if let Some(oh) = self.orthographic {
            return oh.abs() / h;
        }
        let b = self.basis();
        let depth = dot(sub(point, self.position), b.forward);
        let min_depth = 1e-9 * self.view_distance().max(f64::MIN_POSITIVE);
        let t = (0.5 * sane_fov(self.fov_y_deg)).to_radians().tan();
        2.0 * depth.max(min_depth) * t / h
    }
}

/// Unit vector from a centre towards a camera at `azimuth_deg`, `elevation_deg` (see the module
/// documentation for the convention).
pub fn view_direction(azimuth_deg: f64, elevation_deg: f64) -> [f64; 3] {
    let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
    [el.cos() * az.sin(), -el.cos() * az.cos(), el.sin()]
}

/// Up vector for a camera at `azimuth_deg`, `elevation_deg` looking at the centre: the
/// direction of increasing elevation. It is perpendicular to the view even straight above or
/// below, where world +z would be degenerate.
fn orbit_up(azimuth_deg: f64, elevation_deg: f64) -> V3 {
    let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
    [-el.sin() * az.sin(), el.sin() * az.cos(), el.cos()]
}

/// Distance at which a sphere of `radius` fits the view of a perspective camera with vertical
/// field of view `fov_y_deg` and image aspect `width/height`: `radius / sin(θ/2)`, with `θ` the
/// smaller of the vertical and horizontal fields of view.
pub fn fit_distance(radius: f64, fov_y_deg: f64, aspect: f64) -> f64 {
    let half_y = 0.5 * sane_fov(fov_y_deg).to_radians();
    let aspect = if aspect.is_finite() && aspect > 0.0 {
        aspect
    } else {
        1.0
    };
    let half_x = (half_y.tan() * aspect).atan();
    radius / half_y.min(half_x).sin()
}

/// Bounding-sphere centre and radius of a box. A degenerate box gets radius 0.5 (half a voxel
/// at unit spacing) so the camera still has somewhere to stand.
fn bounding_sphere(bbox_min: V3, bbox_max: V3) -> (V3, f64) {
    let centre = scale(add(bbox_min, bbox_max), 0.5);
    let r = 0.5 * distance(bbox_max, bbox_min);
    (centre, if r > 0.0 && r.is_finite() { r } else { 0.5 })
}

/// A perspective camera at `azimuth_deg`, `elevation_deg` around the box centre, far enough
/// that the box's bounding sphere fits both the vertical and horizontal field of view.
pub fn fit_view(
    bbox_min: [f64; 3],
    bbox_max: [f64; 3],
    fov_y_deg: f64,
    aspect: f64,
    azimuth_deg: f64,
    elevation_deg: f64,
) -> Camera {
    let (centre, r) = bounding_sphere(bbox_min, bbox_max);
    let d = fit_distance(r, fov_y_deg, aspect);
    Camera {
        position: add(centre, scale(view_direction(azimuth_deg, elevation_deg), d)),
        look_at: centre,
        up: orbit_up(azimuth_deg, elevation_deg),
        fov_y_deg,
        orthographic: None,
    }
}

/// The default three-quarter view (azimuth [`DEFAULT_AZIMUTH_DEG`], elevation
/// [`DEFAULT_ELEVATION_DEG`]) fitting the whole box's bounding sphere in a square view of
/// vertical field of view `fov_y_deg` (wider images fit too; for portrait images use
/// [`fit_view`] with the aspect).
pub fn fit_default(bbox_min: [f64; 3], bbox_max: [f64; 3], fov_y_deg: f64) -> Camera {
    fit_view(
        bbox_min,
        bbox_max,
        fov_y_deg,
        1.0,
        DEFAULT_AZIMUTH_DEG,
        DEFAULT_ELEVATION_DEG,
    )
}

/// Errors building camera paths.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraError {
    /// A keyframe path with no keyframes.
    #[error("a camera path needs at least one keyframe")]
    NoKeyframes,
    /// A keyframe with `frames == 0`.
    #[error("keyframe {index}: frames must be at least 1")]
    ZeroFrames {
        /// 0-based keyframe index.
        index: usize,
    },
    /// Keyframes mixing perspective and orthographic projection.
    #[error("keyframe {index} is {} but keyframe 0 is {}: all keyframes must be perspective or all orthographic", proj(*.orthographic), proj(!*.orthographic))]
    MixedProjection {
        /// 0-based keyframe index.
        index: usize,
        /// Whether keyframe `index` is orthographic.
        orthographic: bool,
    },
    /// Any other unusable value.
    #[error("{0}")]
    Invalid(String),
}

fn proj(orthographic: bool) -> &'static str {
    if orthographic {
        "orthographic"
    } else {
        "perspective"
    }
}

/// A camera and the number of frames from it to the next keyframe.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Keyframe {
    /// The camera shown exactly at this keyframe's first frame.
    pub camera: Camera,
    /// Frames from this keyframe (included) to the next (excluded). For the last keyframe: how
    /// many frames show it (normally 1).
    pub frames: usize,
}

/// How positions move between keyframes. Orientation is always slerped and the field of view
/// (or orthographic height) always interpolated linearly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Interpolation {
    /// Centripetal Catmull-Rom (α = 0.5) through the keyframe positions: no cusps or
    /// self-intersections within a segment, unlike the uniform variant with uneven spacing.
    /// End segments use a mirrored neighbour.
    #[default]
    CatmullRom,
    /// Straight lines between keyframe positions.
    Linear,
}

type Quat = [f64; 4]; // w, x, y, z

/// Rotation taking camera space (x right, y up, z back) to world space.
fn quat_from_basis(b: &Basis) -> Quat {
    let (r, u, k) = (b.right, b.up, scale(b.forward, -1.0));
    // m[row][col] with columns right, up, back.
    let m = [[r[0], u[0], k[0]], [r[1], u[1], k[1]], [r[2], u[2], k[2]]];
    let trace = m[0][0] + m[1][1] + m[2][2];
    // Shepperd's method: divide by the largest of the four candidates for stability.
    let q = if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (m[2][1] - m[1][2]) / s,
            (m[0][2] - m[2][0]) / s,
            (m[1][0] - m[0][1]) / s,
        ]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [
            (m[2][1] - m[1][2]) / s,
            0.25 * s,
            (m[0][1] + m[1][0]) / s,
            (m[0][2] + m[2][0]) / s,
        ]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [
            (m[0][2] - m[2][0]) / s,
            (m[0][1] + m[1][0]) / s,
            0.25 * s,
            (m[1][2] + m[2][1]) / s,
        ]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [
            (m[1][0] - m[0][1]) / s,
            (m[0][2] + m[2][0]) / s,
            (m[1][2] + m[2][1]) / s,
            0.25 * s,
        ]
    };
    quat_normalize(q)
}

fn quat_normalize(q: Quat) -> Quat {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if n > 0.0 && n.is_finite() {
        q.map(|c| c / n)
    } else {
        [1.0, 0.0, 0.0, 0.0]
    }
}

/// `(forward, up)` of a camera-to-world rotation.
fn quat_forward_up(q: Quat) -> (V3, V3) {
    let [w, x, y, z] = q;
    let up = [
        2.0 * (x * y - w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z + w * x),
    ];
    let back = [
        2.0 * (x * z + w * y),
        2.0 * (y * z - w * x),
        1.0 - 2.0 * (x * x + y * y),
    ];
    (scale(back, -1.0), up)
}

/// Shortest-arc spherical interpolation.
fn slerp(a: Quat, b: Quat, t: f64) -> Quat {
    let mut d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3];
    // q and −q are the same rotation; flip to take the short way round.
    let b = if d < 0.0 {
        d = -d;
        b.map(|c| -c)
    } else {
        b
    };
    if d > 0.9995 {
        // Nearly equal: sin θ is tiny, normalised lerp is accurate and stable.
        return quat_normalize([0, 1, 2, 3].map(|i| a[i] + (b[i] - a[i]) * t));
    }
    let theta = d.min(1.0).acos();
    let s = theta.sin();
    let (wa, wb) = (((1.0 - t) * theta).sin() / s, (t * theta).sin() / s);
    quat_normalize([0, 1, 2, 3].map(|i| wa * a[i] + wb * b[i]))
}

/// Centripetal Catmull-Rom (Barry–Goldman) between `p1` (t = 0) and `p2` (t = 1).
fn catmull_rom(p0: V3, p1: V3, p2: V3, p3: V3, t: f64) -> V3 {
    let d12 = distance(p1, p2);
    if d12.is_nan() || d12 <= 0.0 {
        return p1;
    }
    // A neighbour on top of its end point would give a zero knot interval; mirror instead.
    let p0 = if distance(p0, p1) <= 1e-9 * d12 {
        sub(scale(p1, 2.0), p2)
    } else {
        p0
    };
    let p3 = if distance(p2, p3) <= 1e-9 * d12 {
        sub(scale(p2, 2.0), p1)
    } else {
        p3
    };
    let t0 = 0.0;
    let t1 = t0 + distance(p0, p1).sqrt();
    let t2 = t1 + d12.sqrt();
    let t3 = t2 + distance(p2, p3).sqrt();
    let u = t1 + (t2 - t1) * t;
    let a1 = lerp3(p0, p1, (u - t0) / (t1 - t0));
    let a2 = lerp3(p1, p2, (u - t1) / (t2 - t1));
    let a3 = lerp3(p2, p3, (u - t2) / (t3 - t2));
    let b1 = lerp3(a1, a2, (u - t0) / (t2 - t0));
    let b2 = lerp3(a2, a3, (u - t1) / (t3 - t1));
    lerp3(b1, b2, (u - t1) / (t2 - t1))
}

/// Cameras interpolated between keyframes.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframePath {
    keyframes: Vec<Keyframe>,
    interpolation: Interpolation,
    starts: Vec<usize>,
    total: usize,
}

impl KeyframePath {
    /// A path through `keyframes`. Keyframe `i` is shown exactly at frame
    /// `Σ_{j<i} frames_j`; the path has `Σ frames_j` frames. Fails on an empty list, a keyframe
    /// with 0 frames, non-finite values or mixed perspective/orthographic keyframes.
    pub fn new(
        keyframes: Vec<Keyframe>,
        interpolation: Interpolation,
    ) -> Result<Self, CameraError> {
        if keyframes.is_empty() {
            return Err(CameraError::NoKeyframes);
        }
        let ortho0 = keyframes[0].camera.orthographic.is_some();
        let mut starts = Vec::with_capacity(keyframes.len());
        let mut total = 0usize;
        for (index, k) in keyframes.iter().enumerate() {
            if k.frames == 0 {
                return Err(CameraError::ZeroFrames { index });
            }
            let c = &k.camera;
            if !(finite3(c.position)
                && finite3(c.look_at)
                && finite3(c.up)
                && c.fov_y_deg.is_finite())
            {
                return Err(CameraError::Invalid(format!(
                    "keyframe {index}: camera has a non-finite value"
                )));
            }
            if c.orthographic.is_some() != ortho0 {
                return Err(CameraError::MixedProjection {
                    index,
                    orthographic: c.orthographic.is_some(),
                });
            }
            starts.push(total);
            total = total
                .checked_add(k.frames)
                .ok_or_else(|| CameraError::Invalid("total frame count overflows".to_string()))?;
        }
        Ok(KeyframePath {
            keyframes,
            interpolation,
            starts,
            total,
        })
    }

    /// The keyframes.
    pub fn keyframes(&self) -> &[Keyframe] {
        &self.keyframes
    }

    /// How positions are interpolated.
    pub fn interpolation(&self) -> Interpolation {
        self.interpolation
    }

    /// Number of frames.
    pub fn frames(&self) -> usize {
        self.total
    }

    /// Frame at which keyframe `i` is shown exactly.
    pub fn keyframe_start(&self, i: usize) -> usize {
        self.starts[i]
    }

    /// Camera of `frame` (frames past the end give the last keyframe). Position: Catmull-Rom or
    /// linear; orientation: slerp of the keyframes' (view direction, up) rotations; field of
    /// view, orthographic height and distance to the point looked at: linear. The point looked
    /// at is placed along the interpolated view direction at that distance.
    pub fn camera_at(&self, frame: usize) -> Camera {
        let n = self.keyframes.len();
        let frame = frame.min(self.total - 1);
        let i = self.starts.partition_point(|&s| s <= frame) - 1;
        let local = frame - self.starts[i];
        if local == 0 || i + 1 == n {
            return self.keyframes[i].camera;
        }
        let t = local as f64 / self.keyframes[i].frames as f64;
        let a = &self.keyframes[i].camera;
        let b = &self.keyframes[i + 1].camera;
        let position = match self.interpolation {
            Interpolation::Linear => lerp3(a.position, b.position, t),
            Interpolation::CatmullRom => {
                // At the ends the missing neighbour is the end point itself, which
                // `catmull_rom` replaces by a mirrored one.
                let p0 = if i > 0 {
                    self.keyframes[i - 1].camera.position
                } else {
                    a.position
                };
                let p3 = if i + 2 < n {
                    self.keyframes[i + 2].camera.position
                } else {
                    b.position
                };
                catmull_rom(p0, a.position, b.position, p3, t)
            }
        };
        let q = slerp(quat_from_basis(&a.basis()), quat_from_basis(&b.basis()), t);
        let (forward, up) = quat_forward_up(q);
        let dist = a.view_distance() + (b.view_distance() - a.view_distance()) * t;
        let orthographic = match (a.orthographic, b.orthographic) {
            (Some(ha), Some(hb)) => Some(ha + (hb - ha) * t),
            _ => None,
        };
        Camera {
            position,
            look_at: add(position, scale(forward, dist.max(f64::MIN_POSITIVE))),
            up,
            fov_y_deg: a.fov_y_deg + (b.fov_y_deg - a.fov_y_deg) * t,
            orthographic,
        }
    }
}

/// Orbit shorthand: `frames` frames once round the volume centre (about world z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Orbit {
    /// Frames for the full turn; frame `frames` would repeat frame 0, so the sequence loops.
    pub frames: usize,
    /// Angle above the xy plane, degrees, in `[-90, 90]`.
    pub elevation_deg: f64,
    /// Multiplies the distance at which the bounding sphere just fits (1 = just fits).
    pub distance_factor: f64,
    /// Azimuth of frame 0, degrees; later frames turn counter-clockwise seen from above.
    pub start_azimuth_deg: f64,
    /// Vertical field of view, degrees (perspective).
    pub fov_y_deg: f64,
    /// Orthographic instead of perspective: the view height is the bounding-sphere diameter
    /// (widened for portrait images) times `distance_factor`.
    pub orthographic: bool,
}

impl Default for Orbit {
    fn default() -> Self {
        Orbit {
            frames: 120,
            elevation_deg: DEFAULT_ELEVATION_DEG,
            distance_factor: 1.0,
            start_azimuth_deg: DEFAULT_AZIMUTH_DEG,
            fov_y_deg: DEFAULT_FOV_Y_DEG,
            orthographic: false,
        }
    }
}

/// An orbit placed around a volume.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrbitPath {
    /// Centre of the orbit (the point looked at).
    pub centre: [f64; 3],
    /// Distance from the centre to the eye.
    pub distance: f64,
    /// Elevation, degrees.
    pub elevation_deg: f64,
    /// Azimuth of frame 0, degrees.
    pub start_azimuth_deg: f64,
    /// Frames per turn.
    pub frames: usize,
    /// Vertical field of view, degrees.
    pub fov_y_deg: f64,
    /// Orthographic view height, if orthographic.
    pub orthographic: Option<f64>,
}

impl OrbitPath {
    /// Camera of `frame`; the azimuth advances `360°/frames` per frame and wraps, so frame
    /// `frames` equals frame 0.
    pub fn camera_at(&self, frame: usize) -> Camera {
        let n = self.frames.max(1);
        let az = self.start_azimuth_deg + 360.0 * (frame % n) as f64 / n as f64;
        Camera {
            position: add(
                self.centre,
                scale(view_direction(az, self.elevation_deg), self.distance),
            ),
            look_at: self.centre,
            up: orbit_up(az, self.elevation_deg),
            fov_y_deg: self.fov_y_deg,
            orthographic: self.orthographic,
        }
    }
}

/// What the renderer iterates over: one camera per frame.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraPath {
    /// A single frame.
    Fixed(Camera),
    /// Interpolated keyframes.
    Keyframes(KeyframePath),
    /// A turn around the volume.
    Orbit(OrbitPath),
}

impl CameraPath {
    /// Place `orbit` around the box `[bbox_min, bbox_max]` for images of aspect `width/height`:
    /// the distance is [`fit_distance`] of the bounding sphere times `distance_factor`.
    pub fn orbit(
        orbit: &Orbit,
        bbox_min: [f64; 3],
        bbox_max: [f64; 3],
        aspect: f64,
    ) -> Result<CameraPath, CameraError> {
        if orbit.frames == 0 {
            return Err(CameraError::Invalid(
                "orbit: frames must be at least 1".into(),
            ));
        }
        if !(orbit.distance_factor.is_finite() && orbit.distance_factor > 0.0) {
            return Err(CameraError::Invalid(format!(
                "orbit: distance_factor must be finite and positive, got {}",
                orbit.distance_factor
            )));
        }
        if !(-90.0..=90.0).contains(&orbit.elevation_deg) {
            return Err(CameraError::Invalid(format!(
                "orbit: elevation_deg must be within [-90, 90], got {}",
                orbit.elevation_deg
            )));
        }
        if !(orbit.fov_y_deg > 0.0 && orbit.fov_y_deg < 180.0) {
            return Err(CameraError::Invalid(format!(
                "orbit: fov_y_deg must be within (0, 180), got {}",
                orbit.fov_y_deg
            )));
        }
        if !orbit.start_azimuth_deg.is_finite() {
            return Err(CameraError::Invalid(
                "orbit: start_azimuth_deg must be finite".into(),
            ));
        }
        if !(finite3(bbox_min) && finite3(bbox_max)) {
            return Err(CameraError::Invalid(
                "orbit: the bounding box is not finite".into(),
            ));
        }
        let (centre, r) = bounding_sphere(bbox_min, bbox_max);
        let distance = orbit.distance_factor * fit_distance(r, orbit.fov_y_deg, aspect);
        let aspect = if aspect.is_finite() && aspect > 0.0 {
            aspect
        } else {
            1.0
        };
        let orthographic = orbit
            .orthographic
            .then(|| 2.0 * r * orbit.distance_factor * (1.0 / aspect).max(1.0));
        Ok(CameraPath::Orbit(OrbitPath {
            centre,
            distance,
            elevation_deg: orbit.elevation_deg,
            start_azimuth_deg: orbit.start_azimuth_deg,
            frames: orbit.frames,
            fov_y_deg: orbit.fov_y_deg,
            orthographic,
        }))
    }

    /// Number of frames (at least 1).
    pub fn frames(&self) -> usize {
        match self {
            CameraPath::Fixed(_) => 1,
            CameraPath::Keyframes(k) => k.frames(),
            CameraPath::Orbit(o) => o.frames.max(1),
        }
    }

    /// Camera of `frame` (see each variant for frames past the end).
    pub fn camera_at(&self, frame: usize) -> Camera {
        match self {
            CameraPath::Fixed(c) => *c,
            CameraPath::Keyframes(k) => k.camera_at(frame),
            CameraPath::Orbit(o) => o.camera_at(frame),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: V3, b: V3, tol: f64) -> bool {
        distance(a, b) <= tol
    }

    fn cam(position: V3, look_at: V3) -> Camera {
        Camera::looking_at(position, look_at)
    }

    #[test]
    fn catmull_rom_passes_through_keyframes() {
        let ps = [
            [0.0, 0.0, 0.0],
            [10.0, 0.0, 5.0],
            [10.0, 10.0, 0.0],
            [0.0, 10.0, 1.0],
            [0.0, 0.0, 100.0],
        ];
        let kfs: Vec<Keyframe> = ps
            .iter()
            .zip([7, 1, 13, 4, 1])
            .map(|(&p, frames)| Keyframe {
                camera: cam(p, [5.0, 5.0, 0.0]),
                frames,
            })
            .collect();
        let path = KeyframePath::new(kfs, Interpolation::CatmullRom).unwrap();
        assert_eq!(path.frames(), 26);
        for (i, p) in ps.iter().enumerate() {
            let c = path.camera_at(path.keyframe_start(i));
            assert_eq!(c.position, *p);
        }
        assert_eq!(path.camera_at(1000).position, ps[4]);
        // The spline itself reaches both ends of each segment, including end segments and
        // coincident neighbours.
        for (p0, p1, p2, p3) in [
            (ps[0], ps[1], ps[2], ps[3]),
            (ps[1], ps[1], ps[2], ps[3]),
            (ps[0], ps[1], ps[2], ps[2]),
            (ps[1], ps[1], ps[2], ps[2]),
        ] {
            assert!(close(catmull_rom(p0, p1, p2, p3, 0.0), p1, 1e-12));
            assert!(close(catmull_rom(p0, p1, p2, p3, 1.0), p2, 1e-12));
            let mid = catmull_rom(p0, p1, p2, p3, 0.5);
            assert!(finite3(mid));
        }
        // Two keyframes: the mirrored neighbours make a straight line.
        let mid = catmull_rom(ps[0], ps[0], ps[1], ps[1], 0.5);
        assert!(close(mid, [5.0, 0.0, 2.5], 1e-12), "{mid:?}");
        // Frames in between move smoothly: no jump larger than a segment.
        for f in 1..path.frames() {
            let d = distance(path.camera_at(f).position, path.camera_at(f - 1).position);
            assert!(d < 101.0, "frame {f}: {d}");
        }
    }

    #[test]
    fn slerp_halfway_between_two_orientations() {
        let a = cam([0.0; 3], [1.0, 0.0, 0.0]);
        let b = cam([0.0; 3], [0.0, 1.0, 0.0]);
        let path = KeyframePath::new(
            vec![
                Keyframe {
                    camera: a,
                    frames: 2,
                },
                Keyframe {
                    camera: b,
                    frames: 1,
                },
            ],
            Interpolation::Linear,
        )
        .unwrap();
        let mid = path.camera_at(1);
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let b = mid.basis();
        assert!(close(b.forward, [h, h, 0.0], 1e-12), "{:?}", b.forward);
        assert!(close(b.up, [0.0, 0.0, 1.0], 1e-12));
        assert!((mid.view_distance() - 1.0).abs() < 1e-12);

        // Roll: up rotates halfway too, about the shared view direction.
        let r0 = Camera {
            up: [0.0, 0.0, 1.0],
            ..a
        };
        let r1 = Camera {
            up: [0.0, 1.0, 0.0],
            ..a
        };
        let q = slerp(
            quat_from_basis(&r0.basis()),
            quat_from_basis(&r1.basis()),
            0.5,
        );
        let (f, u) = quat_forward_up(q);
        assert!(close(f, [1.0, 0.0, 0.0], 1e-12));
        assert!(close(u, [0.0, h, h], 1e-12), "{u:?}");
    }

    #[test]
    fn quaternion_round_trip() {
        for (pos, up) in [
            ([3.0, -2.0, 1.0], [0.0, 0.0, 1.0]),
            ([0.0, 0.0, 5.0], [0.0, 1.0, 0.0]),
            ([-1.0, -1.0, -1.0], [1.0, 0.0, 0.0]),
            ([0.0, 0.0, -5.0], [0.0, -1.0, 0.0]),
            ([0.1, 0.0, 0.0], [0.0, 0.0, -1.0]),
        ] {
            let c = Camera {
                up,
                ..cam(pos, [0.0; 3])
            };
            let b = c.basis();
            let (f, u) = quat_forward_up(quat_from_basis(&b));
            assert!(
                close(f, b.forward, 1e-12) && close(u, b.up, 1e-12),
                "{pos:?}"
            );
        }
    }

    #[test]
    fn orbit_frame_0_and_n_distances_equal() {
        let orbit = Orbit {
            frames: 90,
            elevation_deg: 25.0,
            ..Orbit::default()
        };
        let (lo, hi) = ([0.0, 0.0, 0.0], [3602.0, 2394.0, 80.0]);
        let path = CameraPath::orbit(&orbit, lo, hi, 16.0 / 9.0).unwrap();
        assert_eq!(path.frames(), 90);
        let centre = [1801.0, 1197.0, 40.0];
        let d0 = distance(path.camera_at(0).position, centre);
        for f in [1, 30, 45, 89, 90] {
            let c = path.camera_at(f);
            assert!((distance(c.position, centre) - d0).abs() < 1e-9 * d0, "{f}");
            assert_eq!(c.look_at, centre);
            let el = (c.position[2] - centre[2]) / d0;
            assert!((el - 25f64.to_radians().sin()).abs() < 1e-12);
        }
        assert!(close(
            path.camera_at(90).position,
            path.camera_at(0).position,
            1e-9
        ));
        // The bounding sphere fits: its angular radius is within half the vertical fov.
        let r = 0.5 * norm(hi);
        assert!((r / d0).asin() <= 0.5 * DEFAULT_FOV_Y_DEG.to_radians() + 1e-12);
        // Straight above: still a valid frame.
        let top = CameraPath::orbit(
            &Orbit {
                elevation_deg: 90.0,
                ..orbit
            },
            lo,
            hi,
            1.0,
        )
        .unwrap();
        for f in 0..90 {
            let b = top.camera_at(f).basis();
            assert!(finite3(b.up) && (norm(b.up) - 1.0).abs() < 1e-12);
        }
        assert!(CameraPath::orbit(&Orbit { frames: 0, ..orbit }, lo, hi, 1.0).is_err());
    }

    #[test]
    fn fit_default_is_three_quarter_and_fits() {
        let c = fit_default([0.0; 3], [100.0, 100.0, 100.0], 30.0);
        let off = sub(c.position, c.look_at);
        assert!(off[0] > 0.0 && off[1] < 0.0 && off[2] > 0.0, "{off:?}");
        let el = (off[2] / norm(off)).asin().to_degrees();
        assert!((el - 30.0).abs() < 1e-9);
        let r = 0.5 * norm([100.0; 3]);
        assert!(((r / norm(off)).asin().to_degrees() - 15.0).abs() < 1e-9);
        // Looking from the south at azimuth 0: +x is to the right.
        let s = fit_view([0.0; 3], [1.0; 3], 30.0, 1.0, 0.0, 0.0);
        assert!(close(s.basis().right, [1.0, 0.0, 0.0], 1e-12));
        // Portrait images move the camera back.
        let p = fit_view([0.0; 3], [1.0; 3], 30.0, 0.5, 0.0, 0.0);
        assert!(p.view_distance() > s.view_distance());
    }

    #[test]
    fn rays_are_finite_at_extremes() {
        let size = 4096.0;
        let centre = [size / 2.0; 3];
        let mut cams = Vec::new();
        for fov in [1e-3, 30.0, 170.0] {
            for dist in [1e-3, 1.0, size, 1e6 * size] {
                for up in [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0; 3], [1.0, 1.0, 1.0]] {
                    // Looking straight down puts the z up vector parallel to the view.
                    for dir in [[0.0, 0.0, 1.0], [1.0, -1.0, 0.5]] {
                        let d = normalize(dir).unwrap();
                        cams.push(Camera {
                            position: add(centre, scale(d, dist)),
                            look_at: centre,
                            up,
                            fov_y_deg: fov,
                            orthographic: None,
                        });
                        cams.push(Camera {
                            orthographic: Some(dist),
                            ..*cams.last().unwrap()
                        });
                    }
                }
            }
        }
        cams.push(cam(centre, centre)); // no view direction at all
        cams.push(Camera {
            fov_y_deg: f64::NAN,
            orthographic: None,
            ..cam([0.0; 3], centre)
        });
        for c in &cams {
            let b = c.basis();
            assert!(
                close(cross(b.right, b.up), scale(b.forward, -1.0), 1e-12),
                "{c:?}"
            );
            for (w, h) in [(33u32, 17u32), (1, 1), (2, 200)] {
                for py in 0..h {
                    for px in 0..w {
                        let r = c.ray(f64::from(px), f64::from(py), w, h);
                        assert!(finite3(r.origin) && finite3(r.dir), "{c:?} {px} {py}");
                        assert!((norm(r.dir) - 1.0).abs() < 1e-12, "{c:?}");
                        // Every ray heads into the view half-space.
                        assert!(dot(r.dir, b.forward) > 0.0, "{c:?}");
                    }
                }
            }
            assert!(c.pixel_footprint(centre, 100).is_finite());
        }
    }

    #[test]
    fn ray_geometry() {
        let c = Camera {
            fov_y_deg: 90.0,
            ..cam([0.0, -10.0, 0.0], [0.0; 3])
        };
        // Centre pixel of an odd image: straight ahead.
        let r = c.ray(1.0, 1.0, 3, 3);
        assert!(close(r.dir, [0.0, 1.0, 0.0], 1e-12));
        // Top-left pixel centre sits at (-2/3, +2/3) of the half-extent tan(45°) = 1.
        let r = c.ray(0.0, 0.0, 3, 3);
        let expect = normalize([-2.0 / 3.0, 1.0, 2.0 / 3.0]).unwrap();
        assert!(close(r.dir, expect, 1e-12), "{:?}", r.dir);
        // Orthographic: parallel rays, offsets of half the view height at the edges.
        let o = Camera {
            orthographic: Some(4.0),
            ..c
        };
        let r = o.ray(-0.5, -0.5, 2, 1); // the top-left corner of a 2×1 image
        assert!(close(r.dir, [0.0, 1.0, 0.0], 1e-12));
        assert!(close(r.origin, [-4.0, -10.0, 2.0], 1e-12), "{:?}", r.origin);
        assert!((c.pixel_footprint([0.0; 3], 100) - 0.2).abs() < 1e-12);
    }

    #[test]
    fn keyframe_errors() {
        let a = cam([0.0; 3], [1.0, 0.0, 0.0]);
        assert_eq!(
            KeyframePath::new(vec![], Interpolation::Linear),
            Err(CameraError::NoKeyframes)
        );
        let zero = vec![Keyframe {
            camera: a,
            frames: 0,
        }];
        assert_eq!(
            KeyframePath::new(zero, Interpolation::Linear),
            Err(CameraError::ZeroFrames { index: 0 })
        );
        let mixed = vec![
            Keyframe {
                camera: a,
                frames: 3,
            },
            Keyframe {
                camera: Camera {
                    orthographic: Some(1.0),
                    ..a
                },
                frames: 1,
            },
        ];
        let e = KeyframePath::new(mixed, Interpolation::Linear).unwrap_err();
        assert!(e.to_string().contains("orthographic"), "{e}");
    }
}
