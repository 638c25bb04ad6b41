//! What the working-set cut needs to know about a view: which world boxes it can see, how
//! much of the screen they cover and how large one world unit appears on screen.
//!
//! A [`View`] is built from primitive camera values, so that it does not depend on how a
//! camera or a camera path is described elsewhere. World space is level-0 voxel units times
//! the voxel spacing: the world position of level-0 voxel coordinate `p` is `p · spacing`
//! (cell-centred, so voxel `i` spans `[i, i + 1)` before scaling).
//!
//! # Visible region
//! Rays start at the eye (perspective) or on the plane through the eye perpendicular to the
//! view direction (orthographic) and run forward without a far limit, so the visible region
//! is the open view pyramid (or slab) in front of the eye. Everything here is conservative
//! in the direction that matters to the cut: a box that any ray can reach is never reported
//! invisible, and the size estimates are upper bounds.
//!
//! # Near distance
//! Ray casting needs no near clipping plane, but a perspective projection of a point at the
//! eye is unbounded. [`View::near`] (default: a thousandth of the smallest voxel spacing) is
//! the distance under which a box counts as touching the eye: it covers the whole screen and
//! its pixel size is evaluated at that distance. No brick is that small, so the clamp only
//! matters for boxes the eye is in or next to.

/// Smallest vertical field of view accepted; smaller values are raised to it.
pub const MIN_FOV_DEG: f64 = 1e-6;
/// Largest vertical field of view accepted; larger values are lowered to it.
pub const MAX_FOV_DEG: f64 = 179.9;
/// Near distance relative to the smallest voxel spacing, unless set with [`View::with_near`].
pub const DEFAULT_NEAR_FACTOR: f64 = 1e-3;

/// Slack, in normalised device coordinates (the viewport is `[-1, 1]²`), by which a projected
/// box may miss the viewport and still count as visible: it absorbs rounding, so that a box
/// whose edge lies exactly on the screen border is never culled.
const NDC_SLACK: f64 = 1e-9;

/// An axis-aligned box `[lo, hi]` (world units unless said otherwise).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    /// Smallest corner.
    pub lo: [f64; 3],
    /// Largest corner.
    pub hi: [f64; 3],
}

impl Aabb {
    /// The box spanned by two opposite corners, in either order.
    pub fn new(a: [f64; 3], b: [f64; 3]) -> Aabb {
        Aabb {
            lo: [0, 1, 2].map(|k| a[k].min(b[k])),
            hi: [0, 1, 2].map(|k| a[k].max(b[k])),
        }
    }

    /// Edge lengths.
    pub fn extent(&self) -> [f64; 3] {
        [0, 1, 2].map(|k| self.hi[k] - self.lo[k])
    }

    /// Centre point.
    pub fn center(&self) -> [f64; 3] {
        [0, 1, 2].map(|k| 0.5 * (self.lo[k] + self.hi[k]))
    }

    /// Whether `other` lies inside this box (boundaries included).
    pub fn contains_box(&self, other: &Aabb) -> bool {
        (0..3).all(|k| self.lo[k] <= other.lo[k] && other.hi[k] <= self.hi[k])
    }

    /// Euclidean distance from `p` to the nearest point of the box (0 inside).
    pub fn distance_to(&self, p: [f64; 3]) -> f64 {
        let d = [0, 1, 2].map(|k| (self.lo[k] - p[k]).max(p[k] - self.hi[k]).max(0.0));
        norm(d)
    }

    /// Corner `k` (bit 0 selects `hi` along x, bit 1 along y, bit 2 along z).
    pub fn corner(&self, k: usize) -> [f64; 3] {
        [0, 1, 2].map(|a| {
            if k >> a & 1 == 1 {
                self.hi[a]
            } else {
                self.lo[a]
            }
        })
    }
}

/// How the view maps directions to the screen.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Projection {
    /// Pinhole camera with this vertical field of view (degrees, after clamping).
    Perspective {
        /// Vertical field of view in degrees.
        fov_y_deg: f64,
    },
    /// Parallel projection showing this world height over the image height.
    Orthographic {
        /// World units covered by the image height.
        view_height: f64,
    },
}

/// What a view makes of one world box, from [`View::assess`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoxView {
    /// Whether any ray of the view can enter the box (conservative: never false for a box
    /// that is visible).
    pub visible: bool,
    /// Fraction of the viewport covered by the bounding rectangle of the box's projection,
    /// in `[0, 1]`; monotone (a box inside another never gets more).
    pub area_fraction: f64,
    /// Upper bound of the on-screen size, in pixels, of a world segment of length one
    /// anywhere in the visible part of the box farther than [`View::near`] from the eye;
    /// finite and positive.
    pub pixels_per_world_unit: f64,
    /// Whether the whole box is in view (conservative: may be false for a box that is, never
    /// true for one that is not), so that every box inside it is visible.
    pub contained: bool,
}

/// A view of the volume: eye, orientation, projection, image size and voxel spacing.
#[derive(Clone, Debug, PartialEq)]
pub struct View {
    eye: [f64; 3],
    right: [f64; 3],
    up: [f64; 3],
    forward: [f64; 3],
    width: u32,
    height: u32,
    projection: Projection,
    /// Half extents of the viewport: tangents of the half angles (perspective) or world
    /// half width and height (orthographic).
    half: [f64; 2],
    spacing: [f64; 3],
    near: Option<f64>,
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn norm(a: [f64; 3]) -> f64 {
    // hypot-style scaling, so that coordinates near 1e200 do not overflow when squared
    let m = a[0].abs().max(a[1].abs()).max(a[2].abs());
    if m == 0.0 || !m.is_finite() {
        return m;
    }
    let s = a.map(|x| x / m);
    m * dot(s, s).sqrt()
}

fn normalized(a: [f64; 3]) -> Option<[f64; 3]> {
    let n = norm(a);
    (n > 0.0 && n.is_finite()).then(|| a.map(|x| x / n))
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn assert_finite(what: &str, v: &[f64]) {
    assert!(
        v.iter().all(|x| x.is_finite()),
        "view: {what} must be finite, got {v:?}"
    );
}

/// Orthonormal camera frame `(right, up, forward)`. A degenerate direction (eye on the
/// look-at point) looks along −z; an `up` parallel to the view direction is replaced by the
/// world axis least aligned with it, so every camera gets a usable frame.
fn frame(eye: [f64; 3], look_at: [f64; 3], up: [f64; 3]) -> [[f64; 3]; 3] {
    let forward = normalized(sub(look_at, eye)).unwrap_or([0.0, 0.0, -1.0]);
    let right = normalized(cross(forward, up)).unwrap_or_else(|| {
        let k = (0..3)
            .min_by(|&a, &b| forward[a].abs().total_cmp(&forward[b].abs()))
            .expect("three axes");
        let mut axis = [0.0; 3];
        axis[k] = 1.0;
        normalized(cross(forward, axis)).expect("axis least aligned with a unit vector")
    });
    let up = cross(right, forward);
    [right, up, forward]
}

impl View {
    /// A pinhole camera at `eye` looking at `look_at`, `up` giving the screen's up direction,
    /// with vertical field of view `fov_y_deg` (clamped to
    /// [`MIN_FOV_DEG`]`..=`[`MAX_FOV_DEG`]) over an image of `width × height` pixels (zero
    /// sizes count as 1). Spacing defaults to 1 along every axis.
    ///
    /// # Panics
    /// If a coordinate or the field of view is not finite.
    pub fn perspective(
        eye: [f64; 3],
        look_at: [f64; 3],
        up: [f64; 3],
        fov_y_deg: f64,
        width: u32,
        height: u32,
    ) -> View {
        assert_finite("fov_y_deg", &[fov_y_deg]);
        let fov = fov_y_deg.clamp(MIN_FOV_DEG, MAX_FOV_DEG);
        let (width, height) = (width.max(1), height.max(1));
        let ty = (0.5 * fov.to_radians()).tan();
        let tx = ty * width as f64 / height as f64;
        View::build(
            eye,
            look_at,
            up,
            width,
            height,
            Projection::Perspective { fov_y_deg: fov },
            [tx, ty],
        )
    }

    /// A parallel projection from the plane through `eye` (perpendicular to the direction to
    /// `look_at`), showing `view_height_world` world units over the image height of a
    /// `width × height` pixel image (zero sizes count as 1).
    ///
    /// # Panics
    /// If a coordinate is not finite or `view_height_world` is not finite and positive.
    pub fn orthographic(
        eye: [f64; 3],
        look_at: [f64; 3],
        up: [f64; 3],
        view_height_world: f64,
        width: u32,
        height: u32,
    ) -> View {
        assert!(
            view_height_world.is_finite() && view_height_world > 0.0,
            "view: orthographic view height must be finite and positive, got {view_height_world}"
        );
        let (width, height) = (width.max(1), height.max(1));
        let hy = 0.5 * view_height_world;
        let hx = hy * width as f64 / height as f64;
        View::build(
            eye,
            look_at,
            up,
            width,
            height,
            Projection::Orthographic {
                view_height: view_height_world,
            },
            [hx, hy],
        )
    }

    fn build(
        eye: [f64; 3],
        look_at: [f64; 3],
        up: [f64; 3],
        width: u32,
        height: u32,
        projection: Projection,
        half: [f64; 2],
    ) -> View {
        assert_finite("eye", &eye);
        assert_finite("look_at", &look_at);
        assert_finite("up", &up);
        let [right, up, forward] = frame(eye, look_at, up);
        View {
            eye,
            right,
            up,
            forward,
            width,
            height,
            projection,
            half,
            spacing: [1.0; 3],
            near: None,
        }
    }

    /// Sets the voxel spacing (world units per level-0 voxel along x, y, z).
    ///
    /// # Panics
    /// If a spacing is not finite and positive.
    pub fn with_spacing(mut self, spacing: [f64; 3]) -> View {
        assert!(
            spacing.iter().all(|s| s.is_finite() && *s > 0.0),
            "view: spacing must be finite and positive, got {spacing:?}"
        );
        self.spacing = spacing;
        self
    }

    /// Sets the near distance (world units; see the module documentation).
    ///
    /// # Panics
    /// If `near` is not finite and positive.
    pub fn with_near(mut self, near: f64) -> View {
        assert!(
            near.is_finite() && near > 0.0,
            "view: near distance must be finite and positive, got {near}"
        );
        self.near = Some(near);
        self
    }

    /// Eye position (world units).
    pub fn eye(&self) -> [f64; 3] {
        self.eye
    }
    /// Unit view direction.
    pub fn forward(&self) -> [f64; 3] {
        self.forward
    }
    /// Unit screen-up direction (orthogonalised).
    pub fn up(&self) -> [f64; 3] {
        self.up
    }
    /// Unit screen-right direction.
    pub fn right(&self) -> [f64; 3] {
        self.right
    }
    /// Image width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }
    /// Image height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }
    /// The projection (field of view after clamping).
    pub fn projection(&self) -> Projection {
        self.projection
    }
    /// Voxel spacing (world units per level-0 voxel).
    pub fn spacing(&self) -> [f64; 3] {
        self.spacing
    }
    /// Near distance in world units (see the module documentation).
    pub fn near(&self) -> f64 {
        self.near.unwrap_or_else(|| {
            DEFAULT_NEAR_FACTOR * self.spacing.iter().copied().fold(f64::INFINITY, f64::min)
        })
    }

    /// The world box of a box in level-0 voxel coordinates.
    pub fn world_box(&self, voxels: &Aabb) -> Aabb {
        Aabb {
            lo: [0, 1, 2].map(|k| voxels.lo[k] * self.spacing[k]),
            hi: [0, 1, 2].map(|k| voxels.hi[k] * self.spacing[k]),
        }
    }

    /// View-space coordinates (right, up, forward) of a world point.
    fn to_view(&self, p: [f64; 3]) -> [f64; 3] {
        let d = sub(p, self.eye);
        [dot(d, self.right), dot(d, self.up), dot(d, self.forward)]
    }

    /// Pixels per unit of normalised tangent: the focal length in pixels (perspective).
    fn focal_px(&self) -> f64 {
        0.5 * self.height as f64 / self.half[1]
    }

    /// Cosine of the angle between the view axis and the ray through the screen point with
    /// tangents `(tx, ty)`.
    fn cos_at(tx: f64, ty: f64) -> f64 {
        1.0 / (1.0 + tx * tx + ty * ty).sqrt()
    }

    /// Conservative frustum test: whether any ray of the view can enter the box.
    pub fn intersects(&self, b: &Aabb) -> bool {
        self.assess(b).visible
    }

    /// Fraction of the viewport covered by the box's projected bounding rectangle, in
    /// `[0, 1]`; a box inside another never gets more.
    pub fn screen_area_fraction(&self, b: &Aabb) -> f64 {
        self.assess(b).area_fraction
    }

    /// Upper bound of the projected size in pixels of a world segment of length one at any
    /// visible point of the box. Perspective: the largest stretch `f·r/z²` of the projection
    /// (`f` the focal length in pixels, `r` the distance to the eye, `z` the depth), bounded
    /// with the nearest distance of the box to the eye (clamped to [`View::near`]), its
    /// nearest depth and the widest ray angle over the part of the screen it covers.
    /// Orthographic: `height / view_height`, everywhere.
    pub fn pixels_per_world_unit_at(&self, b: &Aabb) -> f64 {
        self.assess(b).pixels_per_world_unit
    }

    /// Visibility, covered screen fraction and pixel scale of a world box, in one pass over
    /// its corners.
    pub fn assess(&self, b: &Aabb) -> BoxView {
        let corners: [[f64; 3]; 8] = std::array::from_fn(|k| self.to_view(b.corner(k)));
        match self.projection {
            Projection::Perspective { .. } => self.assess_perspective(b, &corners),
            Projection::Orthographic { .. } => {
                let ppwu = self.height as f64 / (2.0 * self.half[1]);
                // The image plane passes through the eye; nothing behind it is seen.
                let (rect, all_front) = clipped_rect(&corners, 0.0, |p| {
                    [p[0] / self.half[0], p[1] / self.half[1]]
                });
                let (visible, area_fraction, _) = cover(rect);
                BoxView {
                    visible,
                    area_fraction,
                    pixels_per_world_unit: ppwu,
                    contained: all_front && inside(rect),
                }
            }
        }
    }

    fn assess_perspective(&self, b: &Aabb, corners: &[[f64; 3]; 8]) -> BoxView {
        let [tx, ty] = self.half;
        let f = self.focal_px();
        let cos_frustum = View::cos_at(tx, ty);
        let near = self.near();
        let dist = b.distance_to(self.eye);
        if dist.is_nan() || dist <= near {
            // Touching the eye: it may fill the screen, and its nearest point is evaluated at
            // the near distance. A NaN distance from extreme coordinates counts as touching.
            return BoxView {
                visible: true,
                area_fraction: 1.0,
                pixels_per_world_unit: f / (cos_frustum * near * cos_frustum),
                contained: false,
            };
        }
        // Every visible point p has |p − eye| ≥ dist > near and a ray angle within the frustum,
        // so its depth is at least near·cos_frustum: clipping at half that depth loses none
        // of it, and every projected coordinate stays finite.
        let z_clip = 0.5 * near * cos_frustum;
        let (rect, all_front) = clipped_rect(corners, z_clip, |p| {
            [p[0] / (p[2] * tx), p[1] / (p[2] * ty)]
        });
        let (visible, area_fraction, on_screen) = cover(rect);
        // The widest ray angle over the covered part of the screen bounds cos θ from below.
        let cos_box = match on_screen {
            Some([x0, x1, y0, y1]) => {
                View::cos_at(x0.abs().max(x1.abs()) * tx, y0.abs().max(y1.abs()) * ty)
            }
            None => cos_frustum,
        };
        let z_min = corners.iter().map(|p| p[2]).fold(f64::INFINITY, f64::min);
        // At a visible point: stretch = f / (z cos θ), with cos θ ≥ cos_box and
        // z ≥ max(z_min, r cos θ) ≥ max(z_min, dist·cos_box).
        let z_lb = z_min.max(dist * cos_box).max(near * cos_box);
        BoxView {
            visible,
            area_fraction,
            pixels_per_world_unit: f / (cos_box * z_lb),
            contained: all_front && inside(rect),
        }
    }
}

/// Whether a projected rectangle lies inside the viewport, by a margin that absorbs rounding.
fn inside(rect: Option<[f64; 4]>) -> bool {
    let s = 1.0 - NDC_SLACK;
    rect.is_some_and(|[x0, x1, y0, y1]| x0 >= -s && x1 <= s && y0 >= -s && y1 <= s)
}

/// Bounding rectangle `[x0, x1, y0, y1]` (in normalised device coordinates) of the
/// projection of the part of the box (given by its view-space corners) at depth ≥ `z_clip`:
/// the corners in front and the points where its edges cross the clip plane. A projective
/// map keeps the clipped box convex, so this is the rectangle of the whole clipped box, and
/// a box inside another gets a rectangle inside the other's. `None` when nothing is in front.
/// The flag says whether every corner is in front (nothing was clipped).
fn clipped_rect(
    corners: &[[f64; 3]; 8],
    z_clip: f64,
    project: impl Fn([f64; 3]) -> [f64; 2],
) -> (Option<[f64; 4]>, bool) {
    let mut r = [
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    ];
    let mut any = false;
    let mut add = |q: [f64; 2]| {
        r[0] = r[0].min(q[0]);
        r[1] = r[1].max(q[0]);
        r[2] = r[2].min(q[1]);
        r[3] = r[3].max(q[1]);
        any = true;
    };
    let mut all_front = true;
    for c in corners {
        if c[2] >= z_clip {
            add(project(*c));
        } else {
            all_front = false;
        }
    }
    // Edges join corners differing in one bit.
    for k in 0..8usize {
        for a in 0..3 {
            let j = k | 1 << a;
            if j == k {
                continue;
            }
            let (p, q) = (corners[k], corners[j]);
            if (p[2] < z_clip) != (q[2] < z_clip) {
                let t = ((z_clip - p[2]) / (q[2] - p[2])).clamp(0.0, 1.0);
                add(project([
                    p[0] + t * (q[0] - p[0]),
                    p[1] + t * (q[1] - p[1]),
                    z_clip,
                ]));
            }
        }
    }
    (any.then_some(r), all_front)
}

/// Visibility, covered fraction and on-screen part of a projected rectangle.
fn cover(rect: Option<[f64; 4]>) -> (bool, f64, Option<[f64; 4]>) {
    let Some([x0, x1, y0, y1]) = rect else {
        return (false, 0.0, None);
    };
    let s = 1.0 + NDC_SLACK;
    let visible = x1 >= -s && x0 <= s && y1 >= -s && y0 <= s;
    if !visible {
        return (false, 0.0, None);
    }
    let c = [x0.max(-1.0), x1.min(1.0), y0.max(-1.0), y1.min(1.0)];
    let w = (c[1] - c[0]).max(0.0);
    let h = (c[3] - c[2]).max(0.0);
    let area = (0.25 * w * h).clamp(0.0, 1.0);
    // A NaN from extreme inputs must not hide a box: count it as covering everything.
    let area = if area.is_nan() { 1.0 } else { area };
    let on = (c[0] <= c[1] && c[2] <= c[3]).then_some(c);
    (true, area, on)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Small deterministic generator (xorshift), so the tests need no dependency.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
        fn range(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.next()
        }
    }

    fn unit_box() -> Aabb {
        Aabb::new([0.0; 3], [100.0; 3])
    }

    /// Pixel position of a world point, if it is in front of the view and on screen.
    fn pixel(v: &View, p: [f64; 3]) -> Option<[f64; 2]> {
        let q = v.to_view(p);
        let ndc = match v.projection {
            Projection::Perspective { .. } => {
                if q[2] <= 0.0 {
                    return None;
                }
                [q[0] / (q[2] * v.half[0]), q[1] / (q[2] * v.half[1])]
            }
            Projection::Orthographic { .. } => {
                if q[2] < 0.0 {
                    return None;
                }
                [q[0] / v.half[0], q[1] / v.half[1]]
            }
        };
        (ndc[0].abs() <= 1.0 && ndc[1].abs() <= 1.0).then(|| {
            [
                0.5 * (ndc[0] + 1.0) * v.width as f64,
                0.5 * (ndc[1] + 1.0) * v.height as f64,
            ]
        })
    }

    fn views() -> Vec<View> {
        let c = [50.0; 3];
        vec![
            View::perspective([250.0, 60.0, 40.0], c, [0.0, 0.0, 1.0], 45.0, 640, 480),
            View::perspective(
                [50.0, 50.0, 50.0],
                [90.0, 50.0, 50.0],
                [0.0, 0.0, 1.0],
                60.0,
                800,
                600,
            ),
            View::perspective([-30.0, -20.0, 120.0], c, [0.0, 1.0, 0.0], 170.0, 300, 900),
            View::perspective([1e8, 3e7, -2e7], c, [0.0, 0.0, 1.0], 1e-3, 1920, 1080),
            View::perspective([120.0, 50.0, 50.0], c, [0.0, 0.0, 1.0], 20.0, 64, 64),
            View::orthographic([50.0, -300.0, 50.0], c, [0.0, 0.0, 1.0], 80.0, 500, 400),
            View::orthographic(
                [50.0, 50.0, 50.0],
                [50.0, 150.0, 60.0],
                [0.0, 0.0, 1.0],
                30.0,
                100,
                300,
            ),
        ]
    }

    fn random_box(r: &mut Rng, within: &Aabb) -> Aabb {
        let a = [0, 1, 2].map(|k| r.range(within.lo[k], within.hi[k]));
        let b = [0, 1, 2].map(|k| r.range(within.lo[k], within.hi[k]));
        Aabb::new(a, b)
    }

    #[test]
    fn never_culls_a_box_with_a_visible_point() {
        let mut r = Rng(0x1234_5678_9abc_def1);
        for v in views() {
            for _ in 0..300 {
                let b = random_box(&mut r, &Aabb::new([-200.0; 3], [300.0; 3]));
                let a = v.assess(&b);
                let mut seen = false;
                for _ in 0..200 {
                    let p = [0, 1, 2].map(|k| r.range(b.lo[k], b.hi[k]));
                    seen |= pixel(&v, p).is_some();
                }
                if seen {
                    assert!(a.visible, "{v:?} culled visible {b:?}");
                    assert!(a.area_fraction > 0.0);
                }
                assert!((0.0..=1.0).contains(&a.area_fraction));
                assert!(a.pixels_per_world_unit.is_finite() && a.pixels_per_world_unit > 0.0);
            }
        }
    }

    #[test]
    fn contained_boxes_are_wholly_visible() {
        let mut r = Rng(0x5555_aaaa_0123_4567);
        let mut seen = 0;
        for v in views() {
            for _ in 0..300 {
                let b = random_box(&mut r, &Aabb::new([-200.0; 3], [300.0; 3]));
                if !v.assess(&b).contained {
                    continue;
                }
                seen += 1;
                for _ in 0..50 {
                    let inner = random_box(&mut r, &b);
                    assert!(v.assess(&inner).visible);
                    let p = [0, 1, 2].map(|k| r.range(b.lo[k], b.hi[k]));
                    assert!(pixel(&v, p).is_some(), "{v:?} {b:?} {p:?}");
                }
            }
        }
        assert!(seen > 50, "{seen}");
    }

    #[test]
    fn culls_boxes_behind_and_beside() {
        let v = View::perspective([0.0; 3], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], 40.0, 100, 100);
        assert!(!v.intersects(&Aabb::new([-50.0, -5.0, -5.0], [-10.0, 5.0, 5.0])));
        assert!(!v.intersects(&Aabb::new([10.0, 100.0, -5.0], [20.0, 110.0, 5.0])));
        assert!(v.intersects(&Aabb::new([10.0, -1.0, -1.0], [20.0, 1.0, 1.0])));
        let o = View::orthographic([0.0; 3], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], 10.0, 100, 100);
        assert!(!o.intersects(&Aabb::new([-50.0, -1.0, -1.0], [-10.0, 1.0, 1.0])));
        assert!(!o.intersects(&Aabb::new([10.0, 6.0, 0.0], [20.0, 7.0, 1.0])));
        assert!(o.intersects(&Aabb::new([10.0, 4.0, 0.0], [20.0, 7.0, 1.0])));
    }

    #[test]
    fn area_fraction_is_monotone() {
        let mut r = Rng(0xfeed_beef_1234_5678);
        for v in views() {
            for _ in 0..500 {
                let outer = random_box(&mut r, &Aabb::new([-100.0; 3], [200.0; 3]));
                let inner = random_box(&mut r, &outer);
                let (ao, ai) = (v.assess(&outer), v.assess(&inner));
                assert!(ai.area_fraction <= ao.area_fraction * (1.0 + 1e-9) + 1e-15);
                assert!(!ai.visible || ao.visible);
                // Only visible boxes are ever measured.
                assert!(
                    !ai.visible
                        || ai.pixels_per_world_unit <= ao.pixels_per_world_unit * (1.0 + 1e-9),
                    "{v:?} {inner:?} {ai:?} in {outer:?} {ao:?}"
                );
            }
        }
    }

    #[test]
    fn pixels_per_world_unit_is_an_upper_bound() {
        let mut r = Rng(0x0bad_cafe_0000_0001);
        for v in views() {
            for _ in 0..100 {
                let b = random_box(&mut r, &Aabb::new([-200.0; 3], [300.0; 3]));
                let bound = v.pixels_per_world_unit_at(&b);
                for _ in 0..100 {
                    let p = [0, 1, 2].map(|k| r.range(b.lo[k], b.hi[k]));
                    let dir = [r.range(-1.0, 1.0), r.range(-1.0, 1.0), r.range(-1.0, 1.0)];
                    let h = 1e-6 * norm(sub(b.hi, b.lo)).max(1e-3);
                    let q = [0, 1, 2].map(|k| (p[k] + h * dir[k]).clamp(b.lo[k], b.hi[k]));
                    let (Some(a), Some(c)) = (pixel(&v, p), pixel(&v, q)) else {
                        continue;
                    };
                    let world = norm(sub(p, q));
                    if world == 0.0 {
                        continue;
                    }
                    let px = (a[0] - c[0]).hypot(a[1] - c[1]);
                    assert!(px / world <= bound * (1.0 + 1e-4), "{v:?} {b:?} {p:?}");
                }
            }
        }
    }

    #[test]
    fn extremes_give_finite_answers() {
        let b = unit_box();
        let c = b.center();
        for fov in [1e-3, 1e-12, 0.5, 90.0, 170.0, 179.99, 1e9] {
            for eye in [
                [50.0, 50.0, 50.0],
                [0.0, 0.0, 0.0],
                [100.0, 50.0, 50.0],
                [1e8, 0.0, 0.0],
                [-1e8, 1e8, 1e8],
                [50.0, 50.0, 100.0 + 1e-12],
            ] {
                for up in [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]] {
                    let v = View::perspective(eye, c, up, fov, 1920, 1080);
                    let a = v.assess(&b);
                    assert!(a.visible, "{eye:?} {fov}");
                    assert!(a.area_fraction > 0.0 && a.area_fraction <= 1.0);
                    assert!(a.pixels_per_world_unit.is_finite() && a.pixels_per_world_unit > 0.0);
                    let o = View::orthographic(eye, c, up, 1e-9 + fov.min(1e6), 7, 3);
                    let ao = o.assess(&b);
                    assert!(ao.area_fraction.is_finite() && ao.pixels_per_world_unit.is_finite());
                }
            }
        }
        // The eye inside the box sees it fill the screen.
        let v = View::perspective(c, [0.0; 3], [0.0, 0.0, 1.0], 45.0, 10, 10);
        let a = v.assess(&b);
        assert_eq!(a.area_fraction, 1.0);
        // Eye on the look-at point still gets a frame.
        let v = View::perspective(c, c, [0.0, 0.0, 1.0], 45.0, 10, 10);
        assert!(v.forward().iter().all(|x| x.is_finite()));
        // A million volume sizes away the box is a speck, yet visible and measurable.
        let far = View::perspective([1e8, 50.0, 50.0], c, [0.0, 0.0, 1.0], 45.0, 1000, 1000);
        let a = far.assess(&b);
        assert!(a.visible && a.area_fraction > 0.0 && a.area_fraction < 1e-10);
        assert!(
            (a.pixels_per_world_unit - 1000.0 / (2.0 * 1e8 * (22.5f64).to_radians().tan())).abs()
                < 1e-3 * a.pixels_per_world_unit
        );
    }

    #[test]
    fn spacing_maps_voxels_to_world() {
        let v = View::perspective([0.0; 3], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], 45.0, 10, 10)
            .with_spacing([2.0, 3.0, 0.5]);
        let w = v.world_box(&Aabb::new([1.0, 2.0, 4.0], [3.0, 4.0, 8.0]));
        assert_eq!(w.lo, [2.0, 6.0, 2.0]);
        assert_eq!(w.hi, [6.0, 12.0, 4.0]);
        assert_eq!(v.near(), 0.5e-3);
    }

    #[test]
    fn ortho_scale_is_constant() {
        let v = View::orthographic([0.0, -10.0, 0.0], [0.0; 3], [0.0, 0.0, 1.0], 20.0, 200, 100);
        let a = v.assess(&Aabb::new([-1.0; 3], [1.0; 3]));
        assert_eq!(a.pixels_per_world_unit, 5.0);
        // 2×2 world units of a 40×20 view
        assert!((a.area_fraction - 4.0 / 800.0).abs() < 1e-12);
    }
}
