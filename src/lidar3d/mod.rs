//! 3D LiDARs: the models the stack knows, and the spherical projection of a point cloud to an
//! intensity image (and back, from any sub-pixel position to a ray).
//!
//! LiDAR frame: x forward, y left, z up (design.md section 2). Azimuth is the angle from +x
//! towards +y (counter-clockwise seen from above), elevation the angle above the x-y plane.
//! In the image, u grows to the right (azimuth decreasing: the scene as seen from behind the
//! sensor) and v grows downwards (elevation decreasing), so the intensity image looks like a
//! camera image of the same scene and a checkerboard keeps its handedness.
//!
//! Not for: plane fitting or calibration (see [`crate::calib::checkerboard`]), file formats
//! (see [`crate::pointcloud`]).

pub mod board;
pub mod panel;

use image::{ImageBuffer, Luma};
use nalgebra::{Point2, Unit, Vector3};
use serde::{Deserialize, Serialize};

use crate::pointcloud::PointCloud;

/// A 3D LiDAR model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Lidar3dModel {
    /// Livox Avia: 70.4 x 77.2 degree non-repetitive rosette, 240 000 points per second.
    Avia,
    /// A 32-beam spinning LiDAR: 360 degrees, -25 to +15 degrees in elevation, 10 Hz.
    #[value(name = "spinning-32")]
    #[serde(rename = "spinning-32")]
    Spinning32,
    /// A 128-beam spinning LiDAR, same field of view.
    #[value(name = "spinning-128")]
    #[serde(rename = "spinning-128")]
    Spinning128,
    /// Velodyne VLP-16 (Puck): 16 beams 2 degrees apart over -15..+15 degrees, 10 Hz.
    #[value(name = "vlp-16")]
    #[serde(rename = "vlp-16")]
    Vlp16,
    /// Velodyne VLP-32C (Ultra Puck): 32 beams over -25..+15 degrees, dense near the horizon.
    #[value(name = "vlp-32c")]
    #[serde(rename = "vlp-32c")]
    Vlp32c,
    /// Ouster OS1-64 (uniform beam spacing): 64 beams over -22.5..+22.5 degrees, 1024
    /// columns at 10 Hz.
    #[value(name = "os1-64")]
    #[serde(rename = "os1-64")]
    Os1_64,
}

/// How a spinning LiDAR fires: its beams' elevations in firing order and their firing times.
///
/// Figures from the vendors' manuals: the VLP-16 fires its 16 lasers one every 2.304 us, then
/// recharges, a 55.296 us cycle (0.2 degrees at 600 rpm); the VLP-32C fires its 32 in pairs,
/// 16 firings 2.304 us apart in the same 55.296 us cycle; an OS1-64 fires all 64 beams of a
/// column at once, 1024 columns per revolution at 10 Hz (97.66 us, 0.35 degrees).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FiringPattern {
    /// Elevation of each laser (degrees), in the order of its laser id.
    pub elevations_deg: &'static [f64],
    /// Lasers fired together, in laser-id order, and the time between two firings within a
    /// cycle (seconds): laser `l` fires `(l / lasers_per_firing) * firing_interval_s` into
    /// its cycle.
    pub lasers_per_firing: usize,
    pub firing_interval_s: f64,
    /// One firing cycle (one azimuth column), seconds.
    pub cycle_s: f64,
    /// Revolutions per second.
    pub rate_hz: f64,
    /// Range noise, one sigma, metres.
    pub range_sigma_m: f64,
    /// Nearest return, metres.
    pub min_range_m: f64,
    /// Ring 0 is the top beam (ouster-ros) rather than the bottom one (velodyne_pointcloud).
    pub rings_from_top: bool,
}

impl FiringPattern {
    /// When laser `laser` fires within its cycle, seconds.
    pub fn firing_offset_s(&self, laser: usize) -> f64 {
        (laser / self.lasers_per_firing.max(1)) as f64 * self.firing_interval_s
    }

    /// Columns (firing cycles) per revolution.
    pub fn columns(&self) -> usize {
        (1.0 / (self.rate_hz * self.cycle_s)).round() as usize
    }

    /// Azimuth between two columns, radians.
    pub fn azimuth_step(&self) -> f64 {
        std::f64::consts::TAU / self.columns() as f64
    }

    /// Each laser's ring number as the drivers publish it: velodyne_pointcloud numbers rings
    /// by elevation from the lowest (ring 0), ouster-ros by beam from the top.
    pub fn rings(&self) -> Vec<u16> {
        let mut order: Vec<usize> = (0..self.elevations_deg.len()).collect();
        order.sort_by(|&a, &b| self.elevations_deg[a].total_cmp(&self.elevations_deg[b]));
        if self.rings_from_top {
            order.reverse();
        }
        let mut ring = vec![0u16; order.len()];
        for (r, &laser) in order.iter().enumerate() {
            ring[laser] = r as u16;
        }
        ring
    }
}

/// VLP-16 elevations by laser id (VLP-16 user manual, table 9-1).
const VLP16_ELEVATIONS: [f64; 16] = [
    -15.0, 1.0, -13.0, 3.0, -11.0, 5.0, -9.0, 7.0, -7.0, 9.0, -5.0, 11.0, -3.0, 13.0, -1.0, 15.0,
];

/// VLP-32C elevations by laser id (VLP-32C user manual, table 9-2).
const VLP32C_ELEVATIONS: [f64; 32] = [
    -25.0, -1.0, -1.667, -15.639, -11.31, 0.0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148,
    -5.333, 1.333, 0.667, -4.0, -4.667, 1.667, 1.0, -3.667, -3.333, 3.333, 2.333, -2.667, -3.0,
    7.0, 4.667, -2.333, -2.0, 15.0, 10.333, -1.333,
];

/// OS1-64 (uniform beam spacing) elevations, top beam first, as ouster's beam_intrinsics.
const OS1_64_ELEVATIONS: [f64; 64] = {
    let mut e = [0.0; 64];
    let mut k = 0;
    while k < 64 {
        e[k] = 22.5 - 45.0 * k as f64 / 63.0;
        k += 1;
    }
    e
};

/// Evenly spread beams of the generic spinning models.
const SPINNING32_ELEVATIONS: [f64; 32] = even_elevations::<32>();
const SPINNING128_ELEVATIONS: [f64; 128] = even_elevations::<128>();

const fn even_elevations<const N: usize>() -> [f64; N] {
    let mut e = [0.0; N];
    let mut k = 0;
    while k < N {
        e[k] = -25.0 + 40.0 * k as f64 / (N - 1) as f64;
        k += 1;
    }
    e
}

impl Lidar3dModel {
    pub fn name(self) -> &'static str {
        match self {
            Lidar3dModel::Avia => "avia",
            Lidar3dModel::Spinning32 => "spinning-32",
            Lidar3dModel::Spinning128 => "spinning-128",
            Lidar3dModel::Vlp16 => "vlp-16",
            Lidar3dModel::Vlp32c => "vlp-32c",
            Lidar3dModel::Os1_64 => "os1-64",
        }
    }

    /// How a spinning model fires; `None` for the Avia's rosette.
    pub fn firing(self) -> Option<FiringPattern> {
        let velodyne = |elevations_deg: &'static [f64], lasers_per_firing: usize| {
            FiringPattern {
                elevations_deg,
                lasers_per_firing,
                firing_interval_s: 2.304e-6,
                cycle_s: 55.296e-6,
                rate_hz: 10.0,
                // VLP datasheets: +-3 cm typical accuracy.
                range_sigma_m: 0.015,
                min_range_m: 0.5,
                rings_from_top: false,
            }
        };
        Some(match self {
            Lidar3dModel::Avia => return None,
            Lidar3dModel::Spinning32 | Lidar3dModel::Spinning128 => FiringPattern {
                elevations_deg: if self == Lidar3dModel::Spinning32 {
                    &SPINNING32_ELEVATIONS
                } else {
                    &SPINNING128_ELEVATIONS
                },
                // All beams of a column at once, 1800 columns per revolution.
                lasers_per_firing: usize::MAX,
                firing_interval_s: 0.0,
                cycle_s: 0.1 / 1800.0,
                rate_hz: 10.0,
                range_sigma_m: 0.015,
                min_range_m: 0.5,
                rings_from_top: false,
            },
            Lidar3dModel::Vlp16 => velodyne(&VLP16_ELEVATIONS, 1),
            Lidar3dModel::Vlp32c => velodyne(&VLP32C_ELEVATIONS, 2),
            Lidar3dModel::Os1_64 => FiringPattern {
                elevations_deg: &OS1_64_ELEVATIONS,
                lasers_per_firing: usize::MAX,
                firing_interval_s: 0.0,
                cycle_s: 0.1 / 1024.0,
                rate_hz: 10.0,
                // OS1 datasheet: +-3 cm (1-20 m), about 1.5 cm one sigma.
                range_sigma_m: 0.015,
                min_range_m: 0.3,
                rings_from_top: true,
            },
        })
    }

    /// Whether the model's rings are too far apart to resolve a calibration board's squares
    /// at the usual 2.5-7 m (2 degrees and more between beams at the board): its board pose
    /// then comes from the panel's outline (see [`crate::lidar3d::panel`]).
    pub fn sparse_rings(self) -> bool {
        matches!(self, Lidar3dModel::Vlp16)
    }

    /// The model's field in elevation, degrees (lowest, highest).
    pub fn elevation_range_deg(self) -> (f64, f64) {
        match self.firing() {
            None => (-38.6, 38.6),
            Some(f) => f
                .elevations_deg
                .iter()
                .fold((f64::MAX, f64::MIN), |(lo, hi), &e| (lo.min(e), hi.max(e))),
        }
    }

    /// The default projection window: the whole field of view for the Avia; for spinning
    /// LiDARs the front 90 degrees (a 360-degree image at 600 px wide would give the board a
    /// few pixels), at the same 600x600 size, over the model's elevations.
    pub fn default_projection(self) -> SphericalProjection {
        match self {
            Lidar3dModel::Avia => SphericalProjection::new(600, 600, 35.2, 38.6, 0.0),
            _ => {
                let (lo, hi) = self.elevation_range_deg();
                SphericalProjection::new(600, 600, 45.0, 0.5 * (hi - lo), 0.5 * (hi + lo))
            }
        }
    }
}

/// A spherical (equirectangular) projection window: azimuth and elevation map linearly to u
/// and v. Pixel centres are at integer coordinates, as for the camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SphericalProjection {
    pub width: u32,
    pub height: u32,
    /// Azimuth at u = -0.5 (the left edge), radians.
    pub az_left: f64,
    /// Elevation at v = -0.5 (the top edge), radians.
    pub el_top: f64,
    /// Radians per pixel in azimuth and in elevation.
    pub az_step: f64,
    pub el_step: f64,
}

impl SphericalProjection {
    /// A window `half_az_deg` either side of +x and `half_el_deg` either side of
    /// `el_centre_deg`.
    pub fn new(
        width: u32,
        height: u32,
        half_az_deg: f64,
        half_el_deg: f64,
        el_centre_deg: f64,
    ) -> Self {
        let (ha, he, ec) = (
            half_az_deg.to_radians(),
            half_el_deg.to_radians(),
            el_centre_deg.to_radians(),
        );
        SphericalProjection {
            width,
            height,
            az_left: ha,
            el_top: ec + he,
            az_step: 2.0 * ha / width as f64,
            el_step: 2.0 * he / height as f64,
        }
    }

    /// Sub-pixel position of a direction (need not be unit), or `None` outside the window or
    /// for a zero vector.
    pub fn pixel_of(&self, dir: &Vector3<f64>) -> Option<Point2<f64>> {
        let horizontal = dir.x.hypot(dir.y);
        if horizontal == 0.0 && dir.z == 0.0 {
            return None;
        }
        let az = dir.y.atan2(dir.x);
        let el = dir.z.atan2(horizontal);
        let u = (self.az_left - az) / self.az_step - 0.5;
        let v = (self.el_top - el) / self.el_step - 0.5;
        (u >= -0.5 && v >= -0.5 && u < self.width as f64 - 0.5 && v < self.height as f64 - 0.5)
            .then(|| Point2::new(u, v))
    }

    /// The unit ray through a sub-pixel position (the exact inverse of [`Self::pixel_of`]).
    pub fn ray_of(&self, uv: &Point2<f64>) -> Unit<Vector3<f64>> {
        let az = self.az_left - (uv.x + 0.5) * self.az_step;
        let el = self.el_top - (uv.y + 0.5) * self.el_step;
        Unit::new_unchecked(Vector3::new(
            el.cos() * az.cos(),
            el.cos() * az.sin(),
            el.sin(),
        ))
    }
}

/// A LiDAR intensity image and what went into it.
#[derive(Debug, Clone)]
pub struct IntensityImage {
    /// Contrast-normalised intensity in [0, 1], holes filled.
    pub image: ImageBuffer<Luma<f32>, Vec<f32>>,
    /// Points that landed in each pixel before filling (row-major).
    pub hits: Vec<u16>,
    /// Share of pixels that received no point and were filled.
    pub filled_share: f64,
    pub projection: SphericalProjection,
}

/// Projects a cloud's intensities into `projection`: each pixel takes the mean intensity of
/// its points; the 1st and 99th percentiles of those means map to 0 and 1 (robust to a few
/// retro-reflectors); holes take the mean of their filled neighbours, growing inwards.
pub fn intensity_image(cloud: &PointCloud, projection: &SphericalProjection) -> IntensityImage {
    let (w, h) = (projection.width as usize, projection.height as usize);
    let mut sum = vec![0.0f64; w * h];
    let mut hits = vec![0u16; w * h];
    let intensity = cloud.intensity.as_deref();
    for (k, p) in cloud.points.iter().enumerate() {
        if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            continue;
        }
        let Some(uv) = projection.pixel_of(&p.coords) else {
            continue;
        };
        let (u, v) = (uv.x.round() as usize, uv.y.round() as usize);
        if u >= w || v >= h {
            continue;
        }
        let i = v * w + u;
        sum[i] += intensity.map_or(1.0, |s| s[k] as f64);
        hits[i] = hits[i].saturating_add(1);
    }
    let mut means: Vec<f64> = (0..w * h)
        .filter(|&i| hits[i] > 0)
        .map(|i| sum[i] / hits[i] as f64)
        .collect();
    let (lo, hi) = if means.is_empty() {
        (0.0, 1.0)
    } else {
        means.sort_by(f64::total_cmp);
        let at = |q: f64| means[((means.len() - 1) as f64 * q).round() as usize];
        let (lo, hi) = (at(0.01), at(0.99));
        if hi > lo { (lo, hi) } else { (lo, lo + 1.0) }
    };
    let mut value: Vec<f32> = (0..w * h)
        .map(|i| {
            if hits[i] > 0 {
                (((sum[i] / hits[i] as f64) - lo) / (hi - lo)).clamp(0.0, 1.0) as f32
            } else {
                f32::NAN
            }
        })
        .collect();
    let holes = hits.iter().filter(|&&n| n == 0).count();
    fill_holes(&mut value, w, h);
    IntensityImage {
        image: ImageBuffer::from_raw(w as u32, h as u32, value).expect("w * h values"),
        hits,
        filled_share: holes as f64 / (w * h).max(1) as f64,
        projection: *projection,
    }
}

/// Fills NaN pixels by repeated passes, each giving a hole the mean of its 8 known
/// neighbours; what stays unknown after 8 passes (large empty regions: sky, out of range)
/// takes the mean of all known pixels.
fn fill_holes(value: &mut [f32], w: usize, h: usize) {
    for _ in 0..8 {
        let before = value.to_vec();
        let mut changed = false;
        for y in 0..h {
            for x in 0..w {
                if !before[y * w + x].is_nan() {
                    continue;
                }
                let (mut s, mut n) = (0.0f32, 0u32);
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        if xx < 0 || yy < 0 || xx >= w as i64 || yy >= h as i64 {
                            continue;
                        }
                        let q = before[yy as usize * w + xx as usize];
                        if !q.is_nan() {
                            s += q;
                            n += 1;
                        }
                    }
                }
                if n > 0 {
                    value[y * w + x] = s / n as f32;
                    changed = true;
                }
            }
        }
        if !changed {
            break;
        }
    }
    let known: Vec<f32> = value.iter().copied().filter(|v| !v.is_nan()).collect();
    let mean = if known.is_empty() {
        0.0
    } else {
        known.iter().sum::<f32>() / known.len() as f32
    };
    for v in value.iter_mut().filter(|v| v.is_nan()) {
        *v = mean;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn projection_and_its_inverse_agree_at_sub_pixel_positions() {
        for model in [Lidar3dModel::Avia, Lidar3dModel::Spinning32] {
            let proj = model.default_projection();
            for &(u, v) in &[(0.0, 0.0), (299.5, 299.5), (123.37, 456.81), (599.4, 12.2)] {
                let uv = Point2::new(u, v);
                let ray = proj.ray_of(&uv);
                assert!((ray.norm() - 1.0).abs() < 1e-12);
                let back = proj.pixel_of(&(ray.into_inner() * 3.7)).unwrap();
                assert!((back - uv).norm() < 1e-9, "{uv} -> {back}");
            }
        }
    }

    #[test]
    fn projection_orientation_matches_a_forward_camera() {
        let proj = Lidar3dModel::Avia.default_projection();
        // Straight ahead is the image centre.
        let c = proj.pixel_of(&Vector3::x()).unwrap();
        assert!((c.x - 299.5).abs() < 1e-9 && (c.y - 299.5).abs() < 1e-9);
        // Left of the sensor (+y) is left in the image, up (+z) is up.
        let left = proj.pixel_of(&Vector3::new(1.0, 0.2, 0.0)).unwrap();
        let up = proj.pixel_of(&Vector3::new(1.0, 0.0, 0.2)).unwrap();
        assert!(left.x < c.x && (left.y - c.y).abs() < 1e-9);
        assert!(up.y < c.y && (up.x - c.x).abs() < 1e-9);
        // 10 degrees left is 10 / (70.4 / 600) pixels from the centre.
        let a = 10f64.to_radians();
        let p = proj.pixel_of(&Vector3::new(a.cos(), a.sin(), 0.0)).unwrap();
        assert!((c.x - p.x - 10.0 / (70.4 / 600.0)).abs() < 1e-9);
        // Behind the sensor is outside the window.
        assert!(proj.pixel_of(&-Vector3::x()).is_none());
        assert!(proj.pixel_of(&Vector3::zeros()).is_none());
    }

    #[test]
    fn intensity_image_normalises_and_fills() {
        let proj = SphericalProjection::new(20, 10, 10.0, 5.0, 0.0);
        let mut cloud = PointCloud::default();
        let mut intensity = Vec::new();
        // Left half bright (100), right half dark (10), every other column empty.
        for v in 0..10 {
            for u in (0..20).step_by(2) {
                let ray = proj.ray_of(&Point2::new(u as f64, v as f64));
                cloud.points.push(Point3::from(ray.into_inner() * 2.0));
                intensity.push(if u < 10 { 100.0 } else { 10.0 });
            }
        }
        cloud.intensity = Some(intensity);
        let img = intensity_image(&cloud, &proj);
        assert!((img.filled_share - 0.5).abs() < 1e-12);
        assert_eq!(img.image.get_pixel(0, 0)[0], 1.0);
        assert_eq!(img.image.get_pixel(18, 9)[0], 0.0);
        // A hole between two bright columns is bright; one on the boundary is a mix.
        assert_eq!(img.image.get_pixel(5, 4)[0], 1.0);
        let mixed = img.image.get_pixel(9, 4)[0];
        assert!(mixed > 0.0 && mixed < 1.0);
        assert!(img.image.pixels().all(|p| p[0].is_finite()));
    }
}
