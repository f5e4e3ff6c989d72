//! Pose of a known object from its image: EPnP, planar homography decomposition (IPPE), and
//! Levenberg-Marquardt on the distorted pixel reprojection error.
//!
//! For: the pose `camera_from_object` of a rigid set of 3D points (checkerboard corners, lifted
//! LiDAR corners) seen by a calibrated [`PinholeCamera`]. Several shots of the same rigid pair
//! are solved jointly by concatenating their correspondences: the pose is the same for all of
//! them, and points from boards in different places make the problem better conditioned (and
//! usually non-planar).
//!
//! Not for: correspondences with outliers (there is no RANSAC here; match first), or
//! estimating intrinsics (see [`crate::calib::intrinsics`]).
//!
//! # Entry points
//!
//! - [`solve_pnp`]: undistort, initialise (EPnP, plus IPPE for planar objects), refine with LM.
//!   What most callers want.
//! - [`epnp`]: the closed-form initialiser alone, on undistorted normalised coordinates.
//! - [`refine_pose`]: LM from a given pose.
//! - [`reprojection_errors`]: pixel distances under a pose, for held-out points.
//!
//! # Conventions
//!
//! Frames and units as in [`crate::geometry`]: OpenCV camera frame, metres, pixel centres at
//! integer coordinates. Normalised coordinates are `(x / z, y / z)` in the camera frame, with
//! distortion removed. Rotations are parameterised inside LM as a rotation vector applied on
//! the left of the initial rotation (`R = exp([w]x) R0`, starting at `w = 0`), so a pose near
//! 180 degrees (a board facing the camera) is no singularity.
//!
//! # How many points
//!
//! At least 4 correspondences are required. Four suffice for a planar object in general
//! position (no three collinear). A general (non-planar) object also works from 4 or 5 points
//! (EPnP then relies on its distance constraints, and the answer is exact on exact data in the
//! tests), but with fewer than 6 the problem has little redundancy and noise moves the answer a
//! lot: use 6 or more well-spread points for a robust general solve.

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, UnitQuaternion,
    Vector2, Vector3,
};

use crate::calib::{homography, lm};
use crate::camera::PinholeCamera;
use crate::geometry::{Pose3, rms};

/// Errors of pose estimation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PnpError {
    #[error("PnP needs at least {required} correspondences, got {actual}")]
    TooFew { required: usize, actual: usize },
    #[error("{object} object points but {image} image points: they must pair up one to one")]
    LengthMismatch { object: usize, image: usize },
    #[error("correspondence {index} is not finite (NaN or infinite coordinate)")]
    NonFinite { index: usize },
    #[error("pixel {index} could not be undistorted (far outside the calibrated field)")]
    Undistortion { index: usize },
    #[error("degenerate configuration: {reason}")]
    Degenerate { reason: &'static str },
    #[error("{count} of {total} points would lie behind the camera under the best pose")]
    BehindCamera { count: usize, total: usize },
    #[error("pose refinement did not converge ({termination}); RMS reprojection {rms_px:.3} px")]
    NotConverged { termination: String, rms_px: f64 },
}

/// A refined pose with its reprojection residuals (on the points used in the fit).
#[derive(Debug, Clone, PartialEq)]
pub struct PnpSolution {
    pub camera_from_object: Pose3,
    /// Mean pixel distance between observed and reprojected points.
    pub mean_px: f64,
    /// Root mean square of the same distances.
    pub rms_px: f64,
    /// One pixel distance per correspondence, in input order.
    pub residuals_px: Vec<f64>,
}

/// The fewest correspondences any solver here accepts.
pub const MIN_POINTS: usize = 4;

/// Iteration cap for the SVD and eigen decompositions, so that no input can make them spin.
const MAX_DECOMPOSITION_ITERATIONS: usize = 1000;

fn check_inputs<A>(
    object: &[Point3<f64>],
    image: &[A],
    finite: impl Fn(&A) -> bool,
) -> Result<(), PnpError> {
    if object.len() != image.len() {
        return Err(PnpError::LengthMismatch {
            object: object.len(),
            image: image.len(),
        });
    }
    if object.len() < MIN_POINTS {
        return Err(PnpError::TooFew {
            required: MIN_POINTS,
            actual: object.len(),
        });
    }
    for (index, (p, q)) in object.iter().zip(image).enumerate() {
        if !(p.coords.iter().all(|v| v.is_finite()) && finite(q)) {
            return Err(PnpError::NonFinite { index });
        }
    }
    Ok(())
}

fn check_normalized(object: &[Point3<f64>], normalized: &[Vector2<f64>]) -> Result<(), PnpError> {
    check_inputs(object, normalized, |q| q.iter().all(|v| v.is_finite()))
}

fn check_pixels(object: &[Point3<f64>], pixels: &[Point2<f64>]) -> Result<(), PnpError> {
    check_inputs(object, pixels, |q| q.coords.iter().all(|v| v.is_finite()))
}

/// Principal axes of a point set: centroid, eigenvalues of the scatter matrix divided by the
/// point count (descending), and the matching unit eigenvectors as a right-handed frame.
struct Principal {
    centroid: Vector3<f64>,
    variances: [f64; 3],
    axes: Matrix3<f64>,
}

impl Principal {
    fn of(points: &[Point3<f64>]) -> Option<Principal> {
        let n = points.len() as f64;
        let centroid = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
        let mut scatter = Matrix3::zeros();
        for p in points {
            let d = p.coords - centroid;
            scatter += d * d.transpose();
        }
        scatter /= n;
        let eig =
            nalgebra::SymmetricEigen::try_new(scatter, f64::EPSILON, MAX_DECOMPOSITION_ITERATIONS)?;
        let mut order = [0usize, 1, 2];
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let variances = order.map(|i| eig.eigenvalues[i].max(0.0));
        let (a0, a1) = (
            eig.eigenvectors.column(order[0]).into_owned(),
            eig.eigenvectors.column(order[1]).into_owned(),
        );
        // The third axis is taken as a cross product so that the frame is right-handed (the
        // plane frame below must be a proper rigid transform).
        let axes = Matrix3::from_columns(&[a0, a1, a0.cross(&a1)]);
        Some(Principal {
            centroid,
            variances,
            axes,
        })
    }

    /// Thickness of the set relative to its largest extent (ratio of standard deviations).
    fn thickness(&self) -> f64 {
        (self.variances[2] / self.variances[0]).sqrt()
    }

    /// `plane_from_object`: origin at the centroid, x and y along the two largest axes.
    fn plane_from_object(&self) -> Pose3 {
        // The axes are orthonormal by construction (eigenvectors, third a cross product).
        let object_from_plane_rotation =
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(self.axes));
        let object_from_plane = Isometry3::from_parts(
            Translation3::from(self.centroid),
            object_from_plane_rotation,
        );
        object_from_plane.inverse()
    }
}

/// Checks the object and image point sets for the configurations no PnP solver can handle.
fn check_geometry(principal: &Principal, normalized: &[Vector2<f64>]) -> Result<(), PnpError> {
    let [l0, l1, _] = principal.variances;
    // Tolerances: relative variances below 1e-20 (extent ratio 1e-10) are rounding, not
    // geometry; the absolute floor catches points that all coincide.
    if l0 < 1e-24 {
        return Err(PnpError::Degenerate {
            reason: "object points coincide",
        });
    }
    if l1 < 1e-20 * l0 {
        return Err(PnpError::Degenerate {
            reason: "object points are collinear",
        });
    }
    let n = normalized.len() as f64;
    let mean = normalized.iter().fold(Vector2::zeros(), |a, q| a + q) / n;
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for q in normalized {
        let d = q - mean;
        sxx += d.x * d.x;
        sxy += d.x * d.y;
        syy += d.y * d.y;
    }
    let half_trace = 0.5 * (sxx + syy) / n;
    let root = ((0.5 * (sxx - syy) / n).powi(2) + (sxy / n).powi(2)).sqrt();
    let (big, small) = (half_trace + root, half_trace - root);
    if big < 1e-24 {
        return Err(PnpError::Degenerate {
            reason: "image points coincide",
        });
    }
    // Collinear image points of a non-collinear object: the object's plane passes through the
    // camera centre (seen edge-on), and depth along it is unobservable.
    if small < 1e-20 * big {
        return Err(PnpError::Degenerate {
            reason: "image points are collinear (object seen edge-on)",
        });
    }
    Ok(())
}

/// SVD with an iteration cap; `None` on failure.
fn svd(m: DMatrix<f64>) -> Option<nalgebra::SVD<f64, nalgebra::Dyn, nalgebra::Dyn>> {
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    m.try_svd(true, true, f64::EPSILON, MAX_DECOMPOSITION_ITERATIONS)
}

/// The rotation `R` maximising `trace(R^T h)` (Kabsch), with determinant +1.
fn kabsch(h: &Matrix3<f64>) -> Option<UnitQuaternion<f64>> {
    if !h.iter().all(|v| v.is_finite()) {
        return None;
    }
    let svd = h.try_svd(true, true, f64::EPSILON, MAX_DECOMPOSITION_ITERATIONS)?;
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    // Orthonormal with determinant +1 by construction, so no iterative re-projection needed.
    Some(UnitQuaternion::from_rotation_matrix(
        &Rotation3::from_matrix_unchecked(u * d * v_t),
    ))
}

/// The rigid transform `b_from_a` that best maps points `a[i]` onto `b[i]` (least squares).
fn rigid_fit(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> Option<Pose3> {
    let n = a.len() as f64;
    let ca = a.iter().fold(Vector3::zeros(), |s, p| s + p) / n;
    let cb = b.iter().fold(Vector3::zeros(), |s, p| s + p) / n;
    let mut h = Matrix3::zeros();
    for (pa, pb) in a.iter().zip(b) {
        h += (pb - cb) * (pa - ca).transpose();
    }
    let rotation = kabsch(&h)?;
    let t = cb - rotation * ca;
    Some(Isometry3::from_parts(Translation3::from(t), rotation))
}

/// Sum of squared normalised-coordinate errors and the number of points at or behind the
/// camera, under `camera_from_object`.
fn normalized_cost(
    camera_from_object: &Pose3,
    object: &[Point3<f64>],
    normalized: &[Vector2<f64>],
) -> (f64, usize) {
    let mut cost = 0.0;
    let mut behind = 0;
    for (p, q) in object.iter().zip(normalized) {
        let c = camera_from_object * p;
        if c.z <= 1e-12 {
            behind += 1;
            continue;
        }
        cost += (Vector2::new(c.x / c.z, c.y / c.z) - q).norm_squared();
    }
    (cost, behind)
}

/// EPnP (Lepetit, Moreno-Noguer and Fua, "EPnP: An Accurate O(n) Solution to the PnP Problem",
/// IJCV 2009) on undistorted normalised coordinates `(x / z, y / z)`.
///
/// Control points are the centroid and the principal axes of the object points (scaled by their
/// standard deviations). A planar object (thickness below 1e-6 of its extent) uses three control
/// points, as in the paper's planar case; a general one four. Between 1e-6 and 1e-2 both are
/// tried and the better reprojection kept. For each kernel dimension the betas come from the
/// linearised distance constraints, then Gauss-Newton on all betas (paper section 3.4), and the
/// candidate with the least reprojection error wins.
///
/// This is an algebraic, not a maximum-likelihood, estimate: refine it with [`refine_pose`].
///
/// Errors: fewer than 4 points, mismatched lengths, non-finite input, coincident or collinear
/// object points, coincident or collinear image points, or no candidate with every point in
/// front of the camera.
pub fn epnp(object: &[Point3<f64>], normalized: &[Vector2<f64>]) -> Result<Pose3, PnpError> {
    check_normalized(object, normalized)?;
    let principal = Principal::of(object).ok_or(PnpError::Degenerate {
        reason: "principal axes of the object points did not converge",
    })?;
    check_geometry(&principal, normalized)?;
    let thickness = principal.thickness();
    let mut candidates = Vec::new();
    if thickness < 1e-2 {
        candidates.extend(epnp_candidates(&principal, 2, object, normalized));
    }
    if thickness > 1e-6 {
        candidates.extend(epnp_candidates(&principal, 3, object, normalized));
    }
    best_in_front(candidates, object, normalized)
}

/// Picks the candidate pose with the least normalised reprojection cost among those that put
/// every point in front of the camera.
fn best_in_front(
    candidates: Vec<Pose3>,
    object: &[Point3<f64>],
    normalized: &[Vector2<f64>],
) -> Result<Pose3, PnpError> {
    let mut best: Option<(f64, Pose3)> = None;
    let mut fewest_behind = usize::MAX;
    for pose in candidates {
        let (cost, behind) = normalized_cost(&pose, object, normalized);
        fewest_behind = fewest_behind.min(behind);
        if behind == 0 && cost.is_finite() && best.as_ref().is_none_or(|(c, _)| cost < *c) {
            best = Some((cost, pose));
        }
    }
    match best {
        Some((_, pose)) => Ok(pose),
        None if fewest_behind == usize::MAX => Err(PnpError::Degenerate {
            reason: "EPnP found no candidate pose (rank-deficient system)",
        }),
        None => Err(PnpError::BehindCamera {
            count: fewest_behind,
            total: object.len(),
        }),
    }
}

/// EPnP candidate poses with `dims` principal directions (2: planar, 3 control points; 3:
/// general, 4 control points).
fn epnp_candidates(
    principal: &Principal,
    dims: usize,
    object: &[Point3<f64>],
    normalized: &[Vector2<f64>],
) -> Vec<Pose3> {
    let controls = dims + 1;
    let cols = 3 * controls;
    // Control points in the object frame: the centroid, then one standard deviation along each
    // principal axis. Barycentric coordinates are then well scaled (order 1).
    let mut control_points = vec![principal.centroid];
    let mut scales = Vec::with_capacity(dims);
    for k in 0..dims {
        let s = principal.variances[k].sqrt();
        scales.push(s);
        control_points.push(principal.centroid + principal.axes.column(k) * s);
    }
    let alphas: Vec<Vec<f64>> = object
        .iter()
        .map(|p| {
            let d = p.coords - principal.centroid;
            let a: Vec<f64> = (0..dims)
                .map(|k| d.dot(&principal.axes.column(k)) / scales[k])
                .collect();
            let mut alpha = vec![1.0 - a.iter().sum::<f64>()];
            alpha.extend(a);
            alpha
        })
        .collect();
    // M x = 0, x the stacked camera-frame control points (paper eq. 7, with f = 1, c = 0).
    // At least `cols` rows so that the SVD yields every right singular vector.
    let n = object.len();
    let mut m = DMatrix::<f64>::zeros((2 * n).max(cols), cols);
    for (i, (alpha, q)) in alphas.iter().zip(normalized).enumerate() {
        for (j, a) in alpha.iter().enumerate() {
            m[(2 * i, 3 * j)] = *a;
            m[(2 * i, 3 * j + 2)] = -a * q.x;
            m[(2 * i + 1, 3 * j + 1)] = *a;
            m[(2 * i + 1, 3 * j + 2)] = -a * q.y;
        }
    }
    let Some(decomposition) = svd(m) else {
        return Vec::new();
    };
    let Some(v_t) = decomposition.v_t else {
        return Vec::new();
    };
    let mut order: Vec<usize> = (0..cols).collect();
    order.sort_by(|&a, &b| {
        decomposition.singular_values[a].total_cmp(&decomposition.singular_values[b])
    });
    // Kernel dimension: up to 4 in general (paper), up to 3 for a planar object.
    let max_kernel = if dims == 3 { 4 } else { 3 };
    let kernel: Vec<DVector<f64>> = order[..max_kernel]
        .iter()
        .map(|&r| v_t.row(r).transpose())
        .collect();

    let pairs: Vec<(usize, usize)> = (0..controls)
        .flat_map(|a| ((a + 1)..controls).map(move |b| (a, b)))
        .collect();
    let rho: Vec<f64> = pairs
        .iter()
        .map(|&(a, b)| (control_points[a] - control_points[b]).norm_squared())
        .collect();
    // diffs[p][k]: the difference of control points a and b of pair p in kernel vector k.
    let diffs: Vec<Vec<Vector3<f64>>> = pairs
        .iter()
        .map(|&(a, b)| {
            kernel
                .iter()
                .map(|v| {
                    Vector3::new(
                        v[3 * a] - v[3 * b],
                        v[3 * a + 1] - v[3 * b + 1],
                        v[3 * a + 2] - v[3 * b + 2],
                    )
                })
                .collect()
        })
        .collect();

    let mut inits: Vec<Vec<f64>> = Vec::new();
    for dim in 1..=max_kernel {
        if let Some(b) = linearized_betas(&diffs, &rho, dim) {
            inits.push(b);
        }
    }
    if dims == 3 {
        // The paper's N = 4 case has 10 products for 6 constraints; like the reference code,
        // also keep only the products with beta_1 and solve for those (a coarse start for GN).
        if let Some(b) = first_row_betas(&diffs, &rho, max_kernel) {
            inits.push(b);
        }
    }
    let mut poses = Vec::new();
    for init in inits {
        let mut betas = init.clone();
        betas.resize(max_kernel, 0.0);
        let refined = gauss_newton_betas(&diffs, &rho, betas.clone());
        for b in [betas, refined] {
            if let Some(pose) = pose_from_betas(&b, &kernel, &alphas, object) {
                poses.push(pose);
            }
        }
    }
    poses
}

/// Coefficient of the product `beta_k beta_l` (k <= l) in the squared distance of a pair.
fn product_coefficient(d: &[Vector3<f64>], k: usize, l: usize) -> f64 {
    if k == l {
        d[k].norm_squared()
    } else {
        2.0 * d[k].dot(&d[l])
    }
}

/// Betas for a kernel of dimension `dim` by linearisation: solve for all products
/// `beta_k beta_l` by least squares (where there are at least as many distance constraints as
/// products), then take the rank-one factor of the product matrix.
fn linearized_betas(diffs: &[Vec<Vector3<f64>>], rho: &[f64], dim: usize) -> Option<Vec<f64>> {
    let products: Vec<(usize, usize)> = (0..dim)
        .flat_map(|k| (k..dim).map(move |l| (k, l)))
        .collect();
    if products.len() > rho.len() {
        return None;
    }
    let l = DMatrix::from_fn(rho.len(), products.len(), |p, c| {
        let (k, m) = products[c];
        product_coefficient(&diffs[p], k, m)
    });
    let x = least_squares(l, DVector::from_column_slice(rho))?;
    let mut b = DMatrix::<f64>::zeros(dim, dim);
    for (c, &(k, m)) in products.iter().enumerate() {
        b[(k, m)] = x[c];
        b[(m, k)] = x[c];
    }
    let eig = nalgebra::SymmetricEigen::try_new(b, f64::EPSILON, MAX_DECOMPOSITION_ITERATIONS)?;
    let (imax, lambda) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))?;
    if *lambda <= 0.0 {
        return None;
    }
    Some(
        eig.eigenvectors
            .column(imax)
            .iter()
            .map(|v| v * lambda.sqrt())
            .collect(),
    )
}

/// Betas from the products with `beta_1` only (`beta_11, beta_12, ...`), as the reference EPnP
/// code does for the four-dimensional kernel.
fn first_row_betas(diffs: &[Vec<Vector3<f64>>], rho: &[f64], dim: usize) -> Option<Vec<f64>> {
    let l = DMatrix::from_fn(rho.len(), dim, |p, c| product_coefficient(&diffs[p], 0, c));
    let x = least_squares(l, DVector::from_column_slice(rho))?;
    let b1 = x[0].abs().sqrt();
    if b1 < 1e-300 {
        return None;
    }
    let sign = if x[0] < 0.0 { -1.0 } else { 1.0 };
    let mut betas = vec![sign * b1];
    betas.extend((1..dim).map(|k| x[k] / (sign * b1)));
    Some(betas)
}

/// Least-squares solution of `a x = b` by SVD.
fn least_squares(a: DMatrix<f64>, b: DVector<f64>) -> Option<DVector<f64>> {
    let decomposition = svd(a)?;
    let max_sv = decomposition.singular_values.max();
    let x = decomposition.solve(&b, max_sv * 1e-12).ok()?;
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Gauss-Newton on the betas, minimising the squared differences between the camera-frame and
/// object-frame control point distances (paper section 3.4).
fn gauss_newton_betas(diffs: &[Vec<Vector3<f64>>], rho: &[f64], mut betas: Vec<f64>) -> Vec<f64> {
    let dim = betas.len();
    let eval = |betas: &[f64]| -> (DVector<f64>, DMatrix<f64>) {
        let mut r = DVector::zeros(rho.len());
        let mut j = DMatrix::zeros(rho.len(), dim);
        for (p, d) in diffs.iter().enumerate() {
            let s: Vector3<f64> = (0..dim).map(|k| d[k] * betas[k]).sum();
            r[p] = s.norm_squared() - rho[p];
            for k in 0..dim {
                j[(p, k)] = 2.0 * s.dot(&d[k]);
            }
        }
        (r, j)
    };
    let (mut r, mut j) = eval(&betas);
    for _ in 0..10 {
        let Some(step) = least_squares(j.clone(), -&r) else {
            break;
        };
        let trial: Vec<f64> = betas.iter().zip(step.iter()).map(|(b, s)| b + s).collect();
        let (tr, tj) = eval(&trial);
        // Keep only steps that reduce the cost (GN can overshoot from a poor start); the
        // negated form also stops on NaN.
        if !tr.norm_squared().lt(&r.norm_squared()) {
            break;
        }
        betas = trial;
        r = tr;
        j = tj;
    }
    betas
}

/// The pose from betas: camera-frame control points, then camera-frame object points, then the
/// rigid fit of the object points onto them (paper section 3.3).
fn pose_from_betas(
    betas: &[f64],
    kernel: &[DVector<f64>],
    alphas: &[Vec<f64>],
    object: &[Point3<f64>],
) -> Option<Pose3> {
    let controls = alphas.first()?.len();
    let x: DVector<f64> = kernel
        .iter()
        .zip(betas)
        .fold(DVector::zeros(3 * controls), |acc, (v, b)| acc + v * *b);
    let mut in_camera: Vec<Vector3<f64>> = alphas
        .iter()
        .map(|alpha| {
            (0..controls)
                .map(|j| Vector3::new(x[3 * j], x[3 * j + 1], x[3 * j + 2]) * alpha[j])
                .sum()
        })
        .collect();
    // The kernel fixes the solution up to sign: choose the one with the points in front.
    let depth_sum: f64 = in_camera.iter().map(|p| p.z).sum();
    if depth_sum < 0.0 {
        for p in &mut in_camera {
            *p = -*p;
        }
    }
    let in_object: Vec<Vector3<f64>> = object.iter().map(|p| p.coords).collect();
    rigid_fit(&in_object, &in_camera)
}

/// Both poses of Infinitesimal Plane-based Pose Estimation (Collins and Bartoli, IJCV 2014) for
/// a planar object, `camera_from_object`. The two are the classic planar ambiguity: at long
/// range they reproject almost equally well, so both are worth refining.
fn ippe(principal: &Principal, object: &[Point3<f64>], normalized: &[Vector2<f64>]) -> Vec<Pose3> {
    let plane_from_object = principal.plane_from_object();
    let in_plane: Vec<Point2<f64>> = object
        .iter()
        .map(|p| {
            let q = plane_from_object * p;
            Point2::new(q.x, q.y)
        })
        .collect();
    let image: Vec<Point2<f64>> = normalized.iter().map(|q| Point2::from(*q)).collect();
    let Ok(h) = homography::dlt(&in_plane, &image) else {
        return Vec::new();
    };
    if h[(2, 2)].abs() < 1e-12 {
        return Vec::new();
    }
    let h = h / h[(2, 2)];
    // The image of the plane origin (the centroid) and the Jacobian of H there.
    let v = Vector2::new(h[(0, 2)], h[(1, 2)]);
    let jac = nalgebra::Matrix2::new(
        h[(0, 0)] - h[(2, 0)] * h[(0, 2)],
        h[(0, 1)] - h[(2, 1)] * h[(0, 2)],
        h[(1, 0)] - h[(2, 0)] * h[(1, 2)],
        h[(1, 1)] - h[(2, 1)] * h[(1, 2)],
    );
    // Rv turns the viewing ray of the origin onto the optical axis.
    let t = v.norm();
    let rv = if t < 1e-15 {
        Matrix3::identity()
    } else {
        let s = (1.0 + t * t).sqrt();
        let (cos, sin) = (1.0 / s, (1.0 - 1.0 / (s * s)).max(0.0).sqrt());
        let k = Matrix3::new(0.0, 0.0, v.x, 0.0, 0.0, v.y, -v.x, -v.y, 0.0) / t;
        Matrix3::identity() + k * sin + k * k * (1.0 - cos)
    };
    let b = nalgebra::Matrix2::new(
        rv[(0, 0)] - v.x * rv[(2, 0)],
        rv[(0, 1)] - v.x * rv[(2, 1)],
        rv[(1, 0)] - v.y * rv[(2, 0)],
        rv[(1, 1)] - v.y * rv[(2, 1)],
    );
    let Some(b_inv) = b.try_inverse() else {
        return Vec::new();
    };
    let a = b_inv * jac;
    let aat = a * a.transpose();
    let gamma = (0.5
        * (aat[(0, 0)]
            + aat[(1, 1)]
            + ((aat[(0, 0)] - aat[(1, 1)]).powi(2) + 4.0 * aat[(0, 1)].powi(2)).sqrt()))
    .sqrt();
    // Negated so that NaN is refused too.
    if !gamma.gt(&1e-300) {
        return Vec::new();
    }
    let r22 = a / gamma;
    let hh = nalgebra::Matrix2::identity() - r22.transpose() * r22;
    let mut bv = Vector2::new(hh[(0, 0)].max(0.0).sqrt(), hh[(1, 1)].max(0.0).sqrt());
    if hh[(0, 1)] < 0.0 {
        bv.y = -bv.y;
    }
    let d = Vector3::new(r22[(0, 0)], r22[(1, 0)], bv.x).cross(&Vector3::new(
        r22[(0, 1)],
        r22[(1, 1)],
        bv.y,
    ));
    let mut poses = Vec::new();
    for sign in [1.0, -1.0] {
        let r = rv
            * Matrix3::new(
                r22[(0, 0)],
                r22[(0, 1)],
                sign * d.x,
                r22[(1, 0)],
                r22[(1, 1)],
                sign * d.y,
                sign * bv.x,
                sign * bv.y,
                d.z,
            );
        // Re-orthonormalise: rounding and clamping above leave it slightly off.
        let Some(rotation) = kabsch(&r) else { continue };
        let Some(t) = translation_given_rotation(&rotation, &in_plane, normalized) else {
            continue;
        };
        let camera_from_plane = Isometry3::from_parts(Translation3::from(t), rotation);
        poses.push(camera_from_plane * plane_from_object);
    }
    poses
}

/// Least-squares translation of a planar object given its rotation (linear in t).
fn translation_given_rotation(
    camera_from_plane: &UnitQuaternion<f64>,
    in_plane: &[Point2<f64>],
    normalized: &[Vector2<f64>],
) -> Option<Vector3<f64>> {
    let mut ata = Matrix3::zeros();
    let mut atb = Vector3::zeros();
    for (p, q) in in_plane.iter().zip(normalized) {
        let rp = camera_from_plane * Vector3::new(p.x, p.y, 0.0);
        // x: t_x - q_x t_z = q_x (R p)_z - (R p)_x, likewise for y.
        let rows = [
            (Vector3::new(1.0, 0.0, -q.x), q.x * rp.z - rp.x),
            (Vector3::new(0.0, 1.0, -q.y), q.y * rp.z - rp.y),
        ];
        for (a, b) in rows {
            ata += a * a.transpose();
            atb += a * b;
        }
    }
    let t = ata.try_inverse()? * atb;
    t.iter().all(|v| v.is_finite()).then_some(t)
}

/// Pixel distances between observed pixels and the projections of the object points under
/// `camera_from_object`, in input order. A point at or behind the camera gets `f64::INFINITY`.
/// Pairs beyond the shorter of the two slices are ignored.
pub fn reprojection_errors(
    cam: &PinholeCamera,
    camera_from_object: &Pose3,
    object: &[Point3<f64>],
    pixels: &[Point2<f64>],
) -> Vec<f64> {
    object
        .iter()
        .zip(pixels)
        .map(|(p, uv)| match cam.project(&(camera_from_object * p)) {
            Some(projected) => (projected - uv).norm(),
            None => f64::INFINITY,
        })
        .collect()
}

fn count_behind(camera_from_object: &Pose3, object: &[Point3<f64>]) -> usize {
    object
        .iter()
        .filter(|p| (camera_from_object * *p).z <= 1e-9)
        .count()
}

fn pose_from_params(x: &DVector<f64>, rotation0: &UnitQuaternion<f64>) -> Pose3 {
    Isometry3::from_parts(
        Translation3::new(x[3], x[4], x[5]),
        UnitQuaternion::from_scaled_axis(Vector3::new(x[0], x[1], x[2])) * rotation0,
    )
}

/// Levenberg-Marquardt on the distorted pixel reprojection error, over a rotation vector (on
/// the left of `init`'s rotation) and the translation, from `init`.
///
/// Errors: bad input as for [`epnp`], points behind the camera under `init` or under the
/// result, or LM stopping without meeting a convergence criterion.
pub fn refine_pose(
    cam: &PinholeCamera,
    object: &[Point3<f64>],
    pixels: &[Point2<f64>],
    init: &Pose3,
) -> Result<PnpSolution, PnpError> {
    check_pixels(object, pixels)?;
    let behind = count_behind(init, object);
    if behind > 0 {
        return Err(PnpError::BehindCamera {
            count: behind,
            total: object.len(),
        });
    }
    let rotation0 = init.rotation;
    let f = |x: &DVector<f64>| {
        let pose = pose_from_params(x, &rotation0);
        let mut r = DVector::zeros(2 * object.len());
        for (i, (p, uv)) in object.iter().zip(pixels).enumerate() {
            let c = pose * p;
            // A trial step that puts a point behind the camera gets a huge but finite residual,
            // so LM rejects the step instead of aborting on a non-finite value.
            let z = c.z.max(1e-6);
            let e = cam.pixel_from_normalized(&Vector2::new(c.x / z, c.y / z)) - uv;
            r[2 * i] = e.x;
            r[2 * i + 1] = e.y;
        }
        r
    };
    let t0 = init.translation.vector;
    let report = lm::minimize(
        &f,
        DVector::from_column_slice(&[0.0, 0.0, 0.0, t0.x, t0.y, t0.z]),
    );
    let pose = pose_from_params(&report.params, &rotation0);
    let behind = count_behind(&pose, object);
    if behind > 0 {
        return Err(PnpError::BehindCamera {
            count: behind,
            total: object.len(),
        });
    }
    let residuals_px = reprojection_errors(cam, &pose, object, pixels);
    let rms_px = rms(residuals_px.iter().copied());
    if !report.converged {
        return Err(PnpError::NotConverged {
            termination: report.termination,
            rms_px,
        });
    }
    let mean_px = residuals_px.iter().sum::<f64>() / residuals_px.len() as f64;
    Ok(PnpSolution {
        camera_from_object: pose,
        mean_px,
        rms_px,
        residuals_px,
    })
}

/// Whether two poses are close enough that refining both would be wasted work.
fn nearly_same(a: &Pose3, b: &Pose3) -> bool {
    let ta = a.translation.vector;
    let tb = b.translation.vector;
    a.rotation.angle_to(&b.rotation) < 0.5f64.to_radians()
        && (ta - tb).norm() < 1e-3 * ta.norm().max(tb.norm()).max(1e-9)
}

/// Undistorts the pixels, initialises with EPnP (and, for a planar object, both IPPE poses),
/// refines every distinct start with [`refine_pose`] and keeps the result with the least RMS
/// reprojection error.
///
/// Refining the IPPE poses as well is cheap (a 6-parameter LM each) and is what resolves the
/// planar flip ambiguity: EPnP's algebraic error can prefer the wrong one of the two minima of
/// an oblique or distant board, and a poor reprojection is not a reliable sign of that, because
/// at long range both minima fit within the noise. Pass several shots of the same rigid pair as
/// one concatenated set of correspondences.
pub fn solve_pnp(
    cam: &PinholeCamera,
    object: &[Point3<f64>],
    pixels: &[Point2<f64>],
) -> Result<PnpSolution, PnpError> {
    check_pixels(object, pixels)?;
    let normalized = pixels
        .iter()
        .enumerate()
        .map(|(index, uv)| {
            cam.normalized_from_pixel(uv)
                .ok_or(PnpError::Undistortion { index })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let principal = Principal::of(object).ok_or(PnpError::Degenerate {
        reason: "principal axes of the object points did not converge",
    })?;
    check_geometry(&principal, &normalized)?;

    let mut starts = Vec::new();
    let mut first_error = None;
    match epnp(object, &normalized) {
        Ok(pose) => starts.push(pose),
        Err(e) => first_error = Some(e),
    }
    if principal.thickness() < 1e-6 {
        for pose in ippe(&principal, object, &normalized) {
            if count_behind(&pose, object) == 0 && !starts.iter().any(|s| nearly_same(s, &pose)) {
                starts.push(pose);
            }
        }
    }
    let mut best: Option<PnpSolution> = None;
    for start in &starts {
        match refine_pose(cam, object, pixels, start) {
            Ok(solution) => {
                if best.as_ref().is_none_or(|b| solution.rms_px < b.rms_px) {
                    best = Some(solution);
                }
            }
            Err(e) => {
                first_error.get_or_insert(e);
            }
        }
    }
    best.ok_or(first_error.unwrap_or(PnpError::Degenerate {
        reason: "no initial pose could be found",
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Intrinsics;
    use crate::geometry::rotation_error_deg;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// The product's camera: 1920x1200, about 80 degrees horizontal field of view.
    fn camera(distorted: bool) -> PinholeCamera {
        PinholeCamera::new(
            1920,
            1200,
            Intrinsics::plumb_bob(
                1185.0,
                1187.0,
                962.3,
                597.8,
                if distorted {
                    [-0.12, 0.05, 0.0005, -0.0003, 0.0]
                } else {
                    [0.0; 5]
                },
            ),
        )
    }

    /// Inner corners of a 9x6 checkerboard with 50 mm squares, in the board frame (z = 0).
    fn board() -> Vec<Point3<f64>> {
        (0..6)
            .flat_map(|r| (0..9).map(move |c| Point3::new(0.05 * c as f64, 0.05 * r as f64, 0.0)))
            .collect()
    }

    /// A `camera_from_board` with the board centre at `distance_m` along a random direction
    /// inside the field of view, tilted by `tilt_deg` about a random in-plane axis, spun
    /// randomly about its normal, and facing either way (so rotations near 180 degrees occur).
    fn board_pose(rng: &mut ChaCha8Rng, distance_m: f64, tilt_deg: f64) -> Pose3 {
        let spin = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rng.random_range(-3.1..3.1));
        let axis_angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let axis =
            nalgebra::Unit::new_normalize(Vector3::new(axis_angle.cos(), axis_angle.sin(), 0.0));
        let tilt = UnitQuaternion::from_axis_angle(&axis, tilt_deg.to_radians());
        let face = if rng.random_bool(0.5) {
            UnitQuaternion::identity()
        } else {
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
        };
        let rotation = tilt * face * spin;
        // Centre direction within +-0.35 (x) and +-0.2 (y) normalised: the board stays inside
        // the image at the distances used here.
        let dir = Vector3::new(
            rng.random_range(-0.35..0.35),
            rng.random_range(-0.2..0.2),
            1.0,
        );
        let centre = dir.normalize() * distance_m;
        let board_centre = Vector3::new(0.2, 0.125, 0.0);
        Isometry3::from_parts(
            Translation3::from(centre - rotation * board_centre),
            rotation,
        )
    }

    fn project_all(cam: &PinholeCamera, pose: &Pose3, object: &[Point3<f64>]) -> Vec<Point2<f64>> {
        object
            .iter()
            .map(|p| cam.project(&(pose * p)).expect("in front"))
            .collect()
    }

    fn add_noise(rng: &mut ChaCha8Rng, pixels: &[Point2<f64>], sigma_px: f64) -> Vec<Point2<f64>> {
        let n = Normal::new(0.0, sigma_px).unwrap();
        pixels
            .iter()
            .map(|p| p + Vector2::new(n.sample(rng), n.sample(rng)))
            .collect()
    }

    fn normalize_all(cam: &PinholeCamera, pixels: &[Point2<f64>]) -> Vec<Vector2<f64>> {
        pixels
            .iter()
            .map(|p| cam.normalized_from_pixel(p).unwrap())
            .collect()
    }

    fn errors(est: &Pose3, truth: &Pose3) -> (f64, f64) {
        (
            rotation_error_deg(&est.rotation, &truth.rotation),
            (est.translation.vector - truth.translation.vector).norm(),
        )
    }

    /// Squared Mahalanobis distance of the pose error under the first-order covariance
    /// `sigma^2 (J^T J)^-1` of the maximum-likelihood estimate, J the Jacobian of the pixel
    /// residuals in (left rotation vector, translation) at the truth. For Gaussian pixel noise
    /// it is chi-square distributed with 6 degrees of freedom.
    fn mahalanobis_sq(
        cam: &PinholeCamera,
        object: &[Point3<f64>],
        truth: &Pose3,
        est: &Pose3,
        sigma_px: f64,
    ) -> f64 {
        let f = |x: &DVector<f64>| {
            let pose = pose_from_params(x, &truth.rotation);
            let mut r = DVector::zeros(2 * object.len());
            for (i, p) in object.iter().enumerate() {
                let uv = cam.project(&(pose * p)).unwrap();
                r[2 * i] = uv.x;
                r[2 * i + 1] = uv.y;
            }
            r
        };
        let t = truth.translation.vector;
        let j = lm::numeric_jacobian(
            &f,
            &DVector::from_column_slice(&[0.0, 0.0, 0.0, t.x, t.y, t.z]),
        );
        let information = j.transpose() * j / (sigma_px * sigma_px);
        let w = (est.rotation * truth.rotation.inverse()).scaled_axis();
        let dt = est.translation.vector - t;
        let e = DVector::from_column_slice(&[w.x, w.y, w.z, dt.x, dt.y, dt.z]);
        (e.transpose() * information * e)[(0, 0)]
    }

    /// Random points in a 1 m box 2.5 m ahead, expressed in an object frame turned and moved
    /// away from the camera frame.
    fn general_scene(rng: &mut ChaCha8Rng, n: usize) -> (Pose3, Vec<Point3<f64>>) {
        let camera_from_object = Isometry3::from_parts(
            Translation3::new(0.3, -0.2, 2.5),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.4, -2.2, 0.9)),
        );
        let object = (0..n)
            .map(|_| {
                let in_camera = Point3::new(
                    rng.random_range(-0.5..0.5) + 0.3,
                    rng.random_range(-0.4..0.4) - 0.2,
                    rng.random_range(-0.5..0.5) + 2.5,
                );
                camera_from_object.inverse() * in_camera
            })
            .collect();
        (camera_from_object, object)
    }

    #[test]
    fn exact_data_recovers_the_pose() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let cam = camera(true);
        for trial in 0..20 {
            let (distance_m, tilt_deg) = (rng.random_range(0.6..4.0), rng.random_range(0.0..60.0));
            let truth = board_pose(&mut rng, distance_m, tilt_deg);
            let object = board();
            let pixels = project_all(&cam, &truth, &object);
            let normalized = normalize_all(&cam, &pixels);
            let (rot0, tr0) = errors(&epnp(&object, &normalized).unwrap(), &truth);
            assert!(
                rot0 < 1e-6 && tr0 < 1e-7,
                "trial {trial}: EPnP {rot0} deg {tr0} m"
            );
            let sol = solve_pnp(&cam, &object, &pixels).unwrap();
            let (rot, tr) = errors(&sol.camera_from_object, &truth);
            assert!(rot < 1e-8 && tr < 1e-9, "trial {trial}: {rot} deg {tr} m");
            assert!(sol.rms_px < 1e-8 && sol.mean_px <= sol.rms_px + 1e-15);
            assert_eq!(sol.residuals_px.len(), object.len());
        }
        let (truth, object) = general_scene(&mut rng, 30);
        let pixels = project_all(&cam, &truth, &object);
        let (rot0, tr0) = errors(
            &epnp(&object, &normalize_all(&cam, &pixels)).unwrap(),
            &truth,
        );
        assert!(rot0 < 1e-7 && tr0 < 1e-8, "general EPnP {rot0} deg {tr0} m");
        let (rot, tr) = errors(
            &solve_pnp(&cam, &object, &pixels)
                .unwrap()
                .camera_from_object,
            &truth,
        );
        assert!(rot < 1e-8 && tr < 1e-9, "general {rot} deg {tr} m");
    }

    #[test]
    fn few_points_exact() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let cam = camera(true);
        // Planar: 4 and 5 corners of the board (no three collinear).
        let corners = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(0.4, 0.0, 0.0),
            Point3::new(0.4, 0.25, 0.0),
            Point3::new(0.0, 0.25, 0.0),
            Point3::new(0.15, 0.1, 0.0),
        ];
        for trial in 0..10 {
            let (distance_m, tilt_deg) = (rng.random_range(0.6..3.0), rng.random_range(0.0..50.0));
            let truth = board_pose(&mut rng, distance_m, tilt_deg);
            for n in [4, 5] {
                let object = &corners[..n];
                let pixels = project_all(&cam, &truth, object);
                let sol = solve_pnp(&cam, object, &pixels).unwrap();
                let (rot, tr) = errors(&sol.camera_from_object, &truth);
                assert!(
                    rot < 1e-7 && tr < 1e-8,
                    "planar n={n} trial {trial}: {rot} deg {tr} m"
                );
            }
        }
        // General: 4, 5 and 6 points.
        for trial in 0..10 {
            for n in [4, 5, 6] {
                let (truth, object) = general_scene(&mut rng, n);
                let pixels = project_all(&cam, &truth, &object);
                let sol = solve_pnp(&cam, &object, &pixels).unwrap();
                let (rot, tr) = errors(&sol.camera_from_object, &truth);
                assert!(
                    rot < 1e-7 && tr < 1e-8,
                    "general n={n} trial {trial}: {rot} deg {tr} m"
                );
            }
        }
    }

    #[test]
    fn nearly_planar_objects_are_exact() {
        // A board with a few millimetres of relief: thickness between the planar and general
        // thresholds, so both EPnP variants run and the better one is kept.
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let cam = camera(true);
        for relief_m in [1e-5, 1e-3, 5e-3] {
            let object: Vec<_> = board()
                .iter()
                .map(|p| Point3::new(p.x, p.y, rng.random_range(-relief_m..relief_m)))
                .collect();
            let truth = board_pose(&mut rng, 1.5, 30.0);
            let pixels = project_all(&cam, &truth, &object);
            let (rot0, tr0) = errors(
                &epnp(&object, &normalize_all(&cam, &pixels)).unwrap(),
                &truth,
            );
            let (rot, tr) = errors(
                &solve_pnp(&cam, &object, &pixels)
                    .unwrap()
                    .camera_from_object,
                &truth,
            );
            println!(
                "relief {relief_m} m: EPnP {rot0:.2e} deg {tr0:.2e} m, after LM {rot:.2e} deg {tr:.2e} m"
            );
            assert!(
                rot0 < 0.5 && tr0 < 0.01,
                "relief {relief_m}: EPnP {rot0} deg {tr0} m"
            );
            assert!(
                rot < 1e-8 && tr < 1e-9,
                "relief {relief_m}: {rot} deg {tr} m"
            );
        }
    }

    #[test]
    fn noisy_oblique_boards_reach_the_noise_floor() {
        // 0.2 px noise, tilts up to 60 degrees, 0.8 to 4 m. Bounds: the refined pose is the
        // maximum-likelihood estimate, so its error is close to N(0, sigma^2 (J^T J)^-1); the
        // squared Mahalanobis distance is chi-square(6), whose 1e-6 tail starts at 38.
        // Separately, fixed physical bounds: 3 degrees and 2 cm. The worst case is a frontal
        // board at 4 m (40 cm board, about 120 px wide), whose first-order standard deviation
        // is up to 1 degree in rotation (the out-of-plane tilt is nearly unobservable there)
        // and 5 mm in translation; at 1.5 m and below it is under 0.25 degrees and 1 mm.
        let sigma_px = 0.2;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for distorted in [false, true] {
            let cam = camera(distorted);
            let (mut sum_epnp, mut sum_lm) = ((0.0, 0.0), (0.0, 0.0));
            let mut worst = (0.0f64, 0.0f64, 0.0f64);
            for &distance_m in &[0.8, 1.5, 2.5, 4.0] {
                for &tilt_deg in &[0.0, 15.0, 30.0, 45.0, 60.0] {
                    for _ in 0..3 {
                        let truth = board_pose(&mut rng, distance_m, tilt_deg);
                        let object = board();
                        let pixels =
                            add_noise(&mut rng, &project_all(&cam, &truth, &object), sigma_px);
                        let e0 = errors(
                            &epnp(&object, &normalize_all(&cam, &pixels)).unwrap(),
                            &truth,
                        );
                        let sol = solve_pnp(&cam, &object, &pixels).unwrap();
                        let e = errors(&sol.camera_from_object, &truth);
                        let m2 = mahalanobis_sq(
                            &cam,
                            &object,
                            &truth,
                            &sol.camera_from_object,
                            sigma_px,
                        );
                        let what = format!(
                            "{distance_m} m, {tilt_deg} deg: {e:?} (EPnP {e0:?}), d2 {m2:.1}"
                        );
                        assert!(m2 < 38.0, "{what}");
                        assert!(e.0 < 3.0 && e.1 < 0.02, "{what}");
                        // The fit reaches the noise: RMS of 2D Gaussian distances ~ sigma sqrt(2).
                        assert!(
                            sol.rms_px < 2.0 * sigma_px * 2f64.sqrt(),
                            "{what}: rms {}",
                            sol.rms_px
                        );
                        sum_epnp.0 += e0.0;
                        sum_epnp.1 += e0.1;
                        sum_lm.0 += e.0;
                        sum_lm.1 += e.1;
                        worst = (worst.0.max(e.0), worst.1.max(e.1), worst.2.max(m2));
                    }
                }
            }
            println!(
                "distortion {distorted}: 60 boards, sum of errors EPnP {:.3} deg {:.4} m, \
                 after LM {:.3} deg {:.4} m; worst after LM {:.3} deg {:.4} m, d2 {:.1}",
                sum_epnp.0, sum_epnp.1, sum_lm.0, sum_lm.1, worst.0, worst.1, worst.2
            );
            // LM minimises the error that the noise model says is right; EPnP an algebraic one.
            assert!(sum_lm.0 < sum_epnp.0 && sum_lm.1 < sum_epnp.1);
        }
    }

    #[test]
    fn noisy_general_points_and_joint_shots() {
        let sigma_px = 0.2;
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let cam = camera(true);
        for _ in 0..10 {
            let (truth, object) = general_scene(&mut rng, 40);
            let pixels = add_noise(&mut rng, &project_all(&cam, &truth, &object), sigma_px);
            let sol = solve_pnp(&cam, &object, &pixels).unwrap();
            let e = errors(&sol.camera_from_object, &truth);
            let m2 = mahalanobis_sq(&cam, &object, &truth, &sol.camera_from_object, sigma_px);
            assert!(m2 < 38.0 && e.0 < 0.2 && e.1 < 0.005, "{e:?} d2 {m2}");
        }
        // Three shots of one rigid pair: a board in three places, as one set of correspondences.
        let truth = board_pose(&mut rng, 2.0, 20.0);
        let mut object = Vec::new();
        for k in 0..3 {
            let object_from_board = Isometry3::from_parts(
                Translation3::new(0.5 * k as f64 - 0.5, 0.1 * k as f64, 0.3 * k as f64),
                UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.3 * k as f64 - 0.3, 0.0)),
            );
            object.extend(board().iter().map(|p| object_from_board * p));
        }
        let pixels = add_noise(&mut rng, &project_all(&cam, &truth, &object), sigma_px);
        let sol = solve_pnp(&cam, &object, &pixels).unwrap();
        let m2 = mahalanobis_sq(&cam, &object, &truth, &sol.camera_from_object, sigma_px);
        assert!(m2 < 38.0, "joint shots d2 {m2}");
    }

    #[test]
    fn bad_input_is_an_error() {
        let cam = camera(true);
        let pixels: Vec<_> = (0..6)
            .map(|i| Point2::new(100.0 + 10.0 * i as f64, 300.0 + 7.0 * (i * i) as f64))
            .collect();
        let collinear: Vec<_> = (0..6)
            .map(|i| Point3::new(0.1 * i as f64, 0.05 * i as f64, 0.0))
            .collect();
        let coincident = vec![Point3::new(0.1, 0.2, 0.3); 6];
        let board_pts = board();
        assert!(matches!(
            solve_pnp(&cam, &collinear, &pixels),
            Err(PnpError::Degenerate { .. })
        ));
        assert!(matches!(
            solve_pnp(&cam, &coincident, &pixels),
            Err(PnpError::Degenerate { .. })
        ));
        let same_pixel = vec![Point2::new(500.0, 400.0); 54];
        assert!(matches!(
            solve_pnp(&cam, &board_pts, &same_pixel),
            Err(PnpError::Degenerate { .. })
        ));
        let edge_on: Vec<_> = (0..54)
            .map(|i| Point2::new(300.0 + 5.0 * i as f64, 200.0 + 2.0 * i as f64))
            .collect();
        // Collinear in normalised coordinates, so with an undistorted camera.
        assert!(matches!(
            solve_pnp(&camera(false), &board_pts, &edge_on),
            Err(PnpError::Degenerate { .. })
        ));
        assert_eq!(
            solve_pnp(&cam, &board_pts[..3], &pixels[..3]),
            Err(PnpError::TooFew {
                required: 4,
                actual: 3
            })
        );
        assert_eq!(
            solve_pnp(&cam, &board_pts[..5], &pixels[..4]),
            Err(PnpError::LengthMismatch {
                object: 5,
                image: 4
            })
        );
        let mut nan_pixels = pixels.clone();
        nan_pixels[2].y = f64::NAN;
        assert_eq!(
            solve_pnp(&cam, &board_pts[..6], &nan_pixels),
            Err(PnpError::NonFinite { index: 2 })
        );
        let mut nan_object = board_pts[..6].to_vec();
        nan_object[4].x = f64::INFINITY;
        assert_eq!(
            solve_pnp(&cam, &nan_object, &pixels),
            Err(PnpError::NonFinite { index: 4 })
        );
        let nan_normalized = vec![Vector2::new(f64::NAN, 0.0); 6];
        assert_eq!(
            epnp(&board_pts[..6], &nan_normalized),
            Err(PnpError::NonFinite { index: 0 })
        );
        assert!(matches!(
            epnp(&collinear, &normalize_all(&cam, &pixels)),
            Err(PnpError::Degenerate { .. })
        ));
    }

    #[test]
    fn points_behind_the_camera_are_rejected() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let cam = camera(false);
        let (truth, object) = general_scene(&mut rng, 20);
        let pixels = project_all(&cam, &truth, &object);
        // A start with the object behind the camera.
        let behind = Isometry3::from_parts(Translation3::new(0.0, 0.0, -8.0), truth.rotation);
        assert!(matches!(
            refine_pose(&cam, &object, &pixels, &behind),
            Err(PnpError::BehindCamera { .. })
        ));
        // Image points of a non-planar object that lies behind the camera: the mirror image in
        // front is no rigid motion of the object, so there is no valid pose. The solver must
        // say so or, at the very least, not report a good fit.
        let flipped = Isometry3::from_parts(Translation3::new(0.0, 0.0, -5.0), truth.rotation);
        let normalized: Vec<Vector2<f64>> = object
            .iter()
            .map(|p| {
                let c = flipped * p;
                Vector2::new(c.x / c.z, c.y / c.z)
            })
            .collect();
        let mirror_pixels: Vec<Point2<f64>> = normalized
            .iter()
            .map(|q| cam.pixel_from_normalized(q))
            .collect();
        if let Ok(sol) = solve_pnp(&cam, &object, &mirror_pixels) {
            assert!(sol.rms_px > 5.0, "mirror data fitted at {} px", sol.rms_px);
        }
        match epnp(&object, &normalized) {
            Err(_) => {}
            Ok(pose) => {
                let (cost, behind) = normalized_cost(&pose, &object, &normalized);
                assert_eq!(behind, 0);
                let rms_px = (cost / object.len() as f64).sqrt() * cam.intrinsics.fx;
                assert!(rms_px > 5.0, "mirror data fitted at {rms_px} px");
            }
        }
    }

    #[test]
    fn reprojection_errors_are_pixel_distances() {
        let cam = camera(true);
        let pose = Isometry3::translation(0.0, 0.0, 2.0);
        let object = [Point3::new(0.0, 0.0, 0.0), Point3::new(0.0, 0.0, -3.0)];
        let uv = cam.project(&Point3::new(0.0, 0.0, 2.0)).unwrap();
        let e = reprojection_errors(&cam, &pose, &object, &[uv + Vector2::new(3.0, 4.0), uv]);
        assert!((e[0] - 5.0).abs() < 1e-12);
        assert!(e[1].is_infinite());
    }

    #[test]
    fn distant_boards_use_the_planar_alternative() {
        // Far away (6 and 8 m, the board spans 60 to 80 px) the two planar pose minima fit
        // almost equally well and LM from EPnP alone sometimes settles in the worse one; the
        // IPPE starts must then win. solve_pnp is never worse than the EPnP start alone.
        let sigma_px = 0.2;
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let cam = camera(true);
        let mut improved = 0;
        for &distance_m in &[6.0, 8.0] {
            for _ in 0..200 {
                let tilt_deg = rng.random_range(0.0..60.0);
                let truth = board_pose(&mut rng, distance_m, tilt_deg);
                let object = board();
                let pixels = add_noise(&mut rng, &project_all(&cam, &truth, &object), sigma_px);
                let sol = solve_pnp(&cam, &object, &pixels).unwrap();
                let start = epnp(&object, &normalize_all(&cam, &pixels)).unwrap();
                let alone = refine_pose(&cam, &object, &pixels, &start).unwrap();
                assert!(sol.rms_px <= alone.rms_px + 1e-12);
                if sol.rms_px < alone.rms_px - 1e-6 {
                    improved += 1;
                }
            }
        }
        println!("planar alternative improved {improved} of 400 distant boards");
        assert!(improved > 0);
    }
}
