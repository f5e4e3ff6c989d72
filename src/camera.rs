//! Camera lens models: a pinhole with OpenCV / ROS distortion (`plumb_bob`: k1 k2 p1 p2 k3;
//! `rational_polynomial`: k1 k2 p1 p2 k3 k4 k5 k6) or the equidistant fisheye model
//! (`equidistant`: Kannala-Brandt k1 k2 k3 k4, as OpenCV's fisheye module and ROS name it).
//!
//! Frames and pixel convention as in [`crate::geometry`]: OpenCV camera frame, pixel centres at
//! integer coordinates. "Ideal" pixels are those of the same K without distortion (a pinhole):
//! homographies of planes are exact there. An equidistant camera sees rays at 90 degrees and
//! beyond, which have no ideal pixel: work on rays ([`PinholeCamera::ray`],
//! [`PinholeCamera::pixel_from_ray`]) where the whole field of view matters.
//!
//! Not for: calibrating intrinsics ([`crate::calib::intrinsics`]), or anything about where the
//! camera is.

use nalgebra::{Matrix3, Point2, Point3, Unit, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// How the lens bends rays: the ROS `distortion_model` names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LensModel {
    /// Pinhole, Brown-Conrady radial k1 k2 k3 and tangential p1 p2 (OpenCV's default).
    #[default]
    PlumbBob,
    /// Pinhole, rational radial (1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 + k5 r4 + k6 r6) and
    /// tangential p1 p2 (OpenCV's `CALIB_RATIONAL_MODEL`).
    RationalPolynomial,
    /// Equidistant fisheye: the angle theta from the axis maps to the image radius
    /// theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8) (OpenCV `cv::fisheye`,
    /// Kalibr `pinhole-equi`). ROS 1 drivers also write it as `fisheye`.
    #[serde(alias = "fisheye")]
    Equidistant,
}

impl LensModel {
    /// The ROS `distortion_model` string.
    pub fn ros_name(self) -> &'static str {
        match self {
            LensModel::PlumbBob => "plumb_bob",
            LensModel::RationalPolynomial => "rational_polynomial",
            LensModel::Equidistant => "equidistant",
        }
    }

    /// The model of a ROS `distortion_model` string (`fisheye` is equidistant).
    pub fn from_ros_name(name: &str) -> Option<LensModel> {
        match name {
            "plumb_bob" => Some(LensModel::PlumbBob),
            "rational_polynomial" => Some(LensModel::RationalPolynomial),
            "equidistant" | "fisheye" => Some(LensModel::Equidistant),
            _ => None,
        }
    }

    /// How many coefficients the model has (the length of ROS's `D`).
    pub fn coefficient_count(self) -> usize {
        match self {
            LensModel::PlumbBob => 5,
            LensModel::RationalPolynomial => 8,
            LensModel::Equidistant => 4,
        }
    }

    /// The coefficients' names, in ROS order.
    pub fn coefficient_names(self) -> &'static [&'static str] {
        match self {
            LensModel::PlumbBob => &["k1", "k2", "p1", "p2", "k3"],
            LensModel::RationalPolynomial => &["k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"],
            LensModel::Equidistant => &["k1", "k2", "k3", "k4"],
        }
    }
}

/// How a camera turns linear light into its 8-bit pixel values. Real cameras encode with
/// (about) the sRGB curve, so a pixel that an edge half covers is not half way between the two
/// sides' values; a detector that measures coverage must undo the curve first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ToneCurve {
    /// Values linear in light (the simulator's `--camera linear`, raw sensor data).
    #[default]
    Linear,
    /// The sRGB transfer function (IEC 61966-2-1): what cameras and JPEG files carry.
    Srgb,
}

impl ToneCurve {
    /// The name in rig files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            ToneCurve::Linear => "linear",
            ToneCurve::Srgb => "srgb",
        }
    }

    /// Linear light in [0, 1] to the encoded value in [0, 1].
    pub fn encode(self, linear: f64) -> f64 {
        match self {
            ToneCurve::Linear => linear,
            ToneCurve::Srgb => {
                let x = linear.clamp(0.0, 1.0);
                if x <= 0.003_130_8 {
                    12.92 * x
                } else {
                    1.055 * x.powf(1.0 / 2.4) - 0.055
                }
            }
        }
    }

    /// The encoded value in [0, 1] back to linear light in [0, 1].
    pub fn decode(self, value: f64) -> f64 {
        match self {
            ToneCurve::Linear => value,
            ToneCurve::Srgb => {
                let v = value.clamp(0.0, 1.0);
                if v <= 0.040_45 {
                    v / 12.92
                } else {
                    ((v + 0.055) / 1.055).powf(2.4)
                }
            }
        }
    }

    /// Each 8-bit value's linear light on the same 0-255 scale: a table, as detectors look up
    /// every pixel.
    pub fn linear_table(self) -> [f64; 256] {
        std::array::from_fn(|i| 255.0 * self.decode(i as f64 / 255.0))
    }
}

/// The most coefficients a model has.
pub const MAX_COEFFICIENTS: usize = 8;

/// Intrinsics of a camera: focal lengths, principal point, lens model and its coefficients.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "IntrinsicsFile", into = "IntrinsicsFile")]
pub struct Intrinsics {
    /// Focal lengths in pixels.
    pub fx: f64,
    pub fy: f64,
    /// Principal point in pixels.
    pub cx: f64,
    pub cy: f64,
    /// The lens model (default `plumb_bob`).
    pub model: LensModel,
    /// The model's coefficients in ROS order (`[k1, k2, p1, p2, k3]` for plumb_bob), zero
    /// beyond the model's count.
    pub distortion: [f64; MAX_COEFFICIENTS],
}

/// [`Intrinsics`] as a rig or a truth file writes them: `distortion` holds as many
/// coefficients as the model has (fewer are zero-padded: a rig with only k1 k2 reads).
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct IntrinsicsFile {
    #[serde(deserialize_with = "crate::checked::positive")]
    fx: f64,
    #[serde(deserialize_with = "crate::checked::positive")]
    fy: f64,
    #[serde(deserialize_with = "crate::checked::finite")]
    cx: f64,
    #[serde(deserialize_with = "crate::checked::finite")]
    cy: f64,
    #[serde(default, skip_serializing_if = "is_plumb_bob")]
    model: LensModel,
    #[serde(default, deserialize_with = "crate::checked::finite_array")]
    distortion: Vec<f64>,
}

fn is_plumb_bob(m: &LensModel) -> bool {
    *m == LensModel::PlumbBob
}

impl TryFrom<IntrinsicsFile> for Intrinsics {
    type Error = String;

    fn try_from(f: IntrinsicsFile) -> Result<Intrinsics, String> {
        Intrinsics::with_model(f.fx, f.fy, f.cx, f.cy, f.model, &f.distortion)
    }
}

impl From<Intrinsics> for IntrinsicsFile {
    fn from(i: Intrinsics) -> IntrinsicsFile {
        IntrinsicsFile {
            fx: i.fx,
            fy: i.fy,
            cx: i.cx,
            cy: i.cy,
            model: i.model,
            distortion: i.coefficients().to_vec(),
        }
    }
}

impl Intrinsics {
    /// A pinhole with plumb_bob distortion `[k1, k2, p1, p2, k3]`.
    pub fn plumb_bob(fx: f64, fy: f64, cx: f64, cy: f64, d: [f64; 5]) -> Intrinsics {
        let mut distortion = [0.0; MAX_COEFFICIENTS];
        distortion[..5].copy_from_slice(&d);
        Intrinsics {
            fx,
            fy,
            cx,
            cy,
            model: LensModel::PlumbBob,
            distortion,
        }
    }

    /// Intrinsics of any model; `coefficients` in ROS order, at most the model's count (fewer
    /// are zero-padded). The error says what is wrong.
    pub fn with_model(
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        model: LensModel,
        coefficients: &[f64],
    ) -> Result<Intrinsics, String> {
        if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
            return Err(format!(
                "focal lengths must be positive numbers, got fx {fx}, fy {fy}"
            ));
        }
        if !(cx.is_finite() && cy.is_finite()) {
            return Err(format!(
                "the principal point must be finite, got cx {cx}, cy {cy}"
            ));
        }
        let n = model.coefficient_count();
        if coefficients.len() > n {
            return Err(format!(
                "the {} model has {n} distortion coefficients ({}), got {}",
                model.ros_name(),
                model.coefficient_names().join(" "),
                coefficients.len()
            ));
        }
        if let Some(i) = coefficients.iter().position(|c| !c.is_finite()) {
            return Err(format!(
                "distortion coefficient {} is {}",
                model.coefficient_names()[i],
                coefficients[i]
            ));
        }
        let mut distortion = [0.0; MAX_COEFFICIENTS];
        distortion[..coefficients.len()].copy_from_slice(coefficients);
        Ok(Intrinsics {
            fx,
            fy,
            cx,
            cy,
            model,
            distortion,
        })
    }

    /// The model's coefficients, in ROS order (as many as the model has).
    pub fn coefficients(&self) -> &[f64] {
        &self.distortion[..self.model.coefficient_count()]
    }
}

/// A camera: image size plus intrinsics. (Named for the pinhole it was first; it holds every
/// [`LensModel`].)
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
}

/// The largest angle from the optical axis an equidistant camera is taken to see: just short
/// of straight back, where every direction around the axis meets.
const EQUIDISTANT_MAX_THETA: f64 = std::f64::consts::PI - 1e-6;

impl PinholeCamera {
    pub fn new(width: u32, height: u32, intrinsics: Intrinsics) -> Self {
        PinholeCamera {
            width,
            height,
            intrinsics,
        }
    }

    /// The 3x3 camera matrix K.
    pub fn k_matrix(&self) -> Matrix3<f64> {
        let i = &self.intrinsics;
        Matrix3::new(i.fx, 0.0, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0)
    }

    /// Whether pixels differ from a plain pinhole's (any coefficient, or a fisheye model).
    pub fn has_distortion(&self) -> bool {
        self.intrinsics.model == LensModel::Equidistant
            || self.intrinsics.distortion.iter().any(|c| *c != 0.0)
    }

    /// Applies the lens model to a normalised image point (x/z, y/z) of a point in front of
    /// the camera, giving the distorted normalised point ((u - cx) / fx, (v - cy) / fy).
    pub fn distort_normalized(&self, p: &Vector2<f64>) -> Vector2<f64> {
        let d = &self.intrinsics.distortion;
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        match self.intrinsics.model {
            LensModel::PlumbBob | LensModel::RationalPolynomial => {
                let [k1, k2, p1, p2, k3, k4, k5, k6] = *d;
                let mut radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
                // plumb_bob skips the division: the simulator undistorts every pixel corner of
                // a render with this, and the division cost its renders 20%.
                if self.intrinsics.model == LensModel::RationalPolynomial {
                    radial /= 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6));
                }
                Vector2::new(
                    x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                    y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
                )
            }
            LensModel::Equidistant => {
                let r = r2.sqrt();
                if r < 1e-15 {
                    return *p;
                }
                self.equidistant_theta_d(r.atan()) / r * p
            }
        }
    }

    /// Equidistant: the image radius (normalised) of a ray at `theta` from the axis.
    fn equidistant_theta_d(&self, theta: f64) -> f64 {
        let [k1, k2, k3, k4, ..] = self.intrinsics.distortion;
        let t2 = theta * theta;
        theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    }

    /// Equidistant: d theta_d / d theta.
    fn equidistant_slope(&self, theta: f64) -> f64 {
        let [k1, k2, k3, k4, ..] = self.intrinsics.distortion;
        let t2 = theta * theta;
        1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
    }

    /// Equidistant: the largest theta the model maps one-to-one (where the image radius
    /// still grows with theta), at most just short of straight back.
    pub fn equidistant_max_theta(&self) -> f64 {
        // The slope is a polynomial in theta^2 starting at 1; walk out to where it first
        // falls to zero (the coefficients of real lenses keep it positive over their field).
        let steps = 2000;
        let mut last = 0.0;
        for i in 1..=steps {
            let t = EQUIDISTANT_MAX_THETA * i as f64 / steps as f64;
            if self.equidistant_slope(t) <= 0.0 {
                return last;
            }
            last = t;
        }
        EQUIDISTANT_MAX_THETA
    }

    /// Equidistant: whether the image radius grows with theta all the way from the axis to
    /// `theta` (sampled: 32 evaluations, cheap enough for every pixel of a render).
    fn equidistant_monotonic_to(&self, theta: f64) -> bool {
        theta <= EQUIDISTANT_MAX_THETA
            && (1..=32).all(|i| self.equidistant_slope(theta * i as f64 / 32.0) > 0.0)
    }

    /// Equidistant: theta of an image radius theta_d, by Newton's method.
    fn equidistant_theta(&self, theta_d: f64) -> Option<f64> {
        let mut t = theta_d.min(EQUIDISTANT_MAX_THETA);
        for _ in 0..60 {
            let slope = self.equidistant_slope(t);
            if slope <= 0.0 {
                return None;
            }
            let step = (self.equidistant_theta_d(t) - theta_d) / slope;
            t = (t - step).clamp(0.0, EQUIDISTANT_MAX_THETA);
            if step.abs() < 1e-16 {
                break;
            }
        }
        ((self.equidistant_theta_d(t) - theta_d).abs() < 1e-12 * theta_d.max(1.0)
            && self.equidistant_monotonic_to(t))
        .then_some(t)
    }

    /// Inverts [`Self::distort_normalized`]. Returns `None` where the model does not converge
    /// (far outside the calibrated field) or, for a fisheye, for a ray at 90 degrees or more
    /// from the axis (no normalised point: use [`Self::ray`]).
    pub fn undistort_normalized(&self, distorted: &Vector2<f64>) -> Option<Vector2<f64>> {
        if !self.has_distortion() {
            return Some(*distorted);
        }
        if self.intrinsics.model == LensModel::Equidistant {
            let ray = self.ray_from_distorted(distorted)?;
            return (ray.z > 1e-12).then(|| Vector2::new(ray.x / ray.z, ray.y / ray.z));
        }
        let mut p = *distorted;
        for _ in 0..30 {
            let err = self.distort_normalized(&p) - distorted;
            if err.norm() < 1e-14 {
                return Some(p);
            }
            // Numeric Jacobian: the model is cheap and this keeps one source of truth for it.
            let h = 1e-7;
            let jx = (self.distort_normalized(&(p + Vector2::new(h, 0.0)))
                - self.distort_normalized(&p))
                / h;
            let jy = (self.distort_normalized(&(p + Vector2::new(0.0, h)))
                - self.distort_normalized(&p))
                / h;
            let j = nalgebra::Matrix2::from_columns(&[jx, jy]);
            p -= j.try_inverse()? * err;
        }
        let err = self.distort_normalized(&p) - distorted;
        (err.norm() < 1e-9).then_some(p)
    }

    /// The unit ray of a distorted normalised point, for every model.
    fn ray_from_distorted(&self, distorted: &Vector2<f64>) -> Option<Vector3<f64>> {
        if self.intrinsics.model != LensModel::Equidistant {
            let n = self.undistort_normalized(distorted)?;
            return Some(Vector3::new(n.x, n.y, 1.0).normalize());
        }
        let theta_d = distorted.norm();
        if theta_d < 1e-15 {
            return Some(Vector3::z());
        }
        let theta = self.equidistant_theta(theta_d)?;
        let s = theta.sin() / theta_d;
        Some(Vector3::new(s * distorted.x, s * distorted.y, theta.cos()))
    }

    /// The pixel a ray (a direction in the camera frame, any length) lands on; `None` for a
    /// pinhole when it points sideways or back, for a fisheye beyond its one-to-one field.
    pub fn pixel_from_ray(&self, dir: &Vector3<f64>) -> Option<Point2<f64>> {
        let i = &self.intrinsics;
        let d = match i.model {
            LensModel::PlumbBob | LensModel::RationalPolynomial => {
                if dir.z <= 1e-9 * dir.norm() {
                    return None;
                }
                self.distort_normalized(&Vector2::new(dir.x / dir.z, dir.y / dir.z))
            }
            LensModel::Equidistant => {
                let rho = dir.xy().norm();
                let theta = rho.atan2(dir.z);
                if !theta.is_finite() || !self.equidistant_monotonic_to(theta) {
                    return None;
                }
                if rho < 1e-300 {
                    Vector2::zeros()
                } else {
                    self.equidistant_theta_d(theta) / rho * dir.xy()
                }
            }
        };
        Some(Point2::new(i.fx * d.x + i.cx, i.fy * d.y + i.cy))
    }

    /// Pixel of a normalised image point, distortion applied.
    pub fn pixel_from_normalized(&self, p: &Vector2<f64>) -> Point2<f64> {
        let d = self.distort_normalized(p);
        let i = &self.intrinsics;
        Point2::new(i.fx * d.x + i.cx, i.fy * d.y + i.cy)
    }

    /// Normalised image point of a pixel, distortion removed.
    pub fn normalized_from_pixel(&self, uv: &Point2<f64>) -> Option<Vector2<f64>> {
        let i = &self.intrinsics;
        self.undistort_normalized(&Vector2::new((uv.x - i.cx) / i.fx, (uv.y - i.cy) / i.fy))
    }

    /// Projects a point in the camera frame to a pixel; `None` behind (or at) a pinhole
    /// camera, or beyond a fisheye's field.
    pub fn project(&self, p_in_camera: &Point3<f64>) -> Option<Point2<f64>> {
        if self.intrinsics.model != LensModel::Equidistant && p_in_camera.z <= 1e-9 {
            return None;
        }
        self.pixel_from_ray(&p_in_camera.coords)
    }

    /// The viewing ray of a pixel, as a unit vector in the camera frame.
    pub fn ray(&self, uv: &Point2<f64>) -> Option<Unit<Vector3<f64>>> {
        let i = &self.intrinsics;
        let d = Vector2::new((uv.x - i.cx) / i.fx, (uv.y - i.cy) / i.fy);
        Some(Unit::new_normalize(self.ray_from_distorted(&d)?))
    }

    /// The ideal (undistorted, same K) pixel of a raw pixel.
    pub fn ideal_from_pixel(&self, uv: &Point2<f64>) -> Option<Point2<f64>> {
        let n = self.normalized_from_pixel(uv)?;
        let i = &self.intrinsics;
        Some(Point2::new(i.fx * n.x + i.cx, i.fy * n.y + i.cy))
    }

    /// The raw (distorted) pixel of an ideal pixel.
    pub fn pixel_from_ideal(&self, ideal: &Point2<f64>) -> Point2<f64> {
        let i = &self.intrinsics;
        self.pixel_from_normalized(&Vector2::new(
            (ideal.x - i.cx) / i.fx,
            (ideal.y - i.cy) / i.fy,
        ))
    }

    /// Whether a pixel lies inside the image, at least `margin_px` from its border.
    pub fn contains(&self, uv: &Point2<f64>, margin_px: f64) -> bool {
        uv.x >= -0.5 + margin_px
            && uv.y >= -0.5 + margin_px
            && uv.x <= self.width as f64 - 0.5 - margin_px
            && uv.y <= self.height as f64 - 0.5 - margin_px
    }

    /// ROS `sensor_msgs/CameraInfo` YAML, as `camera_calibration_parsers` reads it.
    pub fn camera_info_yaml(&self, camera_name: &str) -> String {
        let i = &self.intrinsics;
        let d = i.coefficients();
        let list = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x:.9}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        format!(
            "image_width: {w}\nimage_height: {h}\ncamera_name: {camera_name}\n\
camera_matrix:\n  rows: 3\n  cols: 3\n  data: [{k}]\n\
distortion_model: {model}\ndistortion_coefficients:\n  rows: 1\n  cols: {n}\n  data: [{d}]\n\
rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n\
projection_matrix:\n  rows: 3\n  cols: 4\n  data: [{p}]\n",
            w = self.width,
            h = self.height,
            k = list(&[i.fx, 0.0, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0]),
            model = i.model.ros_name(),
            n = d.len(),
            d = list(d),
            p = list(&[
                i.fx, 0.0, i.cx, 0.0, 0.0, i.fy, i.cy, 0.0, 0.0, 0.0, 1.0, 0.0
            ]),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> PinholeCamera {
        PinholeCamera::new(
            640,
            480,
            Intrinsics::plumb_bob(500.0, 500.0, 320.0, 240.0, [-0.1, 0.01, 0.001, -0.002, 0.0]),
        )
    }

    #[test]
    fn projection_matches_hand_computed_values() {
        // (0.2, 0.1, 1): r^2 = 0.05, radial = 1 - 0.005 + 0.000025 = 0.995025,
        // dx = 2 p1 x y + p2 (r^2 + 2 x^2) = 0.00004 - 0.00026 = -0.00022,
        // dy = p1 (r^2 + 2 y^2) + 2 p2 x y = 0.00007 - 0.00008 = -0.00001,
        // so (xd, yd) = (0.198785, 0.0994925) and (u, v) = (419.3925, 289.74625).
        let uv = camera().project(&Point3::new(0.2, 0.1, 1.0)).unwrap();
        assert!((uv.x - 419.3925).abs() < 1e-9, "{uv}");
        assert!((uv.y - 289.74625).abs() < 1e-9, "{uv}");
        // The same point 3 m away gives the same pixel.
        let far = camera().project(&Point3::new(0.6, 0.3, 3.0)).unwrap();
        assert!((far - uv).norm() < 1e-9);
        // Undistorted: plain pinhole.
        let mut plain = camera();
        plain.intrinsics.distortion = [0.0; 8];
        let uv = plain.project(&Point3::new(0.2, 0.1, 1.0)).unwrap();
        assert!((uv - Point2::new(420.0, 290.0)).norm() < 1e-12);
        assert!(plain.project(&Point3::new(0.2, 0.1, -1.0)).is_none());
    }

    #[test]
    fn undistort_inverts_distort_over_the_image() {
        let cam = camera();
        for v in (0..480).step_by(40) {
            for u in (0..640).step_by(40) {
                let uv = Point2::new(u as f64, v as f64);
                let ray = cam.ray(&uv).unwrap();
                let back = cam.project(&Point3::from(ray.into_inner() * 2.0)).unwrap();
                assert!((back - uv).norm() < 1e-8, "{uv} -> {back}");
                let ideal = cam.ideal_from_pixel(&uv).unwrap();
                assert!((cam.pixel_from_ideal(&ideal) - uv).norm() < 1e-8);
            }
        }
    }

    /// A 1280x960 camera of `model` with fx 400, fy 410 and the principal point at the centre.
    fn camera_of(model: LensModel, coefficients: &[f64]) -> PinholeCamera {
        let k = Intrinsics::with_model(400.0, 410.0, 640.0, 480.0, model, coefficients);
        PinholeCamera::new(1280, 960, k.unwrap())
    }

    fn fisheye() -> PinholeCamera {
        camera_of(LensModel::Equidistant, &[0.05, -0.01, 0.002, -0.0003])
    }

    fn rational() -> PinholeCamera {
        camera_of(
            LensModel::RationalPolynomial,
            &[-0.3, 0.1, 0.001, -0.002, 0.01, 0.05, -0.02, 0.003],
        )
    }

    #[test]
    fn equidistant_matches_opencv_fisheye() {
        // (0.2, 0.1, 1): r = sqrt(0.05), theta = atan(r) = 0.2199879774,
        // theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8) = 0.2205151874,
        // u = fx theta_d / r x + cx, v = fy theta_d / r y + cy. OpenCV 5.1's
        // cv2.fisheye.projectPoints gives (718.89391185, 520.43312983) for the same K and D.
        let uv = fisheye().project(&Point3::new(0.2, 0.1, 1.0)).unwrap();
        assert!((uv.x - 718.8939118549656).abs() < 1e-9, "{uv}");
        assert!((uv.y - 520.4331298256699).abs() < 1e-9, "{uv}");
        // A ray at 90 degrees (z = 0), which no pinhole sees: theta_d = 1.6986802171.
        let side = fisheye().project(&Point3::new(1.0, 0.0, 0.0)).unwrap();
        assert!((side.x - 1319.4720868378765).abs() < 1e-9, "{side}");
        assert!((side.y - 480.0).abs() < 1e-12, "{side}");
        // The same through the normalised-point path.
        let d = fisheye().distort_normalized(&Vector2::new(0.2, 0.1));
        assert!((d.norm() - 0.2205151873982246).abs() < 1e-12);
        // Equidistant with no coefficients is still not a pinhole.
        let mut plain = fisheye();
        plain.intrinsics.distortion = [0.0; MAX_COEFFICIENTS];
        assert!(plain.has_distortion());
        let uv = plain.project(&Point3::new(1.0, 0.0, 1.0)).unwrap();
        assert!((uv.x - (640.0 + 400.0 * std::f64::consts::FRAC_PI_4)).abs() < 1e-9);
    }

    #[test]
    fn rational_polynomial_matches_opencv() {
        // radial = (1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 + k5 r4 + k6 r6) = 0.9828429163 at
        // r2 = 0.05, tangential as plumb_bob; cv2.projectPoints with the 8 coefficients gives
        // (718.5394333, 520.29245957).
        let uv = rational().project(&Point3::new(0.2, 0.1, 1.0)).unwrap();
        assert!((uv.x - 718.5394333031198).abs() < 1e-9, "{uv}");
        assert!((uv.y - 520.2924595678489).abs() < 1e-9, "{uv}");
        // Its first five coefficients alone are plumb_bob's formula.
        let mut five = rational();
        five.intrinsics.distortion[5..].fill(0.0);
        let mut bob = five;
        bob.intrinsics.model = LensModel::PlumbBob;
        let p = Point3::new(-0.3, 0.25, 1.0);
        assert!((five.project(&p).unwrap() - bob.project(&p).unwrap()).norm() < 1e-12);
    }

    /// Pixel -> ray -> pixel over the whole image for every model, and ray -> pixel -> ray
    /// out to 90 degrees from the axis (a 180-degree field) for the fisheye.
    #[test]
    fn every_model_round_trips_over_its_field() {
        for cam in [camera(), rational(), fisheye()] {
            let mut worst: f64 = 0.0;
            for v in (0..=cam.height).step_by(16) {
                for u in (0..=cam.width).step_by(16) {
                    let uv = Point2::new(u as f64 - 0.5, v as f64 - 0.5);
                    let Some(ray) = cam.ray(&uv) else {
                        // Only the rational model's far corners may fold back.
                        assert_eq!(cam.intrinsics.model, LensModel::RationalPolynomial);
                        continue;
                    };
                    let back = cam.pixel_from_ray(&(ray.into_inner() * 3.0)).unwrap();
                    worst = worst.max((back - uv).norm());
                }
            }
            assert!(worst < 1e-9, "{:?}: {worst} px", cam.intrinsics.model);
        }
        let cam = fisheye();
        let mut worst_px: f64 = 0.0;
        let mut worst_rad: f64 = 0.0;
        for i in 0..=90 {
            let theta = (i as f64).to_radians();
            for j in 0..24 {
                let phi = j as f64 * std::f64::consts::TAU / 24.0;
                let dir = Vector3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                );
                let uv = cam.pixel_from_ray(&dir).unwrap();
                let ray = cam.ray(&uv).unwrap();
                worst_rad = worst_rad.max(ray.into_inner().cross(&dir).norm());
                let back = cam.pixel_from_ray(&ray).unwrap();
                worst_px = worst_px.max((back - uv).norm());
            }
        }
        assert!(worst_px < 1e-9, "{worst_px} px");
        assert!(worst_rad < 1e-12, "{worst_rad} rad");
        // Straight back is outside every field.
        assert!(cam.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
        // A pinhole does not see sideways.
        assert!(camera().project(&Point3::new(1.0, 0.0, 0.0)).is_none());
    }

    #[test]
    fn a_fisheye_whose_radius_folds_back_stops_there() {
        // k1 = -0.2 makes theta_d = theta - 0.2 theta^3 peak at theta = sqrt(1 / 0.6).
        let cam = PinholeCamera::new(
            800,
            800,
            Intrinsics::with_model(300.0, 300.0, 400.0, 400.0, LensModel::Equidistant, &[-0.2])
                .unwrap(),
        );
        let peak = (1.0f64 / 0.6).sqrt();
        assert!((cam.equidistant_max_theta() - peak).abs() < 2e-3);
        let at = |t: f64| Vector3::new(t.sin(), 0.0, t.cos());
        assert!(cam.pixel_from_ray(&at(peak - 0.01)).is_some());
        assert!(cam.pixel_from_ray(&at(peak + 0.01)).is_none());
        // A pixel beyond the largest radius has no ray.
        let r_max = 300.0 * (peak - 0.2 * peak.powi(3));
        assert!(cam.ray(&Point2::new(400.0 + r_max + 1.0, 400.0)).is_none());
    }

    #[test]
    fn intrinsics_read_every_model_and_refuse_wrong_counts() {
        #[derive(Deserialize)]
        struct Doc {
            intrinsics: Intrinsics,
        }
        let read = |t: &str| toml::from_str::<Doc>(t).map(|d| d.intrinsics);
        let old = read("intrinsics = { fx = 500, fy = 500, cx = 320, cy = 240, distortion = [-0.1, 0.01, 0.001, -0.002, 0.0] }").unwrap();
        assert_eq!(old, camera().intrinsics);
        let short = read(
            "intrinsics = { fx = 500, fy = 500, cx = 320, cy = 240, distortion = [-0.1, 0.01] }",
        )
        .unwrap();
        assert_eq!(short.coefficients(), &[-0.1, 0.01, 0.0, 0.0, 0.0]);
        let fish = read("intrinsics = { fx = 400, fy = 410, cx = 640, cy = 480, model = \"fisheye\", distortion = [0.05, -0.01, 0.002, -0.0003] }").unwrap();
        assert_eq!(fish, fisheye().intrinsics);
        let e = read("intrinsics = { fx = 400, fy = 410, cx = 640, cy = 480, model = \"equidistant\", distortion = [0.05, -0.01, 0.002, -0.0003, 0.1] }").unwrap_err().to_string();
        assert!(
            e.contains("the equidistant model has 4 distortion coefficients (k1 k2 k3 k4), got 5"),
            "{e}"
        );
        let e =
            read("intrinsics = { fx = 400, fy = 410, cx = 640, cy = 480, model = \"kannala\" }")
                .unwrap_err()
                .to_string();
        assert!(e.contains("kannala") && e.contains("plumb_bob"), "{e}");
        let e = read("intrinsics = { fx = -4, fy = 410, cx = 640, cy = 480 }")
            .unwrap_err()
            .to_string();
        assert!(e.contains("must be a positive number"), "{e}");
        // Written back: the model's own coefficient count, the model named unless plumb_bob.
        let text = toml::to_string(&fisheye().intrinsics).unwrap();
        assert!(text.contains("model = \"equidistant\""), "{text}");
        assert_eq!(
            toml::from_str::<Intrinsics>(&text).unwrap(),
            fisheye().intrinsics
        );
        let text = toml::to_string(&camera().intrinsics).unwrap();
        assert!(!text.contains("model"), "{text}");
        assert_eq!(
            toml::from_str::<Intrinsics>(&text).unwrap(),
            camera().intrinsics
        );
    }

    #[test]
    fn camera_info_yaml_names_each_model() {
        let yaml = fisheye().camera_info_yaml("cam");
        assert!(yaml.contains("distortion_model: equidistant"), "{yaml}");
        assert!(
            yaml.contains(
                "cols: 4\n  data: [0.050000000, -0.010000000, 0.002000000, -0.000300000]"
            ),
            "{yaml}"
        );
        let yaml = rational().camera_info_yaml("cam");
        assert!(
            yaml.contains("distortion_model: rational_polynomial"),
            "{yaml}"
        );
        assert!(yaml.contains("cols: 8\n"), "{yaml}");
    }

    #[test]
    fn camera_info_yaml_has_the_ros_fields() {
        let yaml = camera().camera_info_yaml("camera");
        assert!(yaml.contains("image_width: 640"));
        assert!(yaml.contains("distortion_model: plumb_bob"));
        assert!(yaml.contains("data: [500.000000000, 0.000000000, 320.000000000"));
        assert!(
            yaml.contains(
                "data: [-0.100000000, 0.010000000, 0.001000000, -0.002000000, 0.000000000]"
            )
        );
    }
}
