//! Poses from plane homographies, and pose refinement by Levenberg-Marquardt.
//!
//! With known intrinsics, a homography from a plane (x, y) to ideal pixels is `K [r1 r2 t]` up to
//! scale: the pose of the plane in the camera frame follows (the sign that puts the plane in
//! front of the camera, then the nearest rotation). Poses follow [`crate::geometry`].

use nalgebra::{DMatrix, DVector, Matrix3, Point2, Point3, Translation3, Vector3};

use crate::calib::lm::{self, LmReport, numeric_jacobian};
use crate::geometry::{Pose3, nearest_rotation, rotate_by_vector};

/// `camera_from_plane` from a homography mapping plane points (metres) to ideal pixels;
/// `sample` is a plane point that must lie in front of the camera.
pub fn pose_from_homography(
    h: &Matrix3<f64>,
    k: &Matrix3<f64>,
    sample: &Point2<f64>,
) -> Option<Pose3> {
    let m = k.try_inverse()? * h;
    let (m1, m2, m3) = (
        m.column(0).into_owned(),
        m.column(1).into_owned(),
        m.column(2).into_owned(),
    );
    let mut lambda = 2.0 / (m1.norm() + m2.norm());
    if !lambda.is_finite() {
        return None;
    }
    if (lambda * (m1 * sample.x + m2 * sample.y + m3)).z < 0.0 {
        lambda = -lambda;
    }
    let (r1, r2) = (m1 * lambda, m2 * lambda);
    let r = Matrix3::from_columns(&[r1, r2, r1.cross(&r2)]);
    Some(Pose3::from_parts(
        Translation3::from(m3 * lambda),
        nearest_rotation(&r),
    ))
}

/// Result of [`refine_pose`].
#[derive(Debug, Clone, PartialEq)]
pub struct PoseRefinement {
    pub pose: Pose3,
    pub report: LmReport,
    /// Covariance of (rotation vector, translation) at the solution, scaled by the residuals'
    /// reduced chi-square: an honest spread even when the noise model is off.
    pub covariance: DMatrix<f64>,
    /// Number of residuals.
    pub residuals: usize,
}

fn pose_from_params(initial: &Pose3, x: &DVector<f64>) -> Pose3 {
    let rotation = rotate_by_vector(&initial.rotation, &Vector3::new(x[0], x[1], x[2]));
    Pose3::from_parts(Translation3::new(x[3], x[4], x[5]), rotation)
}

/// Minimises `|residuals(pose)|^2` over a pose, from `initial` (small rotation vector on the
/// left, and the translation).
pub fn refine_pose(initial: &Pose3, residuals: &dyn Fn(&Pose3) -> DVector<f64>) -> PoseRefinement {
    let t = initial.translation.vector;
    let x0 = DVector::from_vec(vec![0.0, 0.0, 0.0, t.x, t.y, t.z]);
    let f = |x: &DVector<f64>| residuals(&pose_from_params(initial, x));
    let report = lm::minimize(&f, x0);
    let pose = pose_from_params(initial, &report.params);
    let j = numeric_jacobian(&f, &report.params);
    let m = j.nrows();
    let dof = m.saturating_sub(6).max(1) as f64;
    let chi2 = 2.0 * report.cost / dof;
    let covariance = (j.transpose() * &j)
        .try_inverse()
        .map(|c| c * chi2.max(1e-12))
        .unwrap_or_else(|| DMatrix::from_element(6, 6, f64::INFINITY));
    PoseRefinement {
        pose,
        report,
        covariance,
        residuals: m,
    }
}

/// Refines `camera_from_plane` on the reprojection error of plane points (metres) against ideal
/// pixels.
pub fn refine_plane_pose(
    k: &Matrix3<f64>,
    plane: &[Point2<f64>],
    pixels: &[Point2<f64>],
    initial: &Pose3,
) -> PoseRefinement {
    let residuals = |pose: &Pose3| {
        let mut r = DVector::zeros(2 * plane.len());
        for (i, (p, uv)) in plane.iter().zip(pixels).enumerate() {
            let c = pose * Point3::new(p.x, p.y, 0.0);
            let q = k * c.coords;
            r[2 * i] = q.x / q.z - uv.x;
            r[2 * i + 1] = q.y / q.z - uv.y;
        }
        r
    };
    refine_pose(initial, &residuals)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation_error_deg;
    use nalgebra::UnitQuaternion;

    #[test]
    fn decomposition_recovers_a_known_pose() {
        let k = Matrix3::new(500.0, 0.0, 319.5, 0.0, 480.0, 239.5, 0.0, 0.0, 1.0);
        let truth = Pose3::from_parts(
            Translation3::new(0.05, 0.15, 0.02),
            UnitQuaternion::from_scaled_axis(Vector3::new(1.5, -0.1, 0.05)),
        );
        let r = truth.rotation.to_rotation_matrix().into_inner();
        let h = k * Matrix3::from_columns(&[
            r.column(0).into_owned(),
            r.column(1).into_owned(),
            truth.translation.vector,
        ]);
        // Any scale, either sign.
        let pose = pose_from_homography(&(h * -3.7), &k, &Point2::new(2.0, 0.0)).unwrap();
        assert!(rotation_error_deg(&pose.rotation, &truth.rotation) < 1e-9);
        assert!((pose.translation.vector - truth.translation.vector).norm() < 1e-12);
        // Refinement from a perturbed start on exact points returns to the truth.
        let plane: Vec<Point2<f64>> = (0..12)
            .map(|i| Point2::new(1.0 + 0.2 * (i % 4) as f64, -0.5 + 0.3 * (i / 4) as f64))
            .collect();
        let pixels: Vec<Point2<f64>> = plane
            .iter()
            .map(|p| {
                let q = k * (truth * Point3::new(p.x, p.y, 0.0)).coords;
                Point2::new(q.x / q.z, q.y / q.z)
            })
            .collect();
        let start = Pose3::from_parts(
            Translation3::from(truth.translation.vector + Vector3::new(0.02, -0.01, 0.03)),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.01, 0.02, -0.01)) * truth.rotation,
        );
        let refined = refine_plane_pose(&k, &plane, &pixels, &start);
        assert!(refined.report.converged, "{}", refined.report.termination);
        assert!(rotation_error_deg(&refined.pose.rotation, &truth.rotation) < 1e-6);
        assert!((refined.pose.translation.vector - truth.translation.vector).norm() < 1e-8);
    }
}
