//! One frame of the map (design.md sections 4 and 5): both scans placed at the image time and
//! projected into the image, the contours' LiDAR hits, each object's footprint, its height by
//! the proportion factor and by pixel rays, and its virtual points.
//!
//! Geometry is done in "geometry pixels": ideal (undistorted) pixels when the camera has
//! intrinsics (the homographies map there), raw pixels otherwise. Contours come in raw pixels
//! and are undistorted first; colours are read from the raw image.

use image::RgbImage;
use nalgebra::{Matrix3, Point2, Point3, Vector2, Vector3};

use crate::camera::PinholeCamera;
use crate::contour::detect::DetectedObject;
use crate::geometry::Pose3;
use crate::lidar2d::LaserScan;
use crate::map::footprint::{Footprint, fit_footprint};
use crate::map::{MapPoint, ObjectObservation, PointSource};
use crate::rig::{Rig, RigError};

/// Why a rig cannot be used for mapping.
#[derive(Debug, thiserror::Error)]
pub enum MapRigError {
    #[error("rig {path}: no camera")]
    NoCamera { path: String },
    #[error(
        "rig {path}: LiDAR `{lidar}` has no calibration (run `lidarcam calibrate vboard` and map with the calibrated rig it writes)"
    )]
    Uncalibrated { path: String, lidar: String },
    #[error("rig {path}: LiDAR `{lidar}` was calibrated to camera `{camera}`, not to `{expected}`")]
    OtherCamera {
        path: String,
        lidar: String,
        camera: String,
        expected: String,
    },
    #[error("rig {path}: LiDAR `{lidar}`: {reason}")]
    Invalid {
        path: String,
        lidar: String,
        reason: String,
    },
    #[error("rig {path}: the map needs at least one LiDAR")]
    NoLidar { path: String },
    #[error(transparent)]
    Rig(#[from] RigError),
}

/// A calibrated LiDAR as the map uses it.
#[derive(Debug, Clone)]
pub struct LidarView {
    pub name: String,
    /// Height of the scan plane above the floor, metres.
    pub height_m: f64,
    /// Scan plane `(x, y, 1)` to geometry pixels.
    pub homography: Matrix3<f64>,
    /// The 6-DoF extrinsic, when the camera's intrinsics were known at calibration.
    pub camera_from_lidar: Option<Pose3>,
    pub base_from_lidar: Pose3,
    /// Sign of the homography's third coordinate for points in front of the camera (the
    /// homography is known up to scale, sign included).
    front_sign: f64,
}

impl LidarView {
    /// Geometry pixel of a scan-plane point, `None` behind the camera.
    pub fn project(&self, p: &Point2<f64>) -> Option<Point2<f64>> {
        if let Some(c) = &self.camera_from_lidar
            && (c * Point3::new(p.x, p.y, 0.0)).z < 0.05
        {
            return None;
        }
        let q = self.homography * Vector3::new(p.x, p.y, 1.0);
        if q.z * self.front_sign <= 1e-9 {
            return None;
        }
        Some(Point2::new(q.x / q.z, q.y / q.z))
    }
}

/// The rig's camera and calibrated LiDARs, as the map needs them.
#[derive(Debug, Clone)]
pub struct MapRig {
    pub camera_name: String,
    pub camera_frame: String,
    pub width: u32,
    pub height: u32,
    /// The camera model, when intrinsics are known (then geometry pixels are ideal pixels).
    pub camera: Option<PinholeCamera>,
    /// LiDARs, lowest scan plane first.
    pub lidars: Vec<LidarView>,
}

impl MapRig {
    /// The map's view of a calibrated rig: the first camera and every LiDAR, each of which
    /// must carry a calibration to that camera.
    pub fn from_rig(rig: &Rig, path: &str) -> Result<MapRig, MapRigError> {
        let cam = rig.cameras.first().ok_or(MapRigError::NoCamera {
            path: path.to_string(),
        })?;
        if rig.lidars.is_empty() {
            return Err(MapRigError::NoLidar {
                path: path.to_string(),
            });
        }
        let mut lidars = Vec::new();
        for l in &rig.lidars {
            let cal = l
                .calibration
                .as_ref()
                .ok_or_else(|| MapRigError::Uncalibrated {
                    path: path.to_string(),
                    lidar: l.name.clone(),
                })?;
            if cal.camera != cam.name {
                return Err(MapRigError::OtherCamera {
                    path: path.to_string(),
                    lidar: l.name.clone(),
                    camera: cal.camera.clone(),
                    expected: cam.name.clone(),
                });
            }
            let invalid = |reason: String| MapRigError::Invalid {
                path: path.to_string(),
                lidar: l.name.clone(),
                reason,
            };
            let ideal = match cal.homography_pixels.as_str() {
                "ideal" => true,
                "raw" => false,
                other => {
                    return Err(invalid(format!(
                        "homography_pixels is `{other}`, expected `ideal` or `raw`"
                    )));
                }
            };
            if ideal && cam.intrinsics.is_none() {
                return Err(invalid(
                    "the homography maps to ideal pixels but the camera has no intrinsics".into(),
                ));
            }
            let homography = Matrix3::from_row_slice(&cal.homography);
            if !homography.iter().all(|v| v.is_finite()) || homography.determinant().abs() < 1e-12 {
                return Err(invalid("the homography is singular or not finite".into()));
            }
            let camera_from_lidar = match &cal.camera_from_lidar {
                Some(r) => Some(r.to_pose().map_err(|e| invalid(e.to_string()))?),
                None => None,
            };
            let base_from_lidar = l
                .base_from_lidar
                .to_pose()
                .map_err(|e| invalid(e.to_string()))?;
            // A point 2 m straight ahead of the LiDAR is in front of a forward camera.
            let ahead = homography * Vector3::new(2.0, 0.0, 1.0);
            lidars.push(LidarView {
                name: l.name.clone(),
                height_m: l.height_m,
                homography,
                camera_from_lidar,
                base_from_lidar,
                front_sign: if ahead.z < 0.0 { -1.0 } else { 1.0 },
            });
        }
        lidars.sort_by(|a, b| a.height_m.total_cmp(&b.height_m));
        let camera = if rig
            .lidars
            .iter()
            .all(|l| l.calibration.as_ref().unwrap().homography_pixels == "ideal")
        {
            cam.model()
        } else {
            None
        };
        Ok(MapRig {
            camera_name: cam.name.clone(),
            camera_frame: cam.frame_id(),
            width: cam.width,
            height: cam.height,
            camera,
            lidars,
        })
    }

    /// Geometry pixel of a raw pixel.
    pub fn geometry_from_raw(&self, uv: &Point2<f64>) -> Option<Point2<f64>> {
        match &self.camera {
            Some(c) => c.ideal_from_pixel(uv),
            None => Some(*uv),
        }
    }

    /// Raw pixel of a geometry pixel.
    pub fn raw_from_geometry(&self, uv: &Point2<f64>) -> Point2<f64> {
        match &self.camera {
            Some(c) => c.pixel_from_ideal(uv),
            None => *uv,
        }
    }

    /// The viewing ray of a geometry pixel in the frame of LiDAR `l` (origin, direction), when
    /// the 6-DoF extrinsic is known.
    pub fn ray_in_lidar(&self, l: usize, uv: &Point2<f64>) -> Option<(Point3<f64>, Vector3<f64>)> {
        let cam = self.camera.as_ref()?;
        let c = self.lidars[l].camera_from_lidar.as_ref()?;
        let i = &cam.intrinsics;
        let d = Vector3::new((uv.x - i.cx) / i.fx, (uv.y - i.cy) / i.fy, 1.0);
        let lidar_from_camera = c.inverse();
        Some((
            lidar_from_camera * Point3::origin(),
            lidar_from_camera.rotation * d,
        ))
    }
}

/// Settings of the per-frame geometry.
#[derive(Debug, Clone)]
pub struct FrameConfig {
    /// How far outside a contour's column extent a projected hit may fall and still count.
    pub inside_tolerance_px: f64,
    /// Fraction of a scan segment's in-view points that must fall inside a contour for the
    /// segment to belong to the object.
    pub min_inside_fraction: f64,
    /// Fewest LiDAR points of the chosen segment.
    pub min_hits: usize,
    /// Spacing of virtual points in geometry pixels.
    pub virtual_step_px: usize,
    /// Widest scan segment that can be an object, metres end to end.
    pub max_object_width_m: f64,
    /// Largest median horizontal distance between a higher LiDAR's hits and the lowest
    /// one's for both to be on the same object.
    pub max_plane_offset_m: f64,
    /// A contour whose top reaches this close to the image's top edge is cut: its height is
    /// not measured.
    pub top_margin_px: f64,
}

impl Default for FrameConfig {
    fn default() -> Self {
        FrameConfig {
            inside_tolerance_px: 3.0,
            min_inside_fraction: 0.5,
            min_hits: 3,
            virtual_step_px: 3,
            top_margin_px: 2.0,
            max_plane_offset_m: 0.1,
            max_object_width_m: 1.5,
        }
    }
}

/// A ray of a scan placed at the image time.
#[derive(Debug, Clone, Copy)]
pub struct PlacedPoint {
    pub ray: usize,
    /// In the LiDAR's frame as it was at the image time (motion during the sweep removed).
    pub p: Point2<f64>,
    /// Geometry pixel, `None` behind the camera.
    pub pixel: Option<Point2<f64>>,
    /// Scan segment (a run of neighbouring rays without a range jump).
    pub segment: usize,
}

/// A scan whose rays were each moved to the LiDAR's pose at the image time.
#[derive(Debug, Clone, Default)]
pub struct PlacedScan {
    pub points: Vec<PlacedPoint>,
    pub segments: usize,
    /// Rays in the scan (valid or not).
    pub rays: usize,
    /// Rays without a pose at their time (odometry missing) that were dropped.
    pub rays_without_pose: usize,
}

/// Places each ray of `scan` in the LiDAR frame at `t_image`: ray `j` measured at
/// `stamp + j * time_increment` from the pose `world_from_base(t_j) * base_from_lidar`.
pub fn place_scan(
    scan: &LaserScan,
    lidar: &LidarView,
    world_from_base: &dyn Fn(f64) -> Option<Pose3>,
    t_image: f64,
) -> PlacedScan {
    let mut out = PlacedScan::default();
    let Some(at_image) = world_from_base(t_image) else {
        out.rays_without_pose = scan.ranges.len();
        return out;
    };
    let lidar_at_image_from_world = (at_image * lidar.base_from_lidar).inverse();
    // Poses change slowly within a sweep: one per 8 rays, interpolated linearly in between,
    // is far below the range noise (0.25 m/s * 3 ms = 0.7 mm between samples).
    let mut cached: Option<(usize, Pose3)> = None;
    for j in 0..scan.ranges.len() {
        if !scan.is_valid(j) {
            continue;
        }
        let t = scan.stamp + j as f64 * scan.time_increment;
        let key = j / 8;
        let pose = match cached {
            Some((k, p)) if k == key => Some(p),
            _ => {
                let p = world_from_base(t)
                    .map(|w| lidar_at_image_from_world * w * lidar.base_from_lidar);
                if let Some(p) = p {
                    cached = Some((key, p));
                }
                p
            }
        };
        let Some(pose) = pose else {
            out.rays_without_pose += 1;
            continue;
        };
        let a = scan.angle(j);
        let r = scan.ranges[j] as f64;
        let q = pose * Point3::new(r * a.cos(), r * a.sin(), 0.0);
        let p = Point2::new(q.x, q.y);
        out.points.push(PlacedPoint {
            ray: j,
            p,
            pixel: lidar.project(&p),
            segment: 0,
        });
    }
    out.segments = segment(&mut out.points, scan.ranges.len());
    out.rays = scan.ranges.len();
    out
}

/// Splits points (in ray order) into segments at range jumps and gaps; returns the count. The
/// last segment joins the first when the scan wraps round without a jump.
fn segment(points: &mut [PlacedPoint], rays: usize) -> usize {
    if points.is_empty() {
        return 0;
    }
    let joined = |a: &PlacedPoint, b: &PlacedPoint| {
        let gap = (b.ray + rays - a.ray) % rays.max(1);
        let r = a.p.coords.norm().max(b.p.coords.norm());
        gap <= 3 && (b.p - a.p).norm() < 0.05 + 0.04 * r * gap as f64
    };
    let mut s = 0;
    points[0].segment = 0;
    for i in 1..points.len() {
        if !joined(&points[i - 1], &points[i]) {
            s += 1;
        }
        points[i].segment = s;
    }
    let n = points.len();
    if s > 0 && joined(&points[n - 1], &points[0]) {
        for p in points.iter_mut().filter(|p| p.segment == s) {
            p.segment = 0;
        }
        return s;
    }
    s + 1
}

/// One object of one frame: the observation, its footprint and virtual points.
#[derive(Debug, Clone)]
pub struct FrameObject {
    pub observation: ObjectObservation,
    pub footprint: Footprint,
    pub virtual_points: Vec<MapPoint>,
    /// Index of the contour in the frame's detection.
    pub contour: usize,
}

/// What one frame gave.
#[derive(Debug, Clone, Default)]
pub struct FrameResult {
    pub objects: Vec<FrameObject>,
    /// Every placed LiDAR point in the world frame, coloured from the image where it is in
    /// view (grey elsewhere).
    pub lidar_points: Vec<MapPoint>,
    /// Contours without enough LiDAR hits to be placed.
    pub contours_unplaced: usize,
}

/// Interpolates a per-column quantity known at scattered columns `(u, value)`, sorted by u,
/// at column `u` (no extrapolation beyond `max_gap_px`).
fn interpolate(samples: &[(f64, f64)], u: f64, max_gap_px: f64) -> Option<f64> {
    let i = samples.partition_point(|s| s.0 < u);
    match (i.checked_sub(1).map(|k| samples[k]), samples.get(i)) {
        (Some(a), Some(b)) if b.0 - a.0 > 1e-9 => {
            (b.0 - a.0 <= 3.0 * max_gap_px).then(|| a.1 + (u - a.0) / (b.0 - a.0) * (b.1 - a.1))
        }
        (Some(a), _) if u - a.0 <= max_gap_px => Some(a.1),
        (_, Some(b)) if b.0 - u <= max_gap_px => Some(b.1),
        _ => None,
    }
}

/// A column's height profile: per column, the LiDAR points' rows (geometry pixels) and scan
/// positions, interpolated.
struct HitColumns {
    /// `(u, v)` per hit, sorted by u.
    rows: Vec<(f64, f64)>,
    /// `(u, x)` and `(u, y)` per hit, sorted by u.
    xs: Vec<(f64, f64)>,
    ys: Vec<(f64, f64)>,
    gap: f64,
}

impl HitColumns {
    fn new(hits: &[(Point2<f64>, Point2<f64>)]) -> HitColumns {
        let mut sorted: Vec<_> = hits.to_vec();
        sorted.sort_by(|a, b| a.1.x.total_cmp(&b.1.x));
        let gap = if sorted.len() > 1 {
            let span = sorted[sorted.len() - 1].1.x - sorted[0].1.x;
            (span / (sorted.len() - 1) as f64 * 1.5).max(3.0)
        } else {
            3.0
        };
        HitColumns {
            rows: sorted.iter().map(|(_, px)| (px.x, px.y)).collect(),
            xs: sorted.iter().map(|(p, px)| (px.x, p.x)).collect(),
            ys: sorted.iter().map(|(p, px)| (px.x, p.y)).collect(),
            gap,
        }
    }
    fn row(&self, u: f64) -> Option<f64> {
        interpolate(&self.rows, u, self.gap)
    }
    fn position(&self, u: f64) -> Option<Point2<f64>> {
        Some(Point2::new(
            interpolate(&self.xs, u, self.gap)?,
            interpolate(&self.ys, u, self.gap)?,
        ))
    }
}

/// Height above the floor where the ray `(o, d)` (LiDAR frame, z up) passes closest to the
/// vertical line through `p`.
fn ray_height_at(
    o: &Point3<f64>,
    d: &Vector3<f64>,
    p: &Point2<f64>,
    lidar_height: f64,
) -> Option<f64> {
    let dh = Vector2::new(d.x, d.y);
    let n2 = dh.norm_squared();
    if n2 < 1e-12 {
        return None;
    }
    let s = (p.coords - Vector2::new(o.x, o.y)).dot(&dh) / n2;
    (s > 0.0).then(|| lidar_height + o.z + s * d.z)
}

/// An object's height from its per-column heights `(u, h)`, for a round object whose axis
/// projects to column `axis.0` within `axis.1` columns of it: the highest column but those
/// standing far above both neighbours (a column that climbed through a gap in the outline to
/// whatever stands behind; a pointed top rises from its neighbours by their slope only).
/// Neighbouring columns within one edge-map pixel (`step` columns) share their outline: one
/// column per edge-map pixel is taken.
fn object_top(heights: &[(f64, f64)], axis: Option<(f64, f64)>, step: usize) -> Option<f64> {
    let stepped: Vec<(f64, f64)> = heights.iter().copied().step_by(step.max(1)).collect();
    let h: Vec<f64> = stepped.iter().map(|(_, h)| *h).collect();
    let n = h.len();
    // Wider gaps: a run of columns that climbed together stands far above the object's
    // median column; a pointed top does not (a cone's tip is less than twice its median).
    let mut sorted = h.clone();
    sorted.sort_by(f64::total_cmp);
    let cap = sorted
        .get(n / 2)
        .map_or(f64::INFINITY, |m| m + (0.8 * m).max(0.15));
    // A column is plausible when it rises above a neighbour by no more than that
    // neighbour's own slope allows (plus 3 cm of outline noise).
    let plausible = |i: usize| {
        let side = |j: Option<usize>, k: Option<usize>| match (j, k) {
            (Some(j), Some(k)) => h[i] <= h[j] + 1.5 * (h[j] - h[k]).abs() + 0.03,
            (Some(j), None) => h[i] <= h[j] + 0.03,
            _ => false,
        };
        let at = |d: isize| {
            let j = i as isize + d;
            (j >= 0 && (j as usize) < n).then_some(j as usize)
        };
        n == 1 || side(at(-1), at(-2)) || side(at(1), at(2))
    };
    (0..n)
        .filter(|&i| axis.is_none_or(|(u, half)| (stepped[i].0 - u).abs() <= half))
        .filter(|&i| h[i] <= cap && plausible(i))
        .map(|i| h[i])
        .reduce(f64::max)
}

/// The detector's thinned outline pixels, to find where an object's outline lies above a
/// LiDAR hit in a column (an outer contour may hold two objects, one in front of the other:
/// the nearer one's top is the first outline above its own hits).
pub struct EdgeMap<'a> {
    pub edges: &'a image::GrayImage,
    /// Raw image pixels per edge-map pixel, x and y.
    pub scale: (f64, f64),
}

impl EdgeMap<'_> {
    fn at(&self, x: i64, y: i64) -> bool {
        let (w, h) = self.edges.dimensions();
        x >= 0
            && y >= 0
            && (x as u32) < w
            && (y as u32) < h
            && self.edges.get_pixel(x as u32, y as u32)[0] > 0
    }

    /// Whether an outline crosses the column at this pixel: an outline pixel in the column
    /// (8-connected curves have one in every column they span), or a gap of up to two pixels
    /// in a horizontal run of outline (which the thinning leaves): two outline pixels in a row
    /// on each side within three pixels. The steep sides of a pointed top have one pixel per
    /// row, so they do not close over the column below the tip.
    fn is_edge(&self, raw: &Point2<f64>) -> bool {
        let x = ((raw.x + 0.5) / self.scale.0 - 0.5).round() as i64;
        let y = ((raw.y + 0.5) / self.scale.1 - 0.5).round() as i64;
        let run = |a: i64, b: i64| self.at(a, y) && self.at(b, y);
        self.at(x, y)
            || ((run(x - 1, x - 2) || run(x - 2, x - 3))
                && (run(x + 1, x + 2) || run(x + 2, x + 3)))
    }
}

/// Where the object whose hit is at row `v_hit` of column `u` (geometry pixels) begins and
/// ends in that column: the first outline pixels above and below the hit (leaving a few
/// pixels either side of it free). Without an edge map, or where no outline is found above,
/// the contour's box top `box_top` stands in; below, the image's bottom.
fn vertical_extent(
    rig: &MapRig,
    edges: Option<&EdgeMap>,
    u: f64,
    v_hit: f64,
    box_top: f64,
) -> (f64, f64) {
    let bottom_limit = rig.height as f64 - 1.0;
    let Some(e) = edges else {
        return (box_top, bottom_limit);
    };
    let step = 0.5 * e.scale.1.min(e.scale.0).max(1.0);
    let raw_y = |v: f64| rig.raw_from_geometry(&Point2::new(u, v)).y;
    let mut top = None;
    let mut v = v_hit - 3.0 * e.scale.1;
    while raw_y(v) >= 0.0 {
        if e.is_edge(&rig.raw_from_geometry(&Point2::new(u, v))) {
            top = Some(v);
            break;
        }
        v -= step;
    }
    let mut bottom = bottom_limit;
    let mut v = v_hit + 3.0 * e.scale.1;
    while raw_y(v) <= bottom_limit {
        if e.is_edge(&rig.raw_from_geometry(&Point2::new(u, v))) {
            bottom = v;
            break;
        }
        v += step;
    }
    (top.unwrap_or(v.min(box_top)), bottom)
}

/// The segments of a scan that can be objects: no wider than `max_width_m` end to end, and in
/// front of what the scan sees beside them at one end at least (a piece of wall between two
/// objects is behind both of its neighbours).
pub fn object_segments(scan: &PlacedScan, max_width_m: f64) -> Vec<usize> {
    let n = scan.points.len();
    if n == 0 {
        return Vec::new();
    }
    let mut first = vec![usize::MAX; scan.segments];
    let mut last = vec![0usize; scan.segments];
    for (i, p) in scan.points.iter().enumerate() {
        let s = p.segment;
        if first[s] == usize::MAX {
            first[s] = i;
        }
        last[s] = i;
    }
    (0..scan.segments)
        .filter(|&s| first[s] != usize::MAX)
        .filter(|&s| {
            let (a, b) = (&scan.points[first[s]], &scan.points[last[s]]);
            if (b.p - a.p).norm() > max_width_m {
                return false;
            }
            // The rays beside the segment: a neighbour farther away (or no return at all)
            // means the segment stands in front of its background.
            let range = |p: &PlacedPoint| p.p.coords.norm();
            let before = &scan.points[(first[s] + n - 1) % n];
            let after = &scan.points[(last[s] + 1) % n];
            let gap = |x: &PlacedPoint, y: &PlacedPoint| {
                (y.ray as i64 - x.ray as i64).rem_euclid(scan.rays.max(1) as i64)
            };
            let front = |nb: &PlacedPoint, end: &PlacedPoint, g: i64| {
                nb.segment == s || g > 3 || range(nb) > range(end) + 0.1
            };
            front(before, a, gap(before, a)) || front(after, b, gap(b, after))
        })
        .collect()
}

/// A LiDAR point in its frame and its geometry pixel.
type Hit = (Point2<f64>, Point2<f64>);

/// Processes one frame: the image's contours against both placed scans. Each run of the
/// lowest LiDAR's hits (a scan segment) that falls inside a contour is one object; a higher
/// LiDAR's hits over the same columns and the same floor position join it.
#[allow(clippy::too_many_arguments)]
pub fn process_frame(
    rig: &MapRig,
    config: &FrameConfig,
    frame: usize,
    stamp_s: f64,
    image: &RgbImage,
    contours: &[DetectedObject],
    edges: Option<&EdgeMap>,
    scans: &[Option<PlacedScan>],
    world_from_base: &Pose3,
    range_noise_m: f64,
) -> FrameResult {
    let world_from_lidar: Vec<Pose3> = rig
        .lidars
        .iter()
        .map(|l| world_from_base * l.base_from_lidar)
        .collect();
    let (w, h) = (rig.width as f64, rig.height as f64);
    let colour_at = |px: &Point2<f64>| -> Option<[u8; 3]> {
        let raw = rig.raw_from_geometry(px);
        let (x, y) = (raw.x.round(), raw.y.round());
        (x >= 0.0 && y >= 0.0 && x < w && y < h).then(|| image.get_pixel(x as u32, y as u32).0)
    };
    let mut result = FrameResult::default();
    for ((scan, wl), l) in scans.iter().zip(&world_from_lidar).zip(&rig.lidars) {
        let Some(scan) = scan else { continue };
        for p in &scan.points {
            let q = wl * Point3::new(p.p.x, p.p.y, 0.0);
            result.lidar_points.push(MapPoint {
                // On the scan plane, at its measured height above the floor.
                xyz: [q.x, q.y, l.height_m],
                rgb: p.pixel.as_ref().and_then(colour_at).unwrap_or([128; 3]),
                source: PointSource::Lidar,
            });
        }
    }
    let in_image = |px: &Point2<f64>| {
        let raw = rig.raw_from_geometry(px);
        raw.x >= 0.0 && raw.y >= 0.0 && raw.x <= w - 1.0 && raw.y <= h - 1.0
    };
    // Per LiDAR and segment: the in-view points (with pixels) of the segment.
    let in_view: Vec<Vec<Vec<Hit>>> = scans
        .iter()
        .map(|s| {
            let Some(s) = s else { return Vec::new() };
            let mut v = vec![Vec::new(); s.segments];
            for p in &s.points {
                if let Some(px) = p.pixel.filter(|px| in_image(px)) {
                    v[p.segment].push((p.p, px));
                }
            }
            v
        })
        .collect();
    // The LiDAR whose hits give the footprints: the lowest with a scan this frame.
    let Some(low) = (0..rig.lidars.len()).find(|&l| scans[l].is_some()) else {
        result.contours_unplaced = contours.len();
        return result;
    };
    let scan_low = scans[low].as_ref().expect("found above");
    // Each contour's box in geometry pixels (outlines may be open curves, pieces of one
    // object's outline: a box is what they all give).
    let boxes: Vec<[f64; 4]> = contours
        .iter()
        .map(|c| {
            c.polygon
                .iter()
                .filter_map(|p| rig.geometry_from_raw(&Point2::new(p[0] as f64, p[1] as f64)))
                .fold(
                    [
                        f64::INFINITY,
                        f64::INFINITY,
                        f64::NEG_INFINITY,
                        f64::NEG_INFINITY,
                    ],
                    |b, p| [b[0].min(p.x), b[1].min(p.y), b[2].max(p.x), b[3].max(p.y)],
                )
        })
        .collect();
    let tol = config.inside_tolerance_px;
    let in_box = |b: &[f64; 4], px: &Point2<f64>| {
        px.x >= b[0] - tol && px.x <= b[2] + tol && px.y >= b[1] - tol && px.y <= b[3] + tol
    };
    let mut contour_used = vec![false; contours.len()];
    // Objects are the lowest LiDAR's foreground segments that the camera outlines: each
    // segment whose hits mostly fall in one contour's box.
    for segment in object_segments(scan_low, config.max_object_width_m) {
        let pts_in_view = &in_view[low][segment];
        if pts_in_view.len() < config.min_hits {
            continue;
        }
        let best = boxes
            .iter()
            .enumerate()
            .map(|(ci, b)| {
                (
                    ci,
                    pts_in_view.iter().filter(|(_, px)| in_box(b, px)).count(),
                )
            })
            .max_by_key(|&(_, n)| n);
        let Some((ci, n_in)) = best else { continue };
        if n_in < config.min_hits
            || (n_in as f64) < config.min_inside_fraction * pts_in_view.len() as f64
        {
            continue;
        }
        contour_used[ci] = true;
        let inside: Vec<(Point2<f64>, Point2<f64>)> = pts_in_view
            .iter()
            .filter(|(_, px)| in_box(&boxes[ci], px))
            .copied()
            .collect();
        {
            let scan = scan_low;
            let low_pts: Vec<Point2<f64>> = scan
                .points
                .iter()
                .filter(|p| p.segment == segment)
                .map(|p| p.p)
                .collect();
            let Some(footprint) = fit_footprint(&low_pts, &Point2::origin(), range_noise_m) else {
                continue;
            };
            let low_cols = HitColumns::new(&inside);
            // The columns between the outermost hits: beyond them a column may miss the
            // object and climb to whatever stands behind it.
            let (u_lo, u_hi) = (
                low_cols.rows.first().map_or(0.0, |r| r.0),
                low_cols.rows.last().map_or(0.0, |r| r.0),
            );
            let low_world: Vec<Point3<f64>> = low_pts
                .iter()
                .map(|p| world_from_lidar[low] * Point3::new(p.x, p.y, 0.0))
                .collect();
            let mut lidar_hits = vec![(rig.lidars[low].name.clone(), inside.len())];
            // A higher LiDAR's segment over the same columns, lying over the lower one's hits
            // (an object below its plane lets it see the wall behind, whose hits can project
            // inside the contour).
            let mut high: Option<(usize, HitColumns)> = None;
            for l in low + 1..rig.lidars.len() {
                let best = in_view[l]
                    .iter()
                    .map(|pts| {
                        pts.iter()
                            .filter(|(_, px)| {
                                px.x >= u_lo && px.x <= u_hi && in_box(&boxes[ci], px)
                            })
                            .copied()
                            .collect::<Vec<_>>()
                    })
                    .filter(|pts| pts.len() >= 2)
                    .max_by_key(|pts| pts.len());
                let Some(pts) = best else { continue };
                let mut d: Vec<f64> = pts
                    .iter()
                    .map(|(p, _)| {
                        let q = world_from_lidar[l] * Point3::new(p.x, p.y, 0.0);
                        low_world
                            .iter()
                            .map(|r| ((q.x - r.x).powi(2) + (q.y - r.y).powi(2)).sqrt())
                            .fold(f64::INFINITY, f64::min)
                    })
                    .collect();
                d.sort_by(f64::total_cmp);
                if d[d.len() / 2] <= config.max_plane_offset_m {
                    lidar_hits.push((rig.lidars[l].name.clone(), pts.len()));
                    high = Some((l, HitColumns::new(&pts)));
                    break;
                }
            }
            let wl = &world_from_lidar[low];
            let to_world = |p: &Point2<f64>| {
                let q = wl * Point3::new(p.x, p.y, 0.0);
                [q.x, q.y]
            };
            let round_axis = match footprint {
                Footprint::Round { centre, .. } => Some(centre),
                _ => None,
            };
            let h1 = rig.lidars[low].height_m;
            // Per column of the object: its top, and heights both ways.
            let mut pf_heights = Vec::new();
            let mut ray_heights = Vec::new();
            let mut pf_factors = Vec::new();
            let mut cut_at_top = false;
            let mut tops = Vec::new();
            let box_top = boxes[ci][1];
            // An outline that reaches the image's top edge: the object may rise out of view,
            // and whatever edge lies below the border is not its top.
            let box_raw_top = contours[ci]
                .polygon
                .iter()
                .map(|p| p[1] as f64)
                .fold(f64::INFINITY, f64::min);
            if box_raw_top < config.top_margin_px {
                cut_at_top = true;
            }
            for u in u_lo.ceil() as i32..=u_hi.floor() as i32 {
                let uf = u as f64;
                let (Some(v1), Some(pos)) = (low_cols.row(uf), low_cols.position(uf)) else {
                    continue;
                };
                let (top, bottom) = vertical_extent(rig, edges, uf, v1, box_top);
                if rig.raw_from_geometry(&Point2::new(uf, top)).y < config.top_margin_px {
                    cut_at_top = true;
                }
                if top < box_top - config.inside_tolerance_px {
                    // Climbed out of the contour: a gap in the outline.
                    continue;
                }
                tops.push((uf, top, bottom, v1, pos));
                if let Some((hl, hc)) = &high
                    && let Some(v2) = hc.row(uf)
                    && v1 - v2 > 2.0
                {
                    let k = (rig.lidars[*hl].height_m - h1) / (v1 - v2);
                    pf_factors.push(k);
                    pf_heights.push((uf, h1 + (v1 - top) * k));
                }
                let axis = round_axis.unwrap_or(pos);
                if let Some((o, d)) = rig.ray_in_lidar(low, &Point2::new(uf, top))
                    && let Some(z) = ray_height_at(&o, &d, &axis, h1)
                {
                    ray_heights.push((uf, z));
                }
            }
            if tops.is_empty() {
                continue;
            }
            // A round object peaks over its axis; see object_top for the columns it leaves out.
            let axis_u = round_axis
                .and_then(|c| rig.lidars[low].project(&c))
                .map(|px| (px.x, (0.25 * (u_hi - u_lo)).max(3.0)));
            let step = edges.map_or(1, |e| e.scale.0.round().max(1.0) as usize);
            let (top_pf, top_ray) = (
                object_top(&pf_heights, axis_u, step),
                object_top(&ray_heights, axis_u, step),
            );
            // Cut by the image's top edge: what is seen is a lower bound, not a height (it
            // still bounds the virtual points).
            let (height_m, height_ray_m) = if cut_at_top {
                (None, None)
            } else {
                (top_pf, top_ray)
            };
            // The proportion factor of the object: median over the columns both LiDARs hit.
            pf_factors.sort_by(f64::total_cmp);
            let k_median = pf_factors.get(pf_factors.len() / 2).copied();

            // Virtual points: each pixel of the object's columns, from its top to the contour's
            // bottom, at the column's LiDAR position and its row's height (rays where the
            // extrinsic is known, else the proportion factor).
            let mut virtual_points = Vec::new();
            let mut rgb_sum = [0u64; 3];
            // Nothing above the object's top (columns where the outline had a gap).
            let z_max = top_ray.or(top_pf).map_or(f64::INFINITY, |h| h + 0.02);
            let step = config.virtual_step_px.max(1);
            for &(uf, top, bottom, v1, pos) in tops.iter().step_by(step) {
                let mut v = top;
                while v <= bottom {
                    let px = Point2::new(uf, v);
                    let z = match rig.ray_in_lidar(low, &px) {
                        Some((o, d)) => ray_height_at(&o, &d, &pos, h1),
                        None => k_median.map(|k| h1 + (v1 - v) * k),
                    };
                    v += step as f64;
                    let Some(z) = z.filter(|z| *z >= 0.0 && *z <= z_max) else {
                        continue;
                    };
                    let Some(c) = colour_at(&px) else { continue };
                    for (s, c) in rgb_sum.iter_mut().zip(c) {
                        *s += c as u64;
                    }
                    let q = wl * Point3::new(pos.x, pos.y, 0.0);
                    virtual_points.push(MapPoint {
                        // Heights are above the floor: the scan plane is at its measured height.
                        xyz: [q.x, q.y, z],
                        rgb: c,
                        source: PointSource::Virtual,
                    });
                }
            }
            let n = virtual_points.len().max(1) as u64;
            let normal_l = footprint.normal();
            let normal_w = wl.rotation * Vector3::new(normal_l.x, normal_l.y, 0.0);
            result.objects.push(FrameObject {
                observation: ObjectObservation {
                    frame,
                    stamp_s,
                    position_m: to_world(&footprint.centre()),
                    yaw_rad: normal_w.y.atan2(normal_w.x),
                    width_m: footprint.width(),
                    height_m,
                    height_ray_m,
                    lidar_hits,
                    rgb: rgb_sum.map(|s| (s / n) as u8),
                },
                footprint,
                virtual_points,
                contour: ci,
            });
        }
    }
    result.contours_unplaced = contour_used.iter().filter(|u| !**u).count();
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The default rig, exactly calibrated, looking at a flat face 0.4 m wide and `height` tall
    /// standing 2 m ahead of the base, square to it, with a wall 4 m ahead behind it.
    fn face_scene(height: f64) -> (MapRig, Vec<DetectedObject>, Vec<Option<PlacedScan>>) {
        let rig = crate::sim::drive::exactly_calibrated_rig(&crate::rig::default_rig());
        let map_rig = MapRig::from_rig(&rig, "default").unwrap();
        let cam = rig.cameras[0].model().unwrap();
        let camera_from_base = rig.cameras[0].base_from_camera().inverse();
        // The face's outline, densely sampled, in raw pixels.
        let mut outline = Vec::new();
        let corners = [(-0.2, 0.0), (0.2, 0.0), (0.2, height), (-0.2, height)];
        for k in 0..4 {
            let (a, b) = (corners[k], corners[(k + 1) % 4]);
            for i in 0..100 {
                let w = i as f64 / 100.0;
                let p = Point3::new(2.0, a.0 + w * (b.0 - a.0), a.1 + w * (b.1 - a.1));
                let uv = cam.project(&(camera_from_base * p)).unwrap();
                outline.push([uv.x as f32, uv.y as f32]);
            }
        }
        let contour = DetectedObject {
            polygon: outline,
            area_px: 0.0,
            bbox: [0.0; 4],
            closed: true,
        };
        // Each LiDAR: rays every 0.01 rad hitting the face (within its width) or the wall.
        let scans = map_rig
            .lidars
            .iter()
            .map(|l| {
                let base_from_lidar = l.base_from_lidar;
                let lidar_from_base = base_from_lidar.inverse();
                let mut points = Vec::new();
                for ray in 0..300 {
                    let a = -1.5 + 0.01 * ray as f64;
                    let o = base_from_lidar * Point3::origin();
                    let dir = base_from_lidar.rotation * Vector3::new(a.cos(), a.sin(), 0.0);
                    let to_face = (2.0 - o.x) / dir.x;
                    let at_face = o + dir * to_face;
                    let on_face = at_face.y.abs() <= 0.2 && l.height_m < height;
                    let hit = if on_face {
                        at_face
                    } else {
                        o + dir * ((4.0 - o.x) / dir.x)
                    };
                    let q = lidar_from_base * hit;
                    let p = Point2::new(q.x, q.y);
                    points.push(PlacedPoint {
                        ray,
                        p,
                        pixel: l.project(&p),
                        segment: 0,
                    });
                }
                let segments = segment(&mut points, 300);
                Some(PlacedScan {
                    points,
                    segments,
                    rays: 300,
                    rays_without_pose: 0,
                })
            })
            .collect();
        (map_rig, vec![contour], scans)
    }

    #[test]
    fn heights_both_ways_and_virtual_points_of_a_flat_face() {
        for height in [0.8, 0.3] {
            let (rig, contours, scans) = face_scene(height);
            let image = RgbImage::from_pixel(rig.width, rig.height, image::Rgb([90, 90, 90]));
            let r = process_frame(
                &rig,
                &FrameConfig::default(),
                0,
                0.0,
                &image,
                &contours,
                None,
                &scans,
                &Pose3::identity(),
                0.003,
            );
            assert_eq!(r.objects.len(), 1, "one object, the wall is not one");
            let o = &r.objects[0];
            // Hand computed: the face is square to a level camera, so rows are linear in
            // height along each column and the proportion factor extrapolates exactly; the
            // only error is where the outline's top row falls between pixels.
            match height {
                0.8 => {
                    let pf = o
                        .observation
                        .height_m
                        .expect("both LiDARs hit a 0.8 m face");
                    assert!((pf - 0.8).abs() < 0.01, "proportion factor {pf}");
                    assert_eq!(o.observation.lidar_hits.len(), 2);
                }
                _ => assert!(
                    o.observation.height_m.is_none(),
                    "below the upper plane, one LiDAR only: no proportion factor"
                ),
            }
            let ray = o.observation.height_ray_m.expect("the rig has extrinsics");
            assert!(
                (ray - height).abs() < 0.005,
                "ray height {ray} for {height}"
            );
            // The footprint: a face 2 m ahead, 0.4 m wide, facing the robot.
            let [x, y] = o.observation.position_m;
            assert!((x - 2.0).abs() < 1e-6 && y.abs() < 0.01, "{x} {y}");
            assert!(
                (o.observation.width_m - 0.4).abs() < 0.03,
                "width {} ({:?})",
                o.observation.width_m,
                o.footprint
            );
            // Virtual points lie on the face.
            assert!(o.virtual_points.len() > 100);
            for p in &o.virtual_points {
                assert!((p.xyz[0] - 2.0).abs() < 1e-6, "{:?}", p.xyz);
                assert!(p.xyz[1].abs() <= 0.21 && p.xyz[2] >= 0.0 && p.xyz[2] <= height + 0.02);
            }
            let top = o
                .virtual_points
                .iter()
                .map(|p| p.xyz[2])
                .fold(0.0, f64::max);
            assert!(top > height - 0.02, "the points fill the face up to {top}");
        }
    }

    #[test]
    fn ray_height_meets_the_vertical_line() {
        // A camera 0.15 m above the scan plane looking along x; a ray rising 0.1 per metre
        // reaches a line 2 m away at 0.15 + 0.2 above the plane.
        let o = Point3::new(0.0, 0.0, 0.15);
        let d = Vector3::new(1.0, 0.0, 0.1);
        let h = ray_height_at(&o, &d, &Point2::new(2.0, 0.0), 0.12).unwrap();
        assert!((h - (0.12 + 0.15 + 0.2)).abs() < 1e-12);
        assert!(ray_height_at(&o, &d, &Point2::new(-2.0, 0.0), 0.12).is_none());
    }

    #[test]
    fn object_top_keeps_a_pointed_top_and_drops_a_column_that_climbed() {
        let cols = |h: &[f64]| {
            h.iter()
                .enumerate()
                .map(|(i, h)| (i as f64, *h))
                .collect::<Vec<_>>()
        };
        // A flat top with one column through a gap to the wall behind.
        let flat = cols(&[0.34, 0.35, 0.35, 2.2, 0.35, 0.34]);
        assert_eq!(object_top(&flat, None, 1), Some(0.35));
        // And a run of them.
        let run = cols(&[0.34, 0.35, 2.1, 2.1, 2.1, 0.35, 0.34, 0.35]);
        assert_eq!(object_top(&run, None, 1), Some(0.35));
        // A cone's profile: the tip rises from its neighbours by their slope only.
        let cone = cols(&[0.15, 0.22, 0.3, 0.37, 0.44, 0.36, 0.29]);
        assert_eq!(object_top(&cone, None, 1), Some(0.44));
        // Within the axis window only, and one column per edge-map pixel.
        assert_eq!(object_top(&cone, Some((4.0, 1.0)), 1), Some(0.44));
        let rising = cols(&[0.3, 0.3, 0.4, 0.4, 0.5, 0.5]);
        assert_eq!(object_top(&rising, None, 2), Some(0.5));
        assert_eq!(object_top(&[], None, 1), None);
    }
}
