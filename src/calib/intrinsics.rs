//! Camera intrinsics from several views of a planar board: Zhang's method with distortion.
//!
//! For: estimating `fx, fy, cx, cy` and the lens coefficients of [`crate::camera::Intrinsics`]
//! (plumb_bob `k1 k2 p1 p2 [k3]`, rational_polynomial's eight, equidistant's `k1..k4`) from
//! detected board corners in several images, following Z. Zhang, "A Flexible New Technique
//! for Camera Calibration", IEEE TPAMI 22(11), 2000:
//!
//! 1. one homography per view, board plane to pixels (normalised DLT, then LM on pixels);
//! 2. the closed form for `B = K^-T K^-1` from the homographies (Zhang section 3.1), with the
//!    skew fixed at zero (so `B12 = 0`), on pixels pre-scaled by the image size for conditioning;
//! 3. per-view `camera_from_board` from `K^-1 H`, projected onto the nearest rotation;
//! 4. the linear least-squares `k1, k2` of Zhang section 3.3 (the pinhole models; a fisheye
//!    starts from its model with no coefficients, as `cv::fisheye::calibrate` does);
//! 5. Levenberg-Marquardt over all intrinsics and every view's pose on the distorted pixel
//!    error, with the lens model exactly as [`PinholeCamera::distort_normalized`].
//!
//! Not for: detecting corners, rejecting outlier corners (every correspondence is trusted), or
//! boards seen at 90 degrees or more from the axis (the closed form starts from a pinhole).
//! Skew is always zero.
//!
//! # Conventions
//!
//! As in [`crate::geometry`]: OpenCV camera frame, pixel centres at integer coordinates,
//! metres. The board frame has the corners at `(x, y, 0)`. Rotations inside LM are rotation
//! vectors applied on the left of each view's initial rotation (never Euler angles).
//!
//! # Why k3 is fixed at zero by default
//!
//! With the board filling only part of the image in each of a handful of views, the sixth-order
//! term is nearly collinear with k1 and k2 over the observed radii: it absorbs noise, fits the
//! corners slightly better and extrapolates badly towards the image corners, where no board
//! was seen (in the tests, 10 views at 1 to 3 m: 12.7 px of distortion error in the image
//! corners with k3 estimated against 0.8 px with it fixed). Fixing it is common practice with
//! OpenCV (`CALIB_FIX_K3`) for the same reason. Estimate it ([`IntrinsicsOptions::estimate_k3`])
//! only for wide lenses and many views that reach the image corners.
//!
//! # What accuracy the views allow
//!
//! The estimate reaches the Cramer-Rao bound in the tests, so accuracy is set by the capture.
//! With a 9x6-corner, 50 mm board (40 x 25 cm) and 0.1 px corner noise on a 1920x1200,
//! fx = 1185 camera: 10 views at 1 to 3 m with tilts up to 45 degrees give a focal-length
//! standard deviation of about 0.3% (principal point about 2.5 px); 20 views at 0.5 to 1.2 m
//! tilted 25 to 45 degrees give about 0.03% (0.4 px). Close, tilted, image-filling views are
//! what pin the focal length down.

use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Point2, Point3, Translation3, UnitQuaternion, Vector2,
    Vector3,
};

use crate::calib::homography::{self, HomographyError};
use crate::calib::lm;
use crate::camera::{Intrinsics, LensModel, MAX_COEFFICIENTS, PinholeCamera};
use crate::geometry::{Pose3, nearest_rotation, rms};

/// One image of the board.
#[derive(Debug, Clone, PartialEq)]
pub struct IntrinsicsView {
    /// Board-plane coordinates of the detected corners, metres (the board frame's z = 0).
    pub object: Vec<Point2<f64>>,
    /// The matching raw (distorted) pixels, in the same order.
    pub pixels: Vec<Point2<f64>>,
}

/// Settings of [`calibrate_intrinsics_with`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct IntrinsicsOptions {
    /// The lens model to fit (default plumb_bob).
    pub model: LensModel,
    /// plumb_bob only: estimate the sixth-order radial term k3. Default: `false` (k3 fixed at
    /// 0; see the module documentation for why). The other models fit all their coefficients,
    /// as OpenCV's `CALIB_RATIONAL_MODEL` and `cv::fisheye::calibrate` do.
    pub estimate_k3: bool,
}

/// The result of a calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct IntrinsicsFit {
    pub intrinsics: Intrinsics,
    /// RMS pixel distance over all corners of all views (the points used in the fit).
    pub rms_px: f64,
    /// RMS pixel distance per view, in input order.
    pub per_view_rms_px: Vec<f64>,
    /// The board pose in each view, in input order.
    pub camera_from_board: Vec<Pose3>,
    /// Views that entered the fit. Every view is used; a view that cannot be is an error that
    /// names it, never silently dropped.
    pub views_used: usize,
}

/// Errors of intrinsic calibration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IntrinsicsError {
    #[error("intrinsic calibration needs at least {required} views, got {actual}")]
    TooFewViews { required: usize, actual: usize },
    #[error("image size {width}x{height} is not valid")]
    InvalidImageSize { width: u32, height: u32 },
    #[error("view {view}: {object} board points but {pixels} pixels")]
    LengthMismatch {
        view: usize,
        object: usize,
        pixels: usize,
    },
    #[error("view {view}: at least {required} corners are needed, got {actual}")]
    TooFewPoints {
        view: usize,
        required: usize,
        actual: usize,
    },
    #[error("view {view}: correspondence {index} is not finite")]
    NonFinite { view: usize, index: usize },
    #[error("view {view}: no homography from the board to the image")]
    DegenerateView {
        view: usize,
        #[source]
        source: HomographyError,
    },
    #[error("the views do not determine the intrinsics: {reason}")]
    Degenerate { reason: &'static str },
    #[error(
        "the views barely determine the {parameter}: {sd_per_px:.4} standard deviation per pixel \
         of noise (relative to the focal length), limit {limit}"
    )]
    Unobservable {
        parameter: &'static str,
        sd_per_px: f64,
        limit: f64,
    },
    #[error("the result is implausible: {reason} ({value:.3})")]
    Implausible { reason: &'static str, value: f64 },
    #[error("bundle adjustment did not converge ({termination}); RMS reprojection {rms_px:.3} px")]
    NotConverged { termination: String, rms_px: f64 },
}

/// The fewest views accepted. Two views determine a zero-skew K exactly (four constraints for
/// four unknowns), with no redundancy to average noise and nothing to check the fit against;
/// three is the least that over-determines it.
pub const MIN_VIEWS: usize = 3;
/// The fewest corners per view: a homography needs four.
pub const MIN_POINTS_PER_VIEW: usize = 4;

/// The slots of [`Intrinsics::distortion`] the fit estimates (the others stay 0): plumb_bob
/// k1 k2 p1 p2 (and k3 when asked), every coefficient of the other models. In the LM vector
/// they follow fx fy cx cy, in this order.
fn free_coefficients(options: &IntrinsicsOptions) -> Vec<usize> {
    match options.model {
        LensModel::PlumbBob if options.estimate_k3 => vec![0, 1, 2, 3, 4],
        LensModel::PlumbBob => vec![0, 1, 2, 3],
        m => (0..m.coefficient_count()).collect(),
    }
}

/// Calibrates with the default options (k3 fixed at 0). See [`calibrate_intrinsics_with`].
pub fn calibrate_intrinsics(
    width: u32,
    height: u32,
    views: &[IntrinsicsView],
) -> Result<IntrinsicsFit, IntrinsicsError> {
    calibrate_intrinsics_with(width, height, views, &IntrinsicsOptions::default())
}

/// Zhang's calibration of a `width` x `height` camera from at least three views of a planar
/// board, each with at least four corners.
///
/// Errors name the offending view where there is one. Views that do not constrain K (all
/// boards parallel, or the same view repeated) are [`IntrinsicsError::Degenerate`] or, where
/// the closed form still passes, [`IntrinsicsError::Unobservable`] after the fit; a result with
/// the principal point outside the image is [`IntrinsicsError::Implausible`]. None is returned
/// as if it were good.
pub fn calibrate_intrinsics_with(
    width: u32,
    height: u32,
    views: &[IntrinsicsView],
    options: &IntrinsicsOptions,
) -> Result<IntrinsicsFit, IntrinsicsError> {
    if width == 0 || height == 0 {
        return Err(IntrinsicsError::InvalidImageSize { width, height });
    }
    check_views(views)?;
    let (w, h) = (width as f64, height as f64);

    let homographies = views
        .iter()
        .enumerate()
        .map(|(view, v)| {
            view_homography(v).map_err(|source| IntrinsicsError::DegenerateView { view, source })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let k = closed_form_k(&homographies, w, h)?;
    let poses = homographies
        .iter()
        .map(|hm| pose_from_homography(&k, hm))
        .collect::<Option<Vec<_>>>()
        .ok_or(IntrinsicsError::Degenerate {
            reason: "a view's pose could not be recovered from its homography",
        })?;
    // Zhang's k1 k2 are the pinhole models' radial terms; a fisheye starts from its own
    // model with no coefficients (theta_d = theta), as cv::fisheye::calibrate does.
    let (k1, k2) = match options.model {
        LensModel::Equidistant => (0.0, 0.0),
        _ => radial_from_linear_fit(&k, &poses, views).unwrap_or((0.0, 0.0)),
    };
    let mut intrinsics0 = Intrinsics::with_model(
        k[(0, 0)],
        k[(1, 1)],
        k[(0, 2)],
        k[(1, 2)],
        options.model,
        &[],
    )
    .map_err(|_| IntrinsicsError::Degenerate {
        reason: "the closed form gave a focal length that is not positive",
    })?;
    intrinsics0.distortion[0] = k1;
    intrinsics0.distortion[1] = k2;
    bundle_adjust(width, height, views, intrinsics0, &poses, options)
}

fn check_views(views: &[IntrinsicsView]) -> Result<(), IntrinsicsError> {
    if views.len() < MIN_VIEWS {
        return Err(IntrinsicsError::TooFewViews {
            required: MIN_VIEWS,
            actual: views.len(),
        });
    }
    for (view, v) in views.iter().enumerate() {
        if v.object.len() != v.pixels.len() {
            return Err(IntrinsicsError::LengthMismatch {
                view,
                object: v.object.len(),
                pixels: v.pixels.len(),
            });
        }
        if v.object.len() < MIN_POINTS_PER_VIEW {
            return Err(IntrinsicsError::TooFewPoints {
                view,
                required: MIN_POINTS_PER_VIEW,
                actual: v.object.len(),
            });
        }
        let finite = |p: &Point2<f64>| p.x.is_finite() && p.y.is_finite();
        if let Some(index) = v
            .object
            .iter()
            .zip(&v.pixels)
            .position(|(o, p)| !(finite(o) && finite(p)))
        {
            return Err(IntrinsicsError::NonFinite { view, index });
        }
    }
    Ok(())
}

/// Board-to-pixel homography: normalised DLT, then LM on the pixel error where it helps.
fn view_homography(view: &IntrinsicsView) -> Result<Matrix3<f64>, HomographyError> {
    let h0 = homography::dlt(&view.object, &view.pixels)?;
    // The refinement only improves the start of the closed form; a failed one is not fatal.
    Ok(match homography::refine(&view.object, &view.pixels, &h0) {
        Ok((h, _)) if h.iter().all(|v| v.is_finite()) => h,
        _ => h0,
    })
}

/// The two rows `v12` and `v11 - v22` of Zhang's constraint on
/// `b = [B11, B22, B13, B23, B33]` (skew fixed at zero, so `B12 = 0` and its column dropped).
fn zhang_rows(h: &Matrix3<f64>) -> [[f64; 5]; 2] {
    let v = |i: usize, j: usize| {
        let (hi, hj) = (h.column(i), h.column(j));
        [
            hi[0] * hj[0],
            hi[1] * hj[1],
            hi[2] * hj[0] + hi[0] * hj[2],
            hi[2] * hj[1] + hi[1] * hj[2],
            hi[2] * hj[2],
        ]
    };
    let (v12, v11, v22) = (v(0, 1), v(0, 0), v(1, 1));
    [v12, std::array::from_fn(|k| v11[k] - v22[k])]
}

/// K from the homographies (Zhang section 3.1 and appendix B, zero skew).
///
/// The homographies are first expressed in pixels scaled by the image size and centred on the
/// image, so that the entries of `b` have similar magnitudes (with raw pixels they span about
/// twelve orders and the SVD loses the small ones).
fn closed_form_k(
    homographies: &[Matrix3<f64>],
    w: f64,
    h: f64,
) -> Result<Matrix3<f64>, IntrinsicsError> {
    let s = 0.5 * (w + h);
    let (cx0, cy0) = (0.5 * (w - 1.0), 0.5 * (h - 1.0));
    let scale = Matrix3::new(
        1.0 / s,
        0.0,
        -cx0 / s,
        0.0,
        1.0 / s,
        -cy0 / s,
        0.0,
        0.0,
        1.0,
    );
    let mut v = DMatrix::<f64>::zeros(2 * homographies.len(), 5);
    for (i, hm) in homographies.iter().enumerate() {
        let hn = scale * hm;
        // Unit norm per view, so that each view weighs the same.
        let hn = hn / hn.norm();
        for (r, row) in zhang_rows(&hn).iter().enumerate() {
            for (c, x) in row.iter().enumerate() {
                v[(2 * i + r, c)] = *x;
            }
        }
    }
    let degenerate = IntrinsicsError::Degenerate {
        reason: "the board orientations are too alike (parallel or repeated views)",
    };
    if !v.iter().all(|x| x.is_finite()) {
        return Err(degenerate);
    }
    let svd = v
        .try_svd(false, true, f64::EPSILON, 1000)
        .ok_or(degenerate.clone())?;
    let v_t = svd.v_t.as_ref().ok_or(degenerate.clone())?;
    let sv = &svd.singular_values;
    // Sorted descending. A second (near-)zero singular value leaves b undetermined: the views
    // add no independent constraints (for example every board parallel to the others).
    if sv[3] < 1e-9 * sv[0] {
        return Err(degenerate);
    }
    let mut b: Vec<f64> = v_t.row(4).iter().copied().collect();
    if b[0] < 0.0 {
        b.iter_mut().for_each(|x| *x = -*x);
    }
    let [b11, b22, b13, b23, b33] = [b[0], b[1], b[2], b[3], b[4]];
    let not_pd = IntrinsicsError::Degenerate {
        reason: "the closed-form B = K^-T K^-1 is not positive definite (too little perspective \
                 or too few distinct orientations)",
    };
    if !(b11 > 0.0 && b22 > 0.0) {
        return Err(not_pd);
    }
    let (cx, cy) = (-b13 / b11, -b23 / b22);
    let lambda = b33 - b13 * b13 / b11 - b23 * b23 / b22;
    // Negated comparisons here and below refuse NaN as well.
    if !lambda.gt(&0.0) {
        return Err(not_pd);
    }
    let (fx, fy) = ((lambda / b11).sqrt(), (lambda / b22).sqrt());
    let k_scaled = Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0);
    let k = scale.try_inverse().ok_or(not_pd.clone())? * k_scaled;
    if !k.iter().all(|x| x.is_finite()) {
        return Err(not_pd);
    }
    Ok(k)
}

/// `camera_from_board` from `K^-1 H = lambda [r1 r2 t]` (Zhang section 3.1), with the sign
/// that puts the board in front and the rotation projected onto SO(3).
fn pose_from_homography(k: &Matrix3<f64>, h: &Matrix3<f64>) -> Option<Pose3> {
    let a = k.try_inverse()? * h;
    let (a1, a2, a3) = (a.column(0), a.column(1), a.column(2));
    // The mean of the two column norms: with noise they differ slightly.
    let mut lambda = 2.0 / (a1.norm() + a2.norm());
    if a3[2] * lambda < 0.0 {
        lambda = -lambda;
    }
    let (r1, r2) = (a1 * lambda, a2 * lambda);
    let m = Matrix3::from_columns(&[r1, r2, r1.cross(&r2)]);
    if !m.iter().all(|x| x.is_finite()) || !lambda.is_finite() {
        return None;
    }
    let rotation = nearest_rotation(&m);
    Some(Isometry3::from_parts(
        Translation3::from(a3 * lambda),
        rotation,
    ))
}

/// Zhang section 3.3: `k1, k2` by linear least squares, given K and the poses (no distortion
/// yet), from `(u - cx) (k1 r^2 + k2 r^4) = u_observed - u_ideal` and likewise for v.
fn radial_from_linear_fit(
    k: &Matrix3<f64>,
    poses: &[Pose3],
    views: &[IntrinsicsView],
) -> Option<(f64, f64)> {
    let (fx, fy, cx, cy) = (k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)]);
    let mut ata = nalgebra::Matrix2::<f64>::zeros();
    let mut atb = Vector2::<f64>::zeros();
    for (pose, view) in poses.iter().zip(views) {
        for (o, uv) in view.object.iter().zip(&view.pixels) {
            let c = pose * Point3::new(o.x, o.y, 0.0);
            if c.z <= 1e-9 {
                return None;
            }
            let (x, y) = (c.x / c.z, c.y / c.z);
            let r2 = x * x + y * y;
            let (u, v) = (fx * x + cx, fy * y + cy);
            for (d, obs) in [(u - cx, uv.x - u), (v - cy, uv.y - v)] {
                let a = Vector2::new(d * r2, d * r2 * r2);
                ata += a * a.transpose();
                atb += a * obs;
            }
        }
    }
    let k12 = ata.try_inverse()? * atb;
    // A wild linear estimate (from a poor start) would only mislead LM.
    (k12.iter().all(|x| x.is_finite()) && k12.x.abs() < 1.0 && k12.y.abs() < 1.0)
        .then_some((k12.x, k12.y))
}

/// Number of intrinsic parameters in the LM vector.
fn intrinsic_count(options: &IntrinsicsOptions) -> usize {
    4 + free_coefficients(options).len()
}

fn intrinsics_from_params(x: &DVector<f64>, options: &IntrinsicsOptions) -> Intrinsics {
    let mut distortion = [0.0; MAX_COEFFICIENTS];
    for (k, slot) in free_coefficients(options).into_iter().enumerate() {
        distortion[slot] = x[4 + k];
    }
    Intrinsics {
        fx: x[0],
        fy: x[1],
        cx: x[2],
        cy: x[3],
        model: options.model,
        distortion,
    }
}

fn view_pose(x: &DVector<f64>, offset: usize, rotation0: &UnitQuaternion<f64>) -> Pose3 {
    Isometry3::from_parts(
        Translation3::new(x[offset + 3], x[offset + 4], x[offset + 5]),
        UnitQuaternion::from_scaled_axis(Vector3::new(x[offset], x[offset + 1], x[offset + 2]))
            * rotation0,
    )
}

/// LM over the intrinsics and all view poses, then the checks that keep garbage out.
///
/// The numeric Jacobian of [`lm::minimize`] is not where the time goes: about 90% is the
/// solver's dense QR of the full Jacobian (measured with perf; 10 views take about 100 ms, 20
/// views 400 ms, 30 views 850 ms on the 2-core development machine). A Jacobian that skips the
/// zero blocks gained nothing measurable; a normal-equations solver exploiting the block
/// structure would, if many-view sessions ever need it.
fn bundle_adjust(
    width: u32,
    height: u32,
    views: &[IntrinsicsView],
    intrinsics0: Intrinsics,
    poses0: &[Pose3],
    options: &IntrinsicsOptions,
) -> Result<IntrinsicsFit, IntrinsicsError> {
    let ni = intrinsic_count(options);
    let rotations0: Vec<UnitQuaternion<f64>> = poses0.iter().map(|p| p.rotation).collect();
    let mut x0 = vec![
        intrinsics0.fx,
        intrinsics0.fy,
        intrinsics0.cx,
        intrinsics0.cy,
    ];
    x0.extend(
        free_coefficients(options)
            .into_iter()
            .map(|slot| intrinsics0.distortion[slot]),
    );
    for pose in poses0 {
        let t = pose.translation.vector;
        x0.extend([0.0, 0.0, 0.0, t.x, t.y, t.z]);
    }
    let total_points: usize = views.iter().map(|v| v.object.len()).sum();
    let residuals = |x: &DVector<f64>| {
        let cam = PinholeCamera::new(width, height, intrinsics_from_params(x, options));
        let mut r = DVector::zeros(2 * total_points);
        let mut row = 0;
        for (i, view) in views.iter().enumerate() {
            let pose = view_pose(x, ni + 6 * i, &rotations0[i]);
            let rotation = pose.rotation.to_rotation_matrix();
            let t = pose.translation.vector;
            for (o, uv) in view.object.iter().zip(&view.pixels) {
                let c = rotation * Vector3::new(o.x, o.y, 0.0) + t;
                // A trial step that puts a corner behind the camera gets a huge but finite
                // residual, so LM rejects the step instead of aborting.
                let z = c.z.max(1e-6);
                let e = cam.pixel_from_normalized(&Vector2::new(c.x / z, c.y / z)) - uv;
                r[row] = e.x;
                r[row + 1] = e.y;
                row += 2;
            }
        }
        r
    };
    let report = lm::minimize(&residuals, DVector::from_vec(x0));
    let x = &report.params;
    let intrinsics = intrinsics_from_params(x, options);
    let cam = PinholeCamera::new(width, height, intrinsics);
    let camera_from_board: Vec<Pose3> = (0..views.len())
        .map(|i| view_pose(x, ni + 6 * i, &rotations0[i]))
        .collect();
    let mut per_view_rms_px = Vec::with_capacity(views.len());
    let mut all = Vec::with_capacity(total_points);
    for (pose, view) in camera_from_board.iter().zip(views) {
        let d: Vec<f64> = view
            .object
            .iter()
            .zip(&view.pixels)
            .map(
                |(o, uv)| match cam.project(&(pose * Point3::new(o.x, o.y, 0.0))) {
                    Some(p) => (p - uv).norm(),
                    None => f64::INFINITY,
                },
            )
            .collect();
        per_view_rms_px.push(rms(d.iter().copied()));
        all.extend(d);
    }
    let rms_px = rms(all.iter().copied());
    if !report.converged {
        return Err(IntrinsicsError::NotConverged {
            termination: report.termination,
            rms_px,
        });
    }
    check_plausible(&intrinsics, width, height, rms_px)?;
    check_observable(&lm::numeric_jacobian(&residuals, x), &intrinsics)?;
    Ok(IntrinsicsFit {
        intrinsics,
        rms_px,
        per_view_rms_px,
        camera_from_board,
        views_used: views.len(),
    })
}

fn check_plausible(
    intrinsics: &Intrinsics,
    width: u32,
    height: u32,
    rms_px: f64,
) -> Result<(), IntrinsicsError> {
    let implausible = |reason, value| Err(IntrinsicsError::Implausible { reason, value });
    if !rms_px.is_finite() {
        return implausible("a corner lies behind the camera in the fitted pose", rms_px);
    }
    if !intrinsics.fx.gt(&0.0) {
        return implausible("fx is not positive", intrinsics.fx);
    }
    if !intrinsics.fy.gt(&0.0) {
        return implausible("fy is not positive", intrinsics.fy);
    }
    // Pixel centres run from 0 to width - 1; the edges of the image are half a pixel further.
    if !(-0.5..=width as f64 - 0.5).contains(&intrinsics.cx) {
        return implausible("cx is outside the image", intrinsics.cx);
    }
    if !(-0.5..=height as f64 - 0.5).contains(&intrinsics.cy) {
        return implausible("cy is outside the image", intrinsics.cy);
    }
    if !intrinsics.distortion.iter().all(|d| d.is_finite()) {
        return implausible("a distortion coefficient is not finite", f64::NAN);
    }
    Ok(())
}

/// Refuses a fit whose focal length or principal point the views barely determine.
///
/// The first-order covariance of the estimate is `sigma^2 (J^T J)^-1`. Its intrinsic block for
/// a unit pixel noise (`sigma = 1 px`) measures how well the geometry of the views pins each
/// parameter down, whatever the actual noise (so it also works on exact data, where the
/// residual is zero). Relative to the focal length, per pixel of noise: the captures in the
/// tests give 0.2% to 4% (the 10 views at 1 to 3 m are the 4%); one view repeated with
/// independent noise, where it passes the closed form at all, gives 90% and more.
fn check_observable(j: &DMatrix<f64>, intrinsics: &Intrinsics) -> Result<(), IntrinsicsError> {
    let jtj = j.transpose() * j;
    let unobservable = IntrinsicsError::Degenerate {
        reason: "the intrinsics are not observable from these views (information matrix singular)",
    };
    let Some(cholesky) = jtj.cholesky() else {
        return Err(unobservable);
    };
    let cov = cholesky.inverse();
    // Limit: 1 px of noise moving the focal length, or the principal point, by a quarter of the
    // focal length. Far beyond any usable calibration, far below the degenerate cases; a
    // gross-error guard, not a quality gate (that is the caller's, from the capture's needs).
    let sd = |k: usize| cov[(k, k)].max(0.0).sqrt();
    let f = intrinsics.fx.min(intrinsics.fy);
    for (parameter, sd_per_px, limit) in [
        ("focal length", sd(0).max(sd(1)) / f, 0.25),
        ("principal point", sd(2).max(sd(3)) / f, 0.25),
    ] {
        if !sd_per_px.lt(&limit) {
            return Err(IntrinsicsError::Unobservable {
                parameter,
                sd_per_px,
                limit,
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation_error_deg;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn truth() -> PinholeCamera {
        PinholeCamera::new(
            1920,
            1200,
            Intrinsics::plumb_bob(
                1185.0,
                1187.5,
                955.3,
                603.1,
                [-0.12, 0.05, 0.0005, -0.0003, 0.0],
            ),
        )
    }

    /// Inner corners of a 9x6 checkerboard with 50 mm squares.
    fn board() -> Vec<Point2<f64>> {
        (0..6)
            .flat_map(|r| (0..9).map(move |c| Point2::new(0.05 * c as f64, 0.05 * r as f64)))
            .collect()
    }

    /// A random `camera_from_board` 1 to 3 m away, tilted up to 45 degrees, anywhere in the
    /// image with every corner at least 10 px inside it.
    fn random_view(rng: &mut ChaCha8Rng, cam: &PinholeCamera) -> (Pose3, Vec<Point2<f64>>) {
        random_view_in(rng, cam, (1.0, 3.0), (0.0, 45.0))
    }

    fn random_view_in(
        rng: &mut ChaCha8Rng,
        cam: &PinholeCamera,
        distance_m: (f64, f64),
        tilt_deg: (f64, f64),
    ) -> (Pose3, Vec<Point2<f64>>) {
        loop {
            let spin =
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rng.random_range(-3.1..3.1));
            let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let axis = nalgebra::Unit::new_normalize(Vector3::new(a.cos(), a.sin(), 0.0));
            let tilt = UnitQuaternion::from_axis_angle(
                &axis,
                rng.random_range(tilt_deg.0..tilt_deg.1).to_radians(),
            );
            let face = if rng.random_bool(0.5) {
                UnitQuaternion::identity()
            } else {
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
            };
            let rotation = tilt * face * spin;
            let dir = Vector3::new(
                rng.random_range(-0.75..0.75),
                rng.random_range(-0.48..0.48),
                1.0,
            );
            let centre = dir.normalize() * rng.random_range(distance_m.0..distance_m.1);
            let pose = Isometry3::from_parts(
                Translation3::from(centre - rotation * Vector3::new(0.2, 0.125, 0.0)),
                rotation,
            );
            let pixels: Option<Vec<_>> = board()
                .iter()
                .map(|o| {
                    cam.project(&(pose * Point3::new(o.x, o.y, 0.0)))
                        .filter(|uv| cam.contains(uv, 10.0))
                })
                .collect();
            if let Some(pixels) = pixels {
                return (pose, pixels);
            }
        }
    }

    fn make_views(seed: u64, count: usize, sigma_px: f64) -> (Vec<Pose3>, Vec<IntrinsicsView>) {
        make_views_in(seed, count, sigma_px, (1.0, 3.0), (0.0, 45.0))
    }

    fn make_views_in(
        seed: u64,
        count: usize,
        sigma_px: f64,
        distance_m: (f64, f64),
        tilt_deg: (f64, f64),
    ) -> (Vec<Pose3>, Vec<IntrinsicsView>) {
        make_views_of(&truth(), seed, count, sigma_px, distance_m, tilt_deg)
    }

    fn make_views_of(
        cam: &PinholeCamera,
        seed: u64,
        count: usize,
        sigma_px: f64,
        distance_m: (f64, f64),
        tilt_deg: (f64, f64),
    ) -> (Vec<Pose3>, Vec<IntrinsicsView>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, sigma_px.max(1e-300)).unwrap();
        (0..count)
            .map(|_| {
                let (pose, pixels) = random_view_in(&mut rng, cam, distance_m, tilt_deg);
                let pixels = pixels
                    .iter()
                    .map(|p| {
                        if sigma_px > 0.0 {
                            p + Vector2::new(noise.sample(&mut rng), noise.sample(&mut rng))
                        } else {
                            *p
                        }
                    })
                    .collect();
                (
                    pose,
                    IntrinsicsView {
                        object: board(),
                        pixels,
                    },
                )
            })
            .unzip()
    }

    /// A 1920x1200 fisheye (about 150 degrees across) and a rational-polynomial lens.
    fn truth_of(model: LensModel) -> PinholeCamera {
        let (f, d): (f64, &[f64]) = match model {
            LensModel::PlumbBob => return truth(),
            LensModel::RationalPolynomial => (
                1185.0,
                &[-0.35, 0.12, 0.0005, -0.0003, -0.01, -0.2, 0.05, 0.002],
            ),
            LensModel::Equidistant => (640.0, &[-0.013, 0.0031, -0.0012, 0.0002]),
        };
        PinholeCamera::new(
            1920,
            1200,
            Intrinsics::with_model(f, f * 1.002, 955.3, 603.1, model, d).unwrap(),
        )
    }

    #[test]
    fn every_lens_model_is_recovered_from_its_own_views() {
        // 20 close, tilted views with 0.1 px of corner noise, over three seeds: the focal
        // length within 0.1% (the target), the principal point within 2 px, and the
        // corners fitted to their noise (0.1 px a axis is an RMS distance of 0.141 px, less
        // the fitted parameters' share: a wrong model leaves more).
        for model in [
            LensModel::PlumbBob,
            LensModel::RationalPolynomial,
            LensModel::Equidistant,
        ] {
            let cam = truth_of(model);
            for seed in 1..=3 {
                let (_, views) = make_views_of(&cam, seed, 20, 0.1, (0.5, 1.2), (25.0, 45.0));
                let options = IntrinsicsOptions {
                    model,
                    ..IntrinsicsOptions::default()
                };
                let fit = calibrate_intrinsics_with(1920, 1200, &views, &options)
                    .unwrap_or_else(|e| panic!("{model:?} seed {seed}: {e}"));
                let (e, t) = (&fit.intrinsics, &cam.intrinsics);
                assert_eq!(e.model, model);
                let focal = ((e.fx - t.fx) / t.fx)
                    .abs()
                    .max(((e.fy - t.fy) / t.fy).abs());
                let pp = (e.cx - t.cx).hypot(e.cy - t.cy);
                assert!(
                    focal < 1e-3 && pp < 2.0 && fit.rms_px < 0.15,
                    "{model:?} seed {seed}: fx {:.3} vs {:.3} ({:.4}%), principal point {pp:.2} px, \
                     rms {:.3} px",
                    e.fx,
                    t.fx,
                    100.0 * focal,
                    fit.rms_px
                );
            }
        }
        // Fitting a fisheye's views with plumb_bob leaves twice the noise (0.28 against 0.14 px).
        let cam = truth_of(LensModel::Equidistant);
        let (_, views) = make_views_of(&cam, 1, 20, 0.1, (0.5, 1.2), (25.0, 45.0));
        let own = calibrate_intrinsics_with(
            1920,
            1200,
            &views,
            &IntrinsicsOptions {
                model: LensModel::Equidistant,
                ..IntrinsicsOptions::default()
            },
        )
        .unwrap();
        if let Ok(pinhole) = calibrate_intrinsics(1920, 1200, &views) {
            assert!(
                pinhole.rms_px > 1.5 * own.rms_px,
                "{} vs {}",
                pinhole.rms_px,
                own.rms_px
            );
        }
    }

    #[test]
    fn closed_form_is_exact_without_distortion() {
        // Zhang's closed form alone, on exact homographies of an undistorted camera.
        let mut cam = truth();
        cam.intrinsics.distortion = [0.0; 8];
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let homographies: Vec<Matrix3<f64>> = (0..4)
            .map(|_| {
                let (pose, pixels) = random_view(&mut rng, &cam);
                let h = view_homography(&IntrinsicsView {
                    object: board(),
                    pixels,
                })
                .unwrap();
                // Hand check against K [r1 r2 t] of the true pose, up to scale.
                let r = pose.rotation.to_rotation_matrix();
                let expected = cam.k_matrix()
                    * Matrix3::from_columns(&[
                        r.matrix().column(0).into_owned(),
                        r.matrix().column(1).into_owned(),
                        pose.translation.vector,
                    ]);
                let expected = homography::normalized(&expected);
                assert!((homography::normalized(&h) - expected).norm() / expected.norm() < 1e-9);
                h
            })
            .collect();
        let k = closed_form_k(&homographies, 1920.0, 1200.0).unwrap();
        assert!(
            (k - cam.k_matrix()).norm() < 1e-6,
            "{k} vs {}",
            cam.k_matrix()
        );
    }

    #[test]
    fn exact_data_is_recovered_nearly_exactly() {
        let (poses, views) = make_views(10, 10, 0.0);
        let fit = calibrate_intrinsics(1920, 1200, &views).unwrap();
        let (t, e) = (truth().intrinsics, fit.intrinsics);
        assert!(
            (e.fx - t.fx).abs() < 1e-6 && (e.fy - t.fy).abs() < 1e-6,
            "{e:?}"
        );
        assert!(
            (e.cx - t.cx).abs() < 1e-6 && (e.cy - t.cy).abs() < 1e-6,
            "{e:?}"
        );
        for k in 0..5 {
            assert!((e.distortion[k] - t.distortion[k]).abs() < 1e-9, "{e:?}");
        }
        assert!(fit.rms_px < 1e-7);
        assert_eq!(fit.views_used, 10);
        for (est, truth) in fit.camera_from_board.iter().zip(&poses) {
            assert!(rotation_error_deg(&est.rotation, &truth.rotation) < 1e-7);
            assert!((est.translation.vector - truth.translation.vector).norm() < 1e-9);
        }
    }

    /// First-order standard deviations of `fx fy cx cy k1 k2 p1 p2` at the truth for pixel
    /// noise `sigma_px`: `sigma^2 (J^T J)^-1`, J the Jacobian of all pixel residuals in the
    /// intrinsics and every view's pose. This is the Cramer-Rao bound no unbiased estimator
    /// beats; computed here from the camera model alone, independently of the code under test.
    fn predicted_sd(poses: &[Pose3], sigma_px: f64) -> [f64; 8] {
        let t = truth().intrinsics;
        let mut x0 = vec![t.fx, t.fy, t.cx, t.cy];
        x0.extend(&t.distortion[..4]);
        for p in poses {
            let v = p.translation.vector;
            x0.extend([0.0, 0.0, 0.0, v.x, v.y, v.z]);
        }
        let f = |x: &DVector<f64>| {
            let cam = PinholeCamera::new(
                1920,
                1200,
                intrinsics_from_params(x, &IntrinsicsOptions::default()),
            );
            let mut r = Vec::new();
            for (i, p) in poses.iter().enumerate() {
                let pose = view_pose(x, 8 + 6 * i, &p.rotation);
                for o in board() {
                    let uv = cam.project(&(pose * Point3::new(o.x, o.y, 0.0))).unwrap();
                    r.extend([uv.x, uv.y]);
                }
            }
            DVector::from_vec(r)
        };
        let j = lm::numeric_jacobian(&f, &DVector::from_vec(x0));
        let cov = (j.transpose() * &j).try_inverse().unwrap() * (sigma_px * sigma_px);
        std::array::from_fn(|k| cov[(k, k)].sqrt())
    }

    /// Largest pixel displacement between the true and the estimated distortion, both applied
    /// with the true K, over the observed pixels (where the data speaks) and over a grid of the
    /// whole image (which extrapolates into corners no board reached).
    fn distortion_error_px(est: &Intrinsics, views: &[IntrinsicsView]) -> (f64, f64) {
        let cam = truth();
        let mut e_cam = cam;
        e_cam.intrinsics.distortion = est.distortion;
        let error = |uv: &Point2<f64>| {
            let n = cam.normalized_from_pixel(uv).unwrap();
            (e_cam.pixel_from_normalized(&n) - uv).norm()
        };
        let observed = views
            .iter()
            .flat_map(|v| v.pixels.iter())
            .map(error)
            .fold(0.0, f64::max);
        let grid = (0..=24)
            .flat_map(|v| (0..=32).map(move |u| Point2::new(u as f64 * 59.97, v as f64 * 49.96)))
            .map(|uv| error(&uv))
            .fold(0.0, f64::max);
        (observed, grid)
    }

    /// Calibrates the views and checks every intrinsic against the truth, within 4 predicted
    /// standard deviations; returns the errors (fx, fy relative; cx, cy px; distortion px).
    fn check_against_bound(
        poses: &[Pose3],
        views: &[IntrinsicsView],
        sigma_px: f64,
        label: &str,
    ) -> [f64; 5] {
        let fit = calibrate_intrinsics(1920, 1200, views).unwrap();
        let (t, e) = (truth().intrinsics, fit.intrinsics);
        let sd = predicted_sd(poses, sigma_px);
        let mut est = vec![e.fx, e.fy, e.cx, e.cy];
        est.extend(&e.distortion[..4]);
        let mut tru = vec![t.fx, t.fy, t.cx, t.cy];
        tru.extend(&t.distortion[..4]);
        let z: Vec<f64> = (0..8).map(|k| (est[k] - tru[k]) / sd[k]).collect();
        let (distortion_px, distortion_grid_px) = distortion_error_px(&e, views);
        let errors = [
            e.fx / t.fx - 1.0,
            e.fy / t.fy - 1.0,
            e.cx - t.cx,
            e.cy - t.cy,
            distortion_px,
        ];
        println!(
            "{label}: fx {:+.3}% fy {:+.3}% (sd {:.3}%), cx {:+.2} cy {:+.2} px (sd {:.2} {:.2}), \
             distortion error {distortion_px:.3} px observed, {distortion_grid_px:.3} px whole image, rms {:.4} px, z {:?}",
            100.0 * errors[0],
            100.0 * errors[1],
            100.0 * sd[0] / t.fx,
            errors[2],
            errors[3],
            sd[2],
            sd[3],
            fit.rms_px,
            z.iter()
                .map(|v| (v * 10.0).round() / 10.0)
                .collect::<Vec<_>>(),
        );
        assert!(z.iter().all(|v| v.abs() < 4.0), "{label}: z {z:?}");
        // The fit reaches the noise: sigma sqrt(2) for 2D distances, less the fitted share of
        // the residuals (8 + 6 per view parameters).
        let m = 2.0 * (views.len() * 54) as f64;
        let expected_rms = sigma_px * (2.0 * (1.0 - (8.0 + 6.0 * views.len() as f64) / m)).sqrt();
        assert!(
            (fit.rms_px / expected_rms - 1.0).abs() < 0.1,
            "{label}: rms {}",
            fit.rms_px
        );
        assert_eq!(fit.per_view_rms_px.len(), views.len());
        // Board poses: a frontal board at 3 m has about 1 degree of tilt uncertainty.
        for (est, truth) in fit.camera_from_board.iter().zip(poses) {
            assert!(rotation_error_deg(&est.rotation, &truth.rotation) < 3.0);
            assert!((est.translation.vector - truth.translation.vector).norm() < 0.03);
        }
        errors
    }

    #[test]
    fn capture_of_the_brief_is_at_the_cramer_rao_bound() {
        // 10 views, 1 to 3 m, tilts up to 45 degrees, 0.1 px. The 40 x 25 cm board spans only
        // 160 to 470 px here, so the perspective that fixes the focal length is weak: the bound
        // is about 0.28% (3.3 px) for the focal length and 2.4 px for the principal point (mean
        // over 40 seeds), and no estimator meets 0.1% reliably. The test checks that this one
        // reaches the bound (every parameter within 4 sd) and the noise floor.
        for seed in [11, 12, 13, 14, 15] {
            let (poses, views) = make_views(seed, 10, 0.1);
            check_against_bound(&poses, &views, 0.1, &format!("brief capture, seed {seed}"));
        }
    }

    #[test]
    fn good_capture_meets_the_tight_target() {
        // 20 views, 0.5 to 1.2 m, tilts 25 to 45 degrees, 0.1 px: the bound is about 0.03% for
        // the focal length and 0.4 px for the principal point, so 0.1% and 1.5 px are 3.5 sd.
        for seed in [21, 22, 23] {
            let (poses, views) = make_views_in(seed, 20, 0.1, (0.5, 1.2), (25.0, 45.0));
            let e = check_against_bound(&poses, &views, 0.1, &format!("good capture, seed {seed}"));
            assert!(e[0].abs() < 1e-3 && e[1].abs() < 1e-3, "{e:?}");
            assert!(e[2].abs() < 1.5 && e[3].abs() < 1.5, "{e:?}");
            // Distortion displacement error at the observed corners: the coefficients are already
            // within 4 sd above; this bounds what they mean in pixels.
            assert!(e[4] < 0.5, "{e:?}");
        }
    }

    #[test]
    fn k3_can_be_estimated() {
        let options = IntrinsicsOptions {
            estimate_k3: true,
            ..IntrinsicsOptions::default()
        };
        let (_, views) = make_views(16, 10, 0.0);
        let fit = calibrate_intrinsics_with(1920, 1200, &views, &options).unwrap();
        let (t, e) = (truth().intrinsics, fit.intrinsics);
        assert!(
            (e.fx - t.fx).abs() < 1e-5 && e.distortion[4].abs() < 1e-7,
            "{e:?}"
        );
        // With noise, k3 trades off against k1, k2 and the focal length: same data, both ways.
        for (label, seed, count, distance_m, tilt_deg) in [
            ("brief", 17, 10, (1.0, 3.0), (0.0, 45.0)),
            ("good", 18, 20, (0.5, 1.2), (25.0, 45.0)),
        ] {
            let (_, views) = make_views_in(seed, count, 0.1, distance_m, tilt_deg);
            let with = calibrate_intrinsics_with(1920, 1200, &views, &options).unwrap();
            let without = calibrate_intrinsics(1920, 1200, &views).unwrap();
            let ef = |i: &Intrinsics| 100.0 * (i.fx / t.fx - 1.0);
            println!(
                "{label} capture: fx error {:+.3}% with k3 = {:+.4}, {:+.3}% with k3 = 0; \
                 distortion error {:.3} / {:.3} px (observed, whole image) vs {:.3} / {:.3} px",
                ef(&with.intrinsics),
                with.intrinsics.distortion[4],
                ef(&without.intrinsics),
                distortion_error_px(&with.intrinsics, &views).0,
                distortion_error_px(&with.intrinsics, &views).1,
                distortion_error_px(&without.intrinsics, &views).0,
                distortion_error_px(&without.intrinsics, &views).1,
            );
            assert!(with.rms_px <= without.rms_px + 1e-12);
            assert!(ef(&with.intrinsics).abs() < 1.0);
            // The reason k3 is fixed by default: it fits the observed corners at least as well
            // and extrapolates worse into the image corners no board reached.
            let (with_grid, without_grid) = (
                distortion_error_px(&with.intrinsics, &views).1,
                distortion_error_px(&without.intrinsics, &views).1,
            );
            assert!(
                with_grid > without_grid,
                "{label}: {with_grid} vs {without_grid}"
            );
        }
    }

    #[test]
    fn bad_input_is_an_error_naming_the_view() {
        let (_, mut v) = make_views(20, 4, 0.1);
        assert_eq!(
            calibrate_intrinsics(1920, 1200, &v[..2]),
            Err(IntrinsicsError::TooFewViews {
                required: 3,
                actual: 2
            })
        );
        assert_eq!(
            calibrate_intrinsics(0, 1200, &v),
            Err(IntrinsicsError::InvalidImageSize {
                width: 0,
                height: 1200
            })
        );
        let mut short = v.clone();
        short[2].object.truncate(3);
        short[2].pixels.truncate(3);
        assert_eq!(
            calibrate_intrinsics(1920, 1200, &short),
            Err(IntrinsicsError::TooFewPoints {
                view: 2,
                required: 4,
                actual: 3
            })
        );
        let mut mismatch = v.clone();
        mismatch[1].pixels.pop();
        assert_eq!(
            calibrate_intrinsics(1920, 1200, &mismatch),
            Err(IntrinsicsError::LengthMismatch {
                view: 1,
                object: 54,
                pixels: 53
            })
        );
        let mut collinear = v.clone();
        collinear[3].object = (0..54).map(|i| Point2::new(0.01 * i as f64, 0.0)).collect();
        assert!(matches!(
            calibrate_intrinsics(1920, 1200, &collinear),
            Err(IntrinsicsError::DegenerateView { view: 3, .. })
        ));
        v[3].pixels[7].x = f64::NAN;
        assert_eq!(
            calibrate_intrinsics(1920, 1200, &v),
            Err(IntrinsicsError::NonFinite { view: 3, index: 7 })
        );
    }

    #[test]
    fn repeated_or_parallel_views_are_degenerate() {
        // The same view three times, exact and with independent noise.
        for sigma_px in [0.0, 0.1] {
            let mut rng = ChaCha8Rng::seed_from_u64(30);
            let cam = truth();
            let (_, pixels) = random_view(&mut rng, &cam);
            let noise = Normal::new(0.0, 0.1).unwrap();
            let same: Vec<_> = (0..3)
                .map(|_| IntrinsicsView {
                    object: board(),
                    pixels: pixels
                        .iter()
                        .map(|p| {
                            p + Vector2::new(noise.sample(&mut rng), noise.sample(&mut rng))
                                * (sigma_px / 0.1)
                        })
                        .collect(),
                })
                .collect();
            let r = calibrate_intrinsics(1920, 1200, &same);
            println!("repeated view, {sigma_px} px: {r:?}");
            assert!(
                matches!(
                    r,
                    Err(IntrinsicsError::Degenerate { .. }
                        | IntrinsicsError::Unobservable { .. }
                        | IntrinsicsError::Implausible { .. })
                ),
                "{r:?}"
            );
        }
        // Parallel boards in different places (a pure translation between views).
        let cam = truth();
        let rotation = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.4);
        let parallel: Vec<_> = [(-0.3, -0.1, 1.5), (0.2, 0.1, 2.0), (0.0, -0.2, 1.2)]
            .iter()
            .map(|&(x, y, z)| {
                let pose = Isometry3::from_parts(Translation3::new(x, y, z), rotation);
                IntrinsicsView {
                    object: board(),
                    pixels: board()
                        .iter()
                        .map(|o| cam.project(&(pose * Point3::new(o.x, o.y, 0.0))).unwrap())
                        .collect(),
                }
            })
            .collect();
        let r = calibrate_intrinsics(1920, 1200, &parallel);
        println!("parallel views: {r:?}");
        assert!(
            matches!(
                r,
                Err(IntrinsicsError::Degenerate { .. } | IntrinsicsError::Unobservable { .. })
            ),
            "{r:?}"
        );
    }
}
