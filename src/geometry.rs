//! Shared geometry: poses, 2D lines and the frame conventions of the whole crate.
//!
//! # Conventions
//!
//! - Robot frame `base_link` (REP-103): x forward, y left, z up, origin on the floor under the
//!   wheel axle centre.
//! - 2D LiDAR frame: x forward, y left, z up; the scan plane is z = 0. Angles in scans grow
//!   counter-clockwise from +x (ROS convention).
//! - Camera frame: OpenCV (x right, y down, z forward). Pixels (u, v) from the top-left; the
//!   centre of the top-left pixel is (0, 0).
//! - A transform named `a_from_b` maps coordinates in frame b to frame a:
//!   `p_in_a = a_from_b * p_in_b`, so chains read right to left.
//! - Rotations are unit quaternions or rotation matrices, never Euler angles. Serialised poses
//!   are `translation_m = [x, y, z]` and `quaternion_xyzw = [x, y, z, w]`.
//! - Units: metres, radians, seconds, pixels; names carry a suffix where a unit could be
//!   mistaken (`range_m`, `rms_px`, `angle_deg`).
//!
//! Not for: camera models (see [`crate::camera`]) or anything sensor-specific.

use nalgebra::{
    Isometry3, Matrix3, Point2, Quaternion, Translation3, UnitQuaternion, Vector2, Vector3,
};
use serde::{Deserialize, Serialize};

/// A rigid transform `a_from_b` in 3D.
pub type Pose3 = Isometry3<f64>;

/// Errors from geometric conversions.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GeometryError {
    /// A serialised quaternion whose norm is far from 1 (a typo, or a different component order).
    #[error("quaternion_xyzw {quaternion:?} has norm {norm:.6}, expected 1 (order is x, y, z, w)")]
    NotUnitQuaternion { quaternion: [f64; 4], norm: f64 },
}

/// A pose as it is written to files: translation in metres and a unit quaternion `[x, y, z, w]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseRecord {
    #[serde(deserialize_with = "crate::checked::finite_array")]
    pub translation_m: [f64; 3],
    /// Need not be exactly unit (files round), but finite: [`PoseRecord::to_pose`] checks the
    /// norm.
    #[serde(deserialize_with = "crate::checked::finite_array")]
    pub quaternion_xyzw: [f64; 4],
}

impl PoseRecord {
    /// Converts to a transform, refusing quaternions whose norm is off by more than 1e-3
    /// (a small drift from rounding in files is renormalised).
    pub fn to_pose(&self) -> Result<Pose3, GeometryError> {
        let [x, y, z, w] = self.quaternion_xyzw;
        let q = Quaternion::new(w, x, y, z);
        let norm = q.norm();
        if !(norm - 1.0).abs().lt(&1e-3) {
            return Err(GeometryError::NotUnitQuaternion {
                quaternion: self.quaternion_xyzw,
                norm,
            });
        }
        let [tx, ty, tz] = self.translation_m;
        Ok(Isometry3::from_parts(
            Translation3::new(tx, ty, tz),
            UnitQuaternion::from_quaternion(q),
        ))
    }
}

impl From<&Pose3> for PoseRecord {
    fn from(pose: &Pose3) -> Self {
        let t = pose.translation.vector;
        let q = pose.rotation.quaternion();
        // One sign of the double cover, so that files are stable: w >= 0.
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        PoseRecord {
            translation_m: [t.x, t.y, t.z],
            quaternion_xyzw: [s * q.i, s * q.j, s * q.k, s * q.w],
        }
    }
}

/// Angle of the rotation `a^T b`, in degrees: the rotation error metric of design.md section 10.
pub fn rotation_error_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    a.rotation_to(b).angle().to_degrees()
}

/// The rotation matrix nearest to `m` in the Frobenius norm (polar decomposition via SVD),
/// with determinant +1.
pub fn nearest_rotation(m: &Matrix3<f64>) -> UnitQuaternion<f64> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u.expect("requested"), svd.v_t.expect("requested"));
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    UnitQuaternion::from_matrix(&(u * d * v_t))
}

/// Applies a small rotation vector (axis times angle, radians) on the left of `q`.
pub fn rotate_by_vector(
    q: &UnitQuaternion<f64>,
    rotation_vector: &Vector3<f64>,
) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*rotation_vector) * q
}

/// A line in the plane, `normal . p = offset`, with a unit normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Line2 {
    pub normal: Vector2<f64>,
    pub offset: f64,
}

impl Line2 {
    /// The line through two distinct points; `None` when they coincide.
    pub fn through(a: &Point2<f64>, b: &Point2<f64>) -> Option<Line2> {
        let d = b - a;
        let len = d.norm();
        if len < 1e-12 {
            return None;
        }
        let normal = Vector2::new(-d.y, d.x) / len;
        Some(Line2 {
            normal,
            offset: normal.dot(&a.coords),
        })
    }

    /// Total-least-squares fit (orthogonal distances) to at least two points; `None` when the
    /// points coincide. Returns the line and the RMS orthogonal residual.
    pub fn fit(points: &[Point2<f64>]) -> Option<(Line2, f64)> {
        Self::fit_weighted(points.iter().map(|p| (*p, 1.0)))
    }

    /// Weighted total-least-squares fit.
    pub fn fit_weighted(
        points: impl Iterator<Item = (Point2<f64>, f64)> + Clone,
    ) -> Option<(Line2, f64)> {
        let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
        let mut count = 0usize;
        for (p, w) in points.clone() {
            sw += w;
            sx += w * p.x;
            sy += w * p.y;
            count += 1;
        }
        if count < 2 || sw <= 0.0 {
            return None;
        }
        let (mx, my) = (sx / sw, sy / sw);
        let (mut cxx, mut cxy, mut cyy) = (0.0, 0.0, 0.0);
        for (p, w) in points {
            let (dx, dy) = (p.x - mx, p.y - my);
            cxx += w * dx * dx;
            cxy += w * dx * dy;
            cyy += w * dy * dy;
        }
        // The normal is the eigenvector of the scatter matrix with the smaller eigenvalue.
        let half_diff = 0.5 * (cxx - cyy);
        let root = (half_diff * half_diff + cxy * cxy).sqrt();
        let lambda_min = 0.5 * (cxx + cyy) - root;
        if root < 1e-15 && cxx + cyy < 1e-15 {
            return None;
        }
        // Direction = eigenvector of the larger eigenvalue.
        let angle = 0.5 * (2.0 * cxy).atan2(cxx - cyy);
        let dir = Vector2::new(angle.cos(), angle.sin());
        let normal = Vector2::new(-dir.y, dir.x);
        let line = Line2 {
            normal,
            offset: normal.x * mx + normal.y * my,
        };
        let rms = (lambda_min.max(0.0) / sw).sqrt();
        Some((line, rms))
    }

    /// Unit direction along the line (the normal turned a quarter clockwise).
    pub fn direction(&self) -> Vector2<f64> {
        Vector2::new(self.normal.y, -self.normal.x)
    }

    /// Signed distance of `p` from the line (positive on the normal's side).
    pub fn signed_distance(&self, p: &Point2<f64>) -> f64 {
        self.normal.dot(&p.coords) - self.offset
    }

    /// Orthogonal projection of `p` onto the line.
    pub fn project(&self, p: &Point2<f64>) -> Point2<f64> {
        p - self.normal * self.signed_distance(p)
    }

    /// Intersection with another line; `None` when they are (nearly) parallel.
    pub fn intersect(&self, other: &Line2) -> Option<Point2<f64>> {
        let m =
            nalgebra::Matrix2::new(self.normal.x, self.normal.y, other.normal.x, other.normal.y);
        let det = m.determinant();
        if det.abs() < 1e-9 {
            return None;
        }
        m.try_inverse()
            .map(|inv| Point2::from(inv * Vector2::new(self.offset, other.offset)))
    }

    /// Reverses the orientation so that `p` is on the positive side.
    pub fn oriented_towards(self, p: &Point2<f64>) -> Line2 {
        if self.signed_distance(p) < 0.0 {
            Line2 {
                normal: -self.normal,
                offset: -self.offset,
            }
        } else {
            self
        }
    }
}

/// Root mean square of a set of values; 0 for an empty set.
pub fn rms(values: impl IntoIterator<Item = f64>) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for v in values {
        sum += v * v;
        n += 1;
    }
    if n == 0 { 0.0 } else { (sum / n as f64).sqrt() }
}

/// Median of a slice (NaNs excluded); `None` when empty.
pub fn median(values: &[f64]) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| !x.is_nan()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn pose_record_round_trip_and_chain() {
        // base_from_camera for a forward-looking OpenCV camera: z_cam = x_base, x_cam = -y_base.
        let rec = PoseRecord {
            translation_m: [0.1, 0.0, 0.27],
            quaternion_xyzw: [-0.5, 0.5, -0.5, 0.5],
        };
        let base_from_camera = rec.to_pose().unwrap();
        let forward = base_from_camera.rotation * Vector3::z();
        assert!((forward - Vector3::x()).norm() < 1e-12);
        let right = base_from_camera.rotation * Vector3::x();
        assert!((right + Vector3::y()).norm() < 1e-12);
        let back = PoseRecord::from(&base_from_camera);
        assert_eq!(back.translation_m, rec.translation_m);
        for (a, b) in back.quaternion_xyzw.iter().zip(rec.quaternion_xyzw) {
            assert!((a - b).abs() < 1e-12);
        }
        // A point 2 m in front of the camera is 2.1 m ahead of the base at camera height.
        let p = base_from_camera * nalgebra::Point3::new(0.0, 0.0, 2.0);
        assert!((p - nalgebra::Point3::new(2.1, 0.0, 0.27)).norm() < 1e-12);
    }

    #[test]
    fn pose_record_rejects_non_unit_quaternion() {
        let rec = PoseRecord {
            translation_m: [0.0; 3],
            quaternion_xyzw: [0.0, 0.0, 0.0, 2.0],
        };
        assert!(matches!(
            rec.to_pose(),
            Err(GeometryError::NotUnitQuaternion { .. })
        ));
    }

    #[test]
    fn rotation_error_is_the_relative_angle() {
        let a = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3);
        let b = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3 + 1f64.to_radians());
        assert!((rotation_error_deg(&a, &b) - 1.0).abs() < 1e-9);
        let c = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), FRAC_PI_2);
        assert!((rotation_error_deg(&UnitQuaternion::identity(), &c) - 90.0).abs() < 1e-9);
    }

    #[test]
    fn nearest_rotation_recovers_a_perturbed_rotation() {
        let r = UnitQuaternion::from_scaled_axis(Vector3::new(0.2, -0.4, 0.9));
        let mut m = r.to_rotation_matrix().into_inner();
        m[(0, 1)] += 1e-4;
        m[(2, 0)] -= 1e-4;
        assert!(rotation_error_deg(&nearest_rotation(&m), &r) < 0.01);
    }

    #[test]
    fn line_fit_intersection_and_distances() {
        // y = 0.5 x + 1 and y = -2 x + 6 meet at (2, 2).
        let a: Vec<_> = (0..10)
            .map(|i| Point2::new(i as f64, 0.5 * i as f64 + 1.0))
            .collect();
        let b: Vec<_> = (0..10)
            .map(|i| Point2::new(i as f64 * 0.3, -2.0 * i as f64 * 0.3 + 6.0))
            .collect();
        let (la, rms_a) = Line2::fit(&a).unwrap();
        let (lb, _) = Line2::fit(&b).unwrap();
        assert!(rms_a < 1e-12);
        let x = la.intersect(&lb).unwrap();
        assert!((x - Point2::new(2.0, 2.0)).norm() < 1e-9);
        // Distance of the origin from y = 0.5 x + 1 is 1 / sqrt(1.25).
        assert!((la.signed_distance(&Point2::origin()).abs() - 1.0 / 1.25f64.sqrt()).abs() < 1e-12);
        assert!(la.intersect(&la).is_none());
    }

    #[test]
    fn line_fit_rms_is_the_orthogonal_residual() {
        // Points alternately 0.1 above and below the x axis.
        let pts: Vec<_> = (0..20)
            .map(|i| Point2::new(i as f64, if i % 2 == 0 { 0.1 } else { -0.1 }))
            .collect();
        let (line, rms) = Line2::fit(&pts).unwrap();
        assert!((rms - 0.1).abs() < 1e-3, "rms {rms}");
        assert!(line.normal.x.abs() < 1e-2);
    }

    #[test]
    fn median_and_rms() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(&[]), None);
        assert!((rms([3.0, 4.0]) - (12.5f64).sqrt()).abs() < 1e-12);
    }
}
