//! Pinhole camera with Brown-Conrady distortion (OpenCV / ROS `plumb_bob` order k1 k2 p1 p2 k3).
//!
//! Frames and pixel convention as in [`crate::geometry`]: OpenCV camera frame, pixel centres at
//! integer coordinates. "Ideal" pixels are those of the same K without distortion: homographies
//! of planes are exact there.
//!
//! Not for: calibrating intrinsics (a later issue), or anything about where the camera is.

use nalgebra::{Matrix3, Point2, Point3, Unit, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Intrinsics of a pinhole camera with Brown-Conrady distortion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    /// Focal lengths in pixels.
    #[serde(deserialize_with = "crate::checked::positive")]
    pub fx: f64,
    #[serde(deserialize_with = "crate::checked::positive")]
    pub fy: f64,
    /// Principal point in pixels.
    #[serde(deserialize_with = "crate::checked::finite")]
    pub cx: f64,
    #[serde(deserialize_with = "crate::checked::finite")]
    pub cy: f64,
    /// `[k1, k2, p1, p2, k3]`, OpenCV order. Default: no distortion.
    #[serde(default, deserialize_with = "crate::checked::finite_array")]
    pub distortion: [f64; 5],
}

/// A camera: image size plus intrinsics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
}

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

    /// Whether the camera has any distortion coefficient.
    pub fn has_distortion(&self) -> bool {
        self.intrinsics.distortion.iter().any(|c| *c != 0.0)
    }

    /// Applies the distortion model to a normalised image point (x/z, y/z).
    pub fn distort_normalized(&self, p: &Vector2<f64>) -> Vector2<f64> {
        let [k1, k2, p1, p2, k3] = self.intrinsics.distortion;
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        Vector2::new(
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// Inverts [`Self::distort_normalized`] by Gauss-Newton iteration from the distorted point.
    /// Returns `None` where the model does not converge (far outside the calibrated field).
    pub fn undistort_normalized(&self, distorted: &Vector2<f64>) -> Option<Vector2<f64>> {
        if !self.has_distortion() {
            return Some(*distorted);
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

    /// Projects a point in the camera frame to a pixel; `None` behind (or at) the camera.
    pub fn project(&self, p_in_camera: &Point3<f64>) -> Option<Point2<f64>> {
        if p_in_camera.z <= 1e-9 {
            return None;
        }
        Some(self.pixel_from_normalized(&Vector2::new(
            p_in_camera.x / p_in_camera.z,
            p_in_camera.y / p_in_camera.z,
        )))
    }

    /// The viewing ray of a pixel, as a unit vector in the camera frame.
    pub fn ray(&self, uv: &Point2<f64>) -> Option<Unit<Vector3<f64>>> {
        let n = self.normalized_from_pixel(uv)?;
        Some(Unit::new_normalize(Vector3::new(n.x, n.y, 1.0)))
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
        let d = i.distortion;
        let list = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x:.9}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        format!(
            "image_width: {w}\nimage_height: {h}\ncamera_name: {camera_name}\n\
camera_matrix:\n  rows: 3\n  cols: 3\n  data: [{k}]\n\
distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [{d}]\n\
rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n\
projection_matrix:\n  rows: 3\n  cols: 4\n  data: [{p}]\n",
            w = self.width,
            h = self.height,
            k = list(&[i.fx, 0.0, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0]),
            d = list(&d),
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
            Intrinsics {
                fx: 500.0,
                fy: 500.0,
                cx: 320.0,
                cy: 240.0,
                distortion: [-0.1, 0.01, 0.001, -0.002, 0.0],
            },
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
        plain.intrinsics.distortion = [0.0; 5];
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
