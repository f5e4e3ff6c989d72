//! Synthetic scenes for the detector's tests: a board at a known pose seen by a distorted
//! pinhole camera (4x4 supersampled ray-plane intersection, so edge pixels carry their true
//! area coverage), or by a LiDAR-like spherical scanner (random beam directions, beam
//! footprint blur, reflectivity noise, nearest-pixel splat and nearest-neighbour hole fill).
//! Truth corners are the projections of (i * s, j * s, 0).

use image::{ImageBuffer, Luma};
use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

pub(crate) use crate::sim::photo::{Glare, Hand};

pub(crate) type GrayF32 = ImageBuffer<Luma<f32>, Vec<f32>>;

/// A projection from the sensor frame (x right, y down, z forward) to pixels and back.
pub(crate) trait Projector {
    fn size(&self) -> (usize, usize);
    fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>>;
    /// Direction (not normalised) of the ray through pixel (u, v).
    fn ray(&self, u: f64, v: f64) -> Vector3<f64>;
}

/// Pinhole with OpenCV k1 k2 p1 p2 k3 distortion on normalised coordinates.
pub(crate) struct DistortedPinhole {
    pub w: usize,
    pub h: usize,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub dist: [f64; 5],
    /// Undistorted normalised coordinates at every `map_step`-th pixel, bilinearly
    /// interpolated in `ray`: exact undistortion per sub-sample would cost seconds per image;
    /// the interpolation error is ~1e-3 px at step 4 for |k1| ~ 0.1.
    map: Vec<Vector2<f64>>,
    map_step: f64,
    map_nx: usize,
}

impl DistortedPinhole {
    pub fn new(w: usize, h: usize, f: f64, dist: [f64; 5]) -> Self {
        let mut cam = DistortedPinhole {
            w,
            h,
            fx: f,
            fy: f,
            cx: (w as f64 - 1.0) / 2.0,
            cy: (h as f64 - 1.0) / 2.0,
            dist,
            map: Vec::new(),
            map_step: 4.0,
            map_nx: 0,
        };
        let nx = (w as f64 / cam.map_step).ceil() as usize + 3;
        let ny = (h as f64 / cam.map_step).ceil() as usize + 3;
        let mut map = Vec::with_capacity(nx * ny);
        let mut guess = Vector2::zeros();
        for y in 0..ny {
            for x in 0..nx {
                let u = x as f64 * cam.map_step - 2.0 * cam.map_step;
                let v = y as f64 * cam.map_step - 2.0 * cam.map_step;
                if x == 0 {
                    guess = Vector2::new((u - cam.cx) / f, (v - cam.cy) / f);
                }
                guess = cam.undistort(u, v, guess);
                map.push(guess);
            }
        }
        cam.map = map;
        cam.map_nx = nx;
        cam
    }

    /// The camera of the calibration rig: 1920x1200, ~78 degrees wide, k1 = -0.12.
    pub fn rig_camera() -> Self {
        DistortedPinhole::new(1920, 1200, 1185.0, [-0.12, 0.03, 4e-4, -3e-4, 0.0])
    }

    pub fn distort(&self, x: f64, y: f64) -> Vector2<f64> {
        let [k1, k2, p1, p2, k3] = self.dist;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        Vector2::new(
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    fn undistort(&self, u: f64, v: f64, guess: Vector2<f64>) -> Vector2<f64> {
        let target = Vector2::new((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        let mut p = guess;
        for _ in 0..20 {
            let e = self.distort(p.x, p.y) - target;
            if e.norm() < 1e-14 {
                break;
            }
            let h = 1e-7;
            let jx = (self.distort(p.x + h, p.y) - self.distort(p.x, p.y)) / h;
            let jy = (self.distort(p.x, p.y + h) - self.distort(p.x, p.y)) / h;
            let m = nalgebra::Matrix2::new(jx.x, jy.x, jx.y, jy.y);
            match m.try_inverse() {
                Some(inv) => p -= inv * e,
                None => break,
            }
        }
        p
    }
}

impl Projector for DistortedPinhole {
    fn size(&self) -> (usize, usize) {
        (self.w, self.h)
    }

    fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p.z <= 1e-6 {
            return None;
        }
        let d = self.distort(p.x / p.z, p.y / p.z);
        Some(Vector2::new(
            self.fx * d.x + self.cx,
            self.fy * d.y + self.cy,
        ))
    }

    fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        let gx = (u / self.map_step + 2.0).clamp(0.0, (self.map_nx - 2) as f64);
        let ny = self.map.len() / self.map_nx;
        let gy = (v / self.map_step + 2.0).clamp(0.0, (ny - 2) as f64);
        let (x0, y0) = (gx.floor() as usize, gy.floor() as usize);
        let (fx, fy) = (gx - x0 as f64, gy - y0 as f64);
        let m = |x: usize, y: usize| self.map[y * self.map_nx + x];
        let a = m(x0, y0) * (1.0 - fx) + m(x0 + 1, y0) * fx;
        let b = m(x0, y0 + 1) * (1.0 - fx) + m(x0 + 1, y0 + 1) * fx;
        let n = a * (1.0 - fy) + b * fy;
        Vector3::new(n.x, n.y, 1.0)
    }
}

/// Spherical projection of a LiDAR: azimuth along u, elevation along v, linear in angle.
pub(crate) struct Spherical {
    pub w: usize,
    pub h: usize,
    pub hfov_rad: f64,
    pub vfov_rad: f64,
}

impl Spherical {
    /// Livox-Avia-like: 600x600 over 70.4 x 77.2 degrees.
    pub fn avia() -> Self {
        Spherical {
            w: 600,
            h: 600,
            hfov_rad: 70.4f64.to_radians(),
            vfov_rad: 77.2f64.to_radians(),
        }
    }
}

impl Projector for Spherical {
    fn size(&self) -> (usize, usize) {
        (self.w, self.h)
    }

    fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p.z <= 1e-6 {
            return None;
        }
        let az = p.x.atan2(p.z);
        let el = p.y.atan2((p.x * p.x + p.z * p.z).sqrt());
        Some(Vector2::new(
            az / self.hfov_rad * self.w as f64 + (self.w as f64 - 1.0) / 2.0,
            el / self.vfov_rad * self.h as f64 + (self.h as f64 - 1.0) / 2.0,
        ))
    }

    fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        let az = (u - (self.w as f64 - 1.0) / 2.0) / self.w as f64 * self.hfov_rad;
        let el = (v - (self.h as f64 - 1.0) / 2.0) / self.h as f64 * self.vfov_rad;
        Vector3::new(el.cos() * az.sin(), el.sin(), el.cos() * az.cos())
    }
}

/// A printed board: inner corners, squares, white margin, grey levels; optionally outer squares
/// cut short, and a frame and a panel around the margin (boards as printed and mounted).
#[derive(Debug, Clone, Copy)]
pub(crate) struct BoardModel {
    pub cols: usize,
    pub rows: usize,
    pub square_m: f64,
    pub margin_m: f64,
    pub dark: f64,
    pub light: f64,
    /// Depth of the outer row of squares, as a fraction of a square (1: whole squares; OpenCV's
    /// sample board is about 0.5).
    pub outer_frac: f64,
    /// A band of grey `frame` and width `frame_m` around the margin.
    pub frame_m: f64,
    pub frame: f64,
    /// Then a band of grey `panel` and width `panel_m` (the panel the print is glued on).
    pub panel_m: f64,
    pub panel: f64,
}

impl BoardModel {
    pub fn paper(dark: f64, light: f64) -> Self {
        BoardModel {
            cols: 9,
            rows: 6,
            square_m: 0.05,
            margin_m: 0.03,
            dark,
            light,
            outer_frac: 1.0,
            frame_m: 0.0,
            frame: dark,
            panel_m: 0.0,
            panel: 0.5,
        }
    }

    /// Half-width of the surround beyond the squares.
    fn surround_m(&self) -> f64 {
        self.margin_m + self.frame_m + self.panel_m
    }

    /// Region id at board-plane point (x, y): square index, margin (-1), frame (-3), panel
    /// (-4) or off the board (-2); and the grey level (None off the board).
    fn sample(&self, x: f64, y: f64) -> (i64, Option<f64>) {
        let s = self.square_m;
        let cut = s * self.outer_frac;
        let (x0, x1) = (-cut, (self.cols - 1) as f64 * s + cut);
        let (y0, y1) = (-cut, (self.rows - 1) as f64 * s + cut);
        // Distance outside the squares' rectangle (Chebyshev: bands are rectangular rings).
        let out = (x0 - x).max(x - x1).max(y0 - y).max(y - y1);
        if out > self.surround_m() {
            return (-2, None);
        }
        if out > self.margin_m + self.frame_m {
            return (-4, Some(self.panel));
        }
        if out > self.margin_m {
            return (-3, Some(self.frame));
        }
        if x < x0 || x >= x1 || y < y0 || y >= y1 {
            return (-1, Some(self.light));
        }
        let i = (x / s).floor() as i64;
        let j = (y / s).floor() as i64;
        let dark = (i + j).rem_euclid(2) == 0;
        (
            ((i + 5) * 1000 + j + 5),
            Some(if dark { self.dark } else { self.light }),
        )
    }

    /// The outline (with margin) as board-plane points, for bounding boxes.
    fn outline(&self) -> Vec<Vector2<f64>> {
        let s = self.square_m;
        let e = s * self.outer_frac + self.surround_m();
        let (x0, x1) = (-e, (self.cols - 1) as f64 * s + e);
        let (y0, y1) = (-e, (self.rows - 1) as f64 * s + e);
        let mut pts = Vec::new();
        for k in 0..=40 {
            let t = k as f64 / 40.0;
            pts.push(Vector2::new(x0 + t * (x1 - x0), y0));
            pts.push(Vector2::new(x0 + t * (x1 - x0), y1));
            pts.push(Vector2::new(x0, y0 + t * (y1 - y0)));
            pts.push(Vector2::new(x1, y0 + t * (y1 - y0)));
        }
        pts
    }
}

/// A board at a pose: `sensor_from_board` maps board-plane points (x, y, 0) to the sensor.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PlacedBoard {
    pub board: BoardModel,
    pub sensor_from_board: Isometry3<f64>,
}

impl PlacedBoard {
    /// Board-plane point hit by the ray from the origin along `d`, if in front.
    fn hit(&self, d: &Vector3<f64>) -> Option<Vector2<f64>> {
        let r = self.sensor_from_board.rotation;
        let n = r * Vector3::z();
        let t = self.sensor_from_board.translation.vector;
        let den = n.dot(d);
        if den.abs() < 1e-12 {
            return None;
        }
        let s = n.dot(&t) / den;
        if s <= 0.0 {
            return None;
        }
        let p = r.inverse() * (s * d - t);
        Some(Vector2::new(p.x, p.y))
    }

    fn sample_ray(&self, d: &Vector3<f64>) -> (i64, Option<f64>) {
        match self.hit(d) {
            Some(b) => self.board.sample(b.x, b.y),
            None => (-2, None),
        }
    }

    /// Truth: every inner corner (i, j) with its projection.
    pub fn truth(&self, proj: &dyn Projector) -> Vec<((i32, i32), Vector2<f64>)> {
        let s = self.board.square_m;
        let mut out = Vec::new();
        for j in 0..self.board.rows {
            for i in 0..self.board.cols {
                let p = self.sensor_from_board * Point3::new(i as f64 * s, j as f64 * s, 0.0);
                if let Some(px) = proj.project(&p.coords) {
                    out.push(((i as i32, j as i32), px));
                }
            }
        }
        out
    }

    /// Local square size in pixels at corner (i, j) (shorter of the two steps).
    pub fn square_px(&self, proj: &dyn Projector, i: i32, j: i32) -> f64 {
        let s = self.board.square_m;
        let p = |a: f64, b: f64| {
            proj.project(&(self.sensor_from_board * Point3::new(a * s, b * s, 0.0)).coords)
        };
        match (
            p(i as f64, j as f64),
            p(i as f64 + 1.0, j as f64),
            p(i as f64, j as f64 + 1.0),
        ) {
            (Some(a), Some(b), Some(c)) => (b - a).norm().min((c - a).norm()),
            _ => 0.0,
        }
    }

    fn bbox(&self, proj: &dyn Projector) -> Option<(usize, usize, usize, usize)> {
        let (w, h) = proj.size();
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for b in self.board.outline() {
            let p = self.sensor_from_board * Point3::new(b.x, b.y, 0.0);
            let px = proj.project(&p.coords)?;
            x0 = x0.min(px.x);
            y0 = y0.min(px.y);
            x1 = x1.max(px.x);
            y1 = y1.max(px.y);
        }
        let x0 = (x0 - 3.0).max(0.0) as usize;
        let y0 = (y0 - 3.0).max(0.0) as usize;
        let x1 = ((x1 + 3.0).max(0.0) as usize).min(w - 1);
        let y1 = ((y1 + 3.0).max(0.0) as usize).min(h - 1);
        (x0 <= x1 && y0 <= y1).then_some((x0, y0, x1, y1))
    }
}

/// A board pose looking at the camera: centre at `dist_m` along a direction within
/// `off_axis` (normalised coords) of the optical axis, tilted by yaw/pitch up to `tilt_rad`,
/// rolled by any angle in `roll_rad`.
pub(crate) fn board_pose(
    rng: &mut ChaCha8Rng,
    board: &BoardModel,
    dist_m: (f64, f64),
    off_axis: (f64, f64),
    tilt_rad: f64,
    roll_rad: f64,
) -> Isometry3<f64> {
    let d = rng.random_range(dist_m.0..dist_m.1);
    let cx = rng.random_range(-off_axis.0..=off_axis.0);
    let cy = rng.random_range(-off_axis.1..=off_axis.1);
    let centre = Vector3::new(cx, cy, 1.0).normalize() * d;
    let yaw = rng.random_range(-tilt_rad..=tilt_rad);
    let pitch = rng.random_range(-tilt_rad..=tilt_rad);
    let roll = rng.random_range(-roll_rad..=roll_rad);
    let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), roll)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), pitch)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), yaw);
    let s = board.square_m;
    let c_board = Vector3::new(
        (board.cols as f64 - 1.0) * s / 2.0,
        (board.rows as f64 - 1.0) * s / 2.0,
        0.0,
    );
    let q = UnitQuaternion::from_rotation_matrix(&rot);
    Isometry3::from_parts(Translation3::from(centre - (q * c_board)), q)
}

/// Whether the whole board (with margin) projects inside the image, `margin` px in.
pub(crate) fn board_inside(pb: &PlacedBoard, proj: &dyn Projector, margin: f64) -> bool {
    let (w, h) = proj.size();
    pb.board.outline().iter().all(|b| {
        proj.project(&(pb.sensor_from_board * Point3::new(b.x, b.y, 0.0)).coords)
            .is_some_and(|p| {
                p.x > margin
                    && p.y > margin
                    && p.x < w as f64 - 1.0 - margin
                    && p.y < h as f64 - 1.0 - margin
            })
    })
}

/// A convex polygon in image coordinates with a grey level, drawn over the scene.
#[derive(Debug, Clone)]
pub(crate) struct Poly {
    pub pts: Vec<Vector2<f64>>,
    pub value: f64,
}

impl Poly {
    pub fn rect(cx: f64, cy: f64, w: f64, h: f64, angle: f64, value: f64) -> Self {
        let (c, s) = (angle.cos(), angle.sin());
        let pts = [(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)]
            .iter()
            .map(|&(a, b)| {
                let (x, y) = (a * w, b * h);
                Vector2::new(cx + c * x - s * y, cy + s * x + c * y)
            })
            .collect();
        Poly { pts, value }
    }

    pub fn contains(&self, p: &Vector2<f64>) -> bool {
        crate::sim::photo::inside_convex(&self.pts, p)
    }

    /// Distance from `p` to the polygon (0 inside).
    pub fn distance(&self, p: &Vector2<f64>) -> f64 {
        if self.contains(p) {
            return 0.0;
        }
        let n = self.pts.len();
        (0..n)
            .map(|k| {
                let a = self.pts[k];
                let b = self.pts[(k + 1) % n];
                let t = ((p - a).dot(&(b - a)) / (b - a).norm_squared()).clamp(0.0, 1.0);
                (a + t * (b - a) - p).norm()
            })
            .fold(f64::INFINITY, f64::min)
    }

    fn draw(&self, img: &mut [f32], w: usize, h: usize) {
        let x0 = self
            .pts
            .iter()
            .map(|p| p.x)
            .fold(f64::MAX, f64::min)
            .floor()
            .max(0.0) as usize;
        let y0 = self
            .pts
            .iter()
            .map(|p| p.y)
            .fold(f64::MAX, f64::min)
            .floor()
            .max(0.0) as usize;
        let x1 = (self
            .pts
            .iter()
            .map(|p| p.x)
            .fold(f64::MIN, f64::max)
            .ceil()
            .max(0.0) as usize)
            .min(w - 1);
        let y1 = (self
            .pts
            .iter()
            .map(|p| p.y)
            .fold(f64::MIN, f64::max)
            .ceil()
            .max(0.0) as usize)
            .min(h - 1);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let c = Vector2::new(x as f64, y as f64);
                let d = self.distance(&c);
                let cov = if d > 1.0 {
                    0.0
                } else if d == 0.0 && self.distance_to_edge(&c) > 1.0 {
                    1.0
                } else {
                    let mut k = 0;
                    for sy in 0..4 {
                        for sx in 0..4 {
                            let q = c + Vector2::new(
                                (sx as f64 + 0.5) / 4.0 - 0.5,
                                (sy as f64 + 0.5) / 4.0 - 0.5,
                            );
                            if self.contains(&q) {
                                k += 1;
                            }
                        }
                    }
                    k as f64 / 16.0
                };
                if cov > 0.0 {
                    let o = &mut img[y * w + x];
                    *o = (*o as f64 * (1.0 - cov) + self.value * cov) as f32;
                }
            }
        }
    }

    fn distance_to_edge(&self, p: &Vector2<f64>) -> f64 {
        let n = self.pts.len();
        (0..n)
            .map(|k| {
                let a = self.pts[k];
                let b = self.pts[(k + 1) % n];
                let t = ((p - a).dot(&(b - a)) / (b - a).norm_squared()).clamp(0.0, 1.0);
                (a + t * (b - a) - p).norm()
            })
            .fold(f64::INFINITY, f64::min)
    }
}

/// What to put in a camera scene.
#[derive(Debug, Clone, Default)]
pub(crate) struct CameraScene {
    pub boards: Vec<PlacedBoard>,
    /// Clutter shapes drawn behind the boards.
    pub clutter: Vec<Poly>,
    /// Occluders drawn in front of the boards.
    pub occluders: Vec<Poly>,
    /// Blocky random texture patches (x0, y0, size, cell) drawn behind the boards.
    pub textures: Vec<(usize, usize, usize, usize)>,
    pub noise_sigma: f64,
    /// Gaussian blur (pixels) of the rendered scene before the noise: defocus, motion.
    pub blur_sigma: f64,
    /// Specular highlights on the boards' print (added before the occluders, clipped at 1).
    pub glare: Vec<Glare>,
    /// Hands holding the boards, drawn in front of everything (grey: the skin tone's luma).
    pub hands: Vec<Hand>,
    /// JPEG round trip at this quality after the noise (the image is quantised to 8 bits).
    pub jpeg_quality: Option<u8>,
    /// The camera's tone curve, applied to the light after the blur and before the noise.
    pub tone_curve: crate::camera::ToneCurve,
}

/// A room-like background: wall with a gradient and floor with tile lines.
fn room_background(w: usize, h: usize) -> Vec<f32> {
    let mut img = vec![0f32; w * h];
    let horizon = 0.7 * h as f64;
    for y in 0..h {
        for x in 0..w {
            let (xf, yf) = (x as f64, y as f64);
            let v = if yf < horizon {
                0.55 + 0.15 * yf / h as f64 + 0.05 * (xf / 170.0).sin()
            } else {
                // Floor tiles: grout lines in perspective.
                let depth = (yf - horizon + 20.0) / 20.0;
                let xt = (xf - w as f64 / 2.0) / depth / 8.0;
                let yt = 40.0 / depth;
                let grout =
                    xt.rem_euclid(1.0) < 0.06 || yt.rem_euclid(1.0) < 0.06 * 40.0 / depth.max(1.0);
                if grout { 0.25 } else { 0.38 }
            };
            img[y * w + x] = v as f32;
        }
    }
    img
}

pub(crate) fn render_camera(
    cam: &DistortedPinhole,
    scene: &CameraScene,
    rng: &mut ChaCha8Rng,
) -> GrayF32 {
    let (w, h) = (cam.w, cam.h);
    let mut img = room_background(w, h);
    for &(x0, y0, size, cell) in &scene.textures {
        let ncell = size / cell + 1;
        let vals: Vec<f32> = (0..ncell * ncell)
            .map(|_| rng.random_range(0.05..0.95))
            .collect();
        for y in y0..(y0 + size).min(h) {
            for x in x0..(x0 + size).min(w) {
                img[y * w + x] = vals[((y - y0) / cell) * ncell + (x - x0) / cell];
            }
        }
    }
    for p in &scene.clutter {
        p.draw(&mut img, w, h);
    }
    let mut on_board = vec![0f32; w * h];
    for pb in &scene.boards {
        draw_board(&mut img, &mut on_board, cam, pb);
    }
    for g in &scene.glare {
        for (k, v) in img.iter_mut().enumerate() {
            if on_board[k] > 0.0 {
                let add = g.at((k % w) as f64, (k / w) as f64) * on_board[k] as f64;
                *v = (*v as f64 + add).min(1.0) as f32;
            }
        }
    }
    for p in &scene.occluders {
        p.draw(&mut img, w, h);
    }
    crate::sim::photo::paint_hands(&scene.hands, w as u32, h as u32, |u, v, c, cov| {
        let luma = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
        let o = &mut img[v as usize * w + u as usize];
        *o = (*o as f64 * (1.0 - cov) + luma * cov) as f32;
    });
    if scene.blur_sigma > 0.0 {
        let sharp =
            ImageBuffer::<Luma<f32>, _>::from_raw(w as u32, h as u32, img).expect("size matches");
        img = imageproc::filter::gaussian_blur_f32(&sharp, scene.blur_sigma as f32).into_raw();
    }
    if scene.tone_curve != crate::camera::ToneCurve::Linear {
        for v in img.iter_mut() {
            *v = scene.tone_curve.encode(*v as f64) as f32;
        }
    }
    let out = finish(img, w, h, scene.noise_sigma, rng);
    match scene.jpeg_quality {
        None => out,
        Some(q) => {
            let grey = image::GrayImage::from_fn(w as u32, h as u32, |u, v| {
                Luma([(out.get_pixel(u, v)[0] * 255.0).round().clamp(0.0, 255.0) as u8])
            });
            let back = crate::sim::photo::jpeg_round_trip_gray(&grey, q).expect("in-memory JPEG");
            ImageBuffer::from_fn(w as u32, h as u32, |u, v| {
                Luma([back.get_pixel(u, v)[0] as f32 / 255.0])
            })
        }
    }
}

/// The image quadrilateral of a board's outer edge (corners in order round the board).
pub(crate) fn outer_quad(pb: &PlacedBoard, proj: &dyn Projector) -> Option<[Vector2<f64>; 4]> {
    let b = &pb.board;
    let e = b.square_m * b.outer_frac + b.surround_m();
    let (x0, x1) = (-e, (b.cols - 1) as f64 * b.square_m + e);
    let (y0, y1) = (-e, (b.rows - 1) as f64 * b.square_m + e);
    let p = |x: f64, y: f64| proj.project(&(pb.sensor_from_board * Point3::new(x, y, 0.0)).coords);
    Some([p(x0, y0)?, p(x1, y0)?, p(x1, y1)?, p(x0, y1)?])
}

/// A glare blob over part of the board (see [`Glare::random_on`]).
pub(crate) fn glare_on(rng: &mut ChaCha8Rng, pb: &PlacedBoard, proj: &dyn Projector) -> Glare {
    let quad = outer_quad(pb, proj).expect("board in front of the camera");
    let s = pb.square_px(proj, pb.board.cols as i32 / 2, pb.board.rows as i32 / 2);
    Glare::random_on(rng, &quad, s)
}

/// `n` hands gripping the board's outer edge at random places (a finger is 18 mm wide; the
/// thumb reaches `reach_m` past the edge onto the board).
pub(crate) fn hands_on(
    rng: &mut ChaCha8Rng,
    pb: &PlacedBoard,
    proj: &dyn Projector,
    n: usize,
    reach_m: (f64, f64),
) -> Vec<Hand> {
    let b = &pb.board;
    let e = b.square_m * b.outer_frac + b.surround_m();
    let (x0, x1) = (-e, (b.cols - 1) as f64 * b.square_m + e);
    let (y0, y1) = (-e, (b.rows - 1) as f64 * b.square_m + e);
    let p = |x: f64, y: f64| {
        proj.project(&(pb.sensor_from_board * Point3::new(x, y, 0.0)).coords)
            .expect("board in front of the camera")
    };
    let first_side = rng.random_range(0..4);
    (0..n)
        .map(|k| {
            let t = rng.random_range(0.2..0.8);
            // Board-plane point on the edge and the inward unit vector there.
            let (bx, by, ix, iy) = match (first_side + 2 * k + k / 2) % 4 {
                0 => (x0 + t * (x1 - x0), y0, 0.0, 1.0),
                1 => (x1, y0 + t * (y1 - y0), -1.0, 0.0),
                2 => (x0 + t * (x1 - x0), y1, 0.0, -1.0),
                _ => (x0, y0 + t * (y1 - y0), 1.0, 0.0),
            };
            let edge = p(bx, by);
            let inward = p(bx + 0.01 * ix, by + 0.01 * iy) - edge;
            let finger_px = (p(bx + 0.018 * iy, by + 0.018 * ix) - edge).norm();
            let reach_m = rng.random_range(reach_m.0..reach_m.1);
            let reach_px = (p(bx + reach_m * ix, by + reach_m * iy) - edge).norm();
            Hand::gripping(rng, edge, inward, finger_px, reach_px)
        })
        .collect()
}

fn finish(mut img: Vec<f32>, w: usize, h: usize, sigma: f64, rng: &mut ChaCha8Rng) -> GrayF32 {
    if sigma > 0.0 {
        let n = Normal::new(0.0, sigma).expect("positive sigma");
        for v in img.iter_mut() {
            *v = (*v as f64 + n.sample(rng)).clamp(0.0, 1.0) as f32;
        }
    }
    ImageBuffer::from_raw(w as u32, h as u32, img).expect("size matches")
}

/// Draws a board; `on_board` gets each pixel's coverage by the board (for glare).
fn draw_board(img: &mut [f32], on_board: &mut [f32], proj: &dyn Projector, pb: &PlacedBoard) {
    let (w, _) = proj.size();
    let Some((x0, y0, x1, y1)) = pb.bbox(proj) else {
        return;
    };
    for y in y0..=y1 {
        for x in x0..=x1 {
            let (xf, yf) = (x as f64, y as f64);
            let probes = [
                (0.0, 0.0),
                (-0.5, -0.5),
                (0.5, -0.5),
                (-0.5, 0.5),
                (0.5, 0.5),
            ];
            let ids: Vec<(i64, Option<f64>)> = probes
                .iter()
                .map(|&(dx, dy)| pb.sample_ray(&proj.ray(xf + dx, yf + dy)))
                .collect();
            let bg = img[y * w + x] as f64;
            let (value, cover) = if ids.iter().all(|s| s.0 == ids[0].0) {
                match ids[0].1 {
                    Some(v) => (v, 1.0),
                    None => continue,
                }
            } else {
                let mut acc = 0.0;
                let mut hits = 0;
                for sy in 0..4 {
                    for sx in 0..4 {
                        let u = xf + (sx as f64 + 0.5) / 4.0 - 0.5;
                        let v = yf + (sy as f64 + 0.5) / 4.0 - 0.5;
                        let s = pb.sample_ray(&proj.ray(u, v)).1;
                        hits += s.is_some() as usize;
                        acc += s.unwrap_or(bg);
                    }
                }
                (acc / 16.0, hits as f32 / 16.0)
            };
            img[y * w + x] = value as f32;
            on_board[y * w + x] = on_board[y * w + x].max(cover);
        }
    }
}

/// What to put in a LiDAR scene.
#[derive(Debug, Clone)]
pub(crate) struct LidarScene {
    pub board: PlacedBoard,
    /// Samples per pixel (Avia over ~1 s densified: ~0.5).
    pub density: f64,
    /// Beam footprint sigma in pixels.
    pub beam_sigma_px: f64,
    pub noise_sigma: f64,
    /// Boxes in the background, in pixel coordinates, with reflectivity.
    pub boxes: Vec<Poly>,
}

/// Background reflectivity along pixel (u, v): smooth wall, darker floor, boxes.
fn lidar_background(scene: &LidarScene, u: f64, v: f64, h: usize) -> f64 {
    let p = Vector2::new(u, v);
    for b in scene.boxes.iter().rev() {
        if b.contains(&p) {
            return b.value;
        }
    }
    if v > 0.75 * h as f64 {
        0.18 + 0.03 * (u / 40.0).sin()
    } else {
        0.32 + 0.08 * (u / 90.0).sin() * (v / 120.0).cos()
    }
}

pub(crate) fn render_lidar(proj: &Spherical, scene: &LidarScene, rng: &mut ChaCha8Rng) -> GrayF32 {
    let (w, h) = (proj.w, proj.h);
    let mut sum = vec![0f64; w * h];
    let mut cnt = vec![0u32; w * h];
    let n_samples = (scene.density * (w * h) as f64) as usize;
    let beam = Normal::new(0.0, scene.beam_sigma_px.max(1e-9)).expect("positive sigma");
    let noise = Normal::new(0.0, scene.noise_sigma.max(1e-9)).expect("positive sigma");
    for _ in 0..n_samples {
        let u = rng.random_range(-0.5..w as f64 - 0.5);
        let v = rng.random_range(-0.5..h as f64 - 0.5);
        // Beam footprint: the return mixes what a few sub-rays around the centre see.
        let mut refl = 0.0;
        const K: usize = 5;
        for k in 0..K {
            let (du, dv) = if k == 0 {
                (0.0, 0.0)
            } else {
                (beam.sample(rng), beam.sample(rng))
            };
            let (uu, vv) = (u + du, v + dv);
            refl += match scene.board.sample_ray(&proj.ray(uu, vv)).1 {
                Some(r) => r,
                None => lidar_background(scene, uu, vv, h),
            };
        }
        refl = refl / K as f64 + noise.sample(rng);
        let (x, y) = (u.round() as usize, v.round() as usize);
        if x < w && y < h {
            sum[y * w + x] += refl;
            cnt[y * w + x] += 1;
        }
    }
    // Nearest-valid-neighbour fill (breadth first), as a densifying projection would do.
    let mut img = vec![0f32; w * h];
    let mut filled = vec![false; w * h];
    let mut queue = std::collections::VecDeque::new();
    let mut seeds = Vec::new();
    for k in 0..w * h {
        if cnt[k] > 0 {
            img[k] = (sum[k] / cnt[k] as f64) as f32;
            filled[k] = true;
            seeds.push(k);
        }
    }
    // Random order among equally near sources: a raster-order queue would fill every hole
    // from its upper/left neighbour and shift the image by ~0.2 px.
    use rand::seq::SliceRandom;
    seeds.shuffle(rng);
    queue.extend(seeds);
    while let Some(k) = queue.pop_front() {
        let (x, y) = (k % w, k / w);
        let nbs = [
            (x > 0).then(|| k - 1),
            (x + 1 < w).then(|| k + 1),
            (y > 0).then(|| k - w),
            (y + 1 < h).then(|| k + w),
        ];
        for n in nbs.into_iter().flatten() {
            if !filled[n] {
                filled[n] = true;
                img[n] = img[k];
                queue.push_back(n);
            }
        }
    }
    ImageBuffer::from_raw(w as u32, h as u32, img).expect("size matches")
}

pub(crate) fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}
