//! V-board calibration of 2D LiDARs to a camera (design.md section 4).
//!
//! Per pose and LiDAR, three correspondences: the left wing's end, the apex, the right wing's
//! end (scan plane, metres) to the pixels where the image shows the board's slanted edges and
//! fold at the heights the scan crossed them. Those heights come from the measured segment
//! lengths, `w(z) = length`; they are noisy, so they are refined jointly with the homography
//! (the projected apex must lie on the imaged fold, the projected ends on the imaged slanted
//! edges) with the lengths as priors. With intrinsics, the 6-DoF extrinsic follows from the
//! homography and is refined on point-on-plane constraints (every LiDAR point of a wing lies on
//! the wing's plane, whose pose the image gives), the apex on the fold and the ends on the
//! slanted edges.
//!
//! Every error figure the report gives for a fit is on poses left out of that fit
//! (leave-one-pose-out), except `train_rms_px`.

use nalgebra::{DVector, Matrix3, Point2, Point3, Vector2};
use rand::SeedableRng;
use serde::Serialize;

use crate::calib::extrinsic::{
    PoseRefinement, pose_from_homography, refine_plane_pose, refine_pose,
};
use crate::calib::homography::{self, HomographyError};
use crate::calib::lm;
use crate::camera::PinholeCamera;
use crate::geometry::{Pose3, PoseRecord, rms, rotation_error_deg};
use crate::vboard::image::ImageBoardDetection;
use crate::vboard::scan::ScanBoardDetection;
use crate::vboard::{VBoard, Wing};

/// Tunables of the calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VBoardCalibrationConfig {
    /// Fewest usable poses per LiDAR. Default 4 (12 correspondences; leave-one-out needs 3 to fit).
    pub min_poses: usize,
    /// RANSAC inlier threshold, pixels. Default 8.
    pub ransac_threshold_px: f64,
    /// Seed of the RANSAC sampler.
    pub seed: u64,
    /// Expected pixel noise of a correspondence, for weighting. Default 0.5.
    pub sigma_px: f64,
    /// A pose whose RMS residual after the fit exceeds this is dropped as an outlier. Default 5.
    pub max_pose_rms_px: f64,
}

impl Default for VBoardCalibrationConfig {
    fn default() -> Self {
        VBoardCalibrationConfig {
            min_poses: 4,
            ransac_threshold_px: 8.0,
            seed: 0,
            sigma_px: 0.5,
            max_pose_rms_px: 5.0,
        }
    }
}

/// Errors of the calibration itself (bad input data is reported by the caller).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibError {
    #[error("LiDAR `{lidar}`: only {actual} usable poses, at least {required} are needed")]
    TooFewPoses {
        lidar: String,
        required: usize,
        actual: usize,
    },
    #[error(
        "LiDAR `{lidar}`: the board poses are nearly collinear in the scan plane (they spread {spread_cm:.1} cm across the line \
         they lie on): place the board at different distances and bearings"
    )]
    NearlyCollinear { lidar: String, spread_cm: f64 },
    #[error("LiDAR `{lidar}`: {source}")]
    Homography {
        lidar: String,
        #[source]
        source: HomographyError,
    },
}

/// One pose as both sensors see it.
#[derive(Debug, Clone)]
pub struct PoseObservation<'a> {
    pub pose: usize,
    pub scan: ScanBoardDetection,
    pub image: &'a ImageBoardDetection,
}

/// The three correspondences of one pose.
#[derive(Debug, Clone)]
struct PoseCorrespondences<'a> {
    pose: usize,
    /// Left end, apex, right end in the scan plane.
    scan: [Point2<f64>; 3],
    /// Measured wing lengths (left, right) and their standard errors.
    lengths: [f64; 2],
    length_sigma: [f64; 2],
    /// Heights from the lengths alone: left edge, fold, right edge.
    z_measured: [f64; 3],
    image: &'a ImageBoardDetection,
    wing_points: [Vec<Point2<f64>>; 2],
}

/// The pixel (ideal or raw, as the image detection's) of correspondence `which` at height `z`.
fn board_pixel(image: &ImageBoardDetection, board: &VBoard, which: usize, z: f64) -> Point2<f64> {
    match which {
        0 => image.edge_pixel(board, Wing::Left, z),
        1 => image.fold_pixel(z),
        _ => image.edge_pixel(board, Wing::Right, z),
    }
}

impl<'a> PoseCorrespondences<'a> {
    fn new(obs: &PoseObservation<'a>, board: &VBoard) -> Self {
        let s = &obs.scan;
        let z_l = board.height_at_width(s.lengths_m[0]);
        let z_r = board.height_at_width(s.lengths_m[1]);
        PoseCorrespondences {
            pose: obs.pose,
            scan: [s.ends[0], s.apex, s.ends[1]],
            lengths: s.lengths_m,
            length_sigma: [s.end_std_m[0].max(0.001), s.end_std_m[1].max(0.001)],
            z_measured: [z_l, 0.5 * (z_l + z_r), z_r],
            image: obs.image,
            wing_points: s.wing_points.clone(),
        }
    }

    fn measured_pixels(&self, board: &VBoard) -> [Point2<f64>; 3] {
        [0, 1, 2].map(|k| board_pixel(self.image, board, k, self.z_measured[k]))
    }
}

/// Hartley conditioner for a point set (identity when the points coincide).
fn conditioner(points: &[Point2<f64>]) -> Matrix3<f64> {
    homography::conditioner(points).unwrap_or_else(Matrix3::identity)
}

/// The joint fit of a homography and the crossing heights of every pose.
struct JointFit {
    homography: Matrix3<f64>,
    /// Refined heights per pose (left edge, fold, right edge).
    heights: Vec<[f64; 3]>,
    /// Covariance of the 8 conditioned homography parameters.
    covariance: nalgebra::DMatrix<f64>,
    ts: Matrix3<f64>,
    td_inv: Matrix3<f64>,
}

impl JointFit {
    fn homography_from(&self, x: &[f64]) -> Matrix3<f64> {
        self.td_inv * homography::from_params(x) * self.ts
    }
}

fn fit_joint(
    poses: &[&PoseCorrespondences],
    board: &VBoard,
    initial: &Matrix3<f64>,
    sigma_px: f64,
) -> JointFit {
    let src: Vec<Point2<f64>> = poses.iter().flat_map(|p| p.scan).collect();
    let dst: Vec<Point2<f64>> = poses
        .iter()
        .flat_map(|p| p.measured_pixels(board))
        .collect();
    let ts = conditioner(&src);
    let td = conditioner(&dst);
    let (ts_inv, td_inv) = (
        ts.try_inverse().unwrap_or_default(),
        td.try_inverse().unwrap_or_default(),
    );
    let mut x0: Vec<f64> = homography::to_params(&(td * initial * ts_inv)).to_vec();
    for p in poses {
        x0.extend_from_slice(&p.z_measured);
    }
    let f = |x: &DVector<f64>| {
        let h = td_inv * homography::from_params(&x.as_slice()[..8]) * ts;
        let mut r = Vec::with_capacity(poses.len() * 8);
        for (i, p) in poses.iter().enumerate() {
            let z = &x.as_slice()[8 + 3 * i..8 + 3 * i + 3];
            for k in 0..3 {
                let e = homography::apply(&h, &p.scan[k]) - board_pixel(p.image, board, k, z[k]);
                r.push(e.x / sigma_px);
                r.push(e.y / sigma_px);
            }
            for (w, zk) in [(0usize, z[0]), (1, z[2])] {
                let predicted =
                    (Vector2::new(board.width_at(zk), zk) - Vector2::new(0.0, z[1])).norm();
                r.push((p.lengths[w] - predicted) / p.length_sigma[w]);
            }
        }
        DVector::from_vec(r)
    };
    let report = lm::minimize(&f, DVector::from_vec(x0));
    let j = lm::numeric_jacobian(&f, &report.params);
    let dof = j.nrows().saturating_sub(j.ncols()).max(1) as f64;
    let chi2 = (2.0 * report.cost / dof).max(1e-12);
    let covariance = (j.transpose() * &j)
        .try_inverse()
        .map(|c| c.view((0, 0), (8, 8)).into_owned() * chi2)
        .unwrap_or_else(|| nalgebra::DMatrix::from_element(8, 8, f64::INFINITY));
    let x = report.params.as_slice();
    let homography = homography::normalized(&(td_inv * homography::from_params(&x[..8]) * ts));
    let heights = (0..poses.len())
        .map(|i| [x[8 + 3 * i], x[9 + 3 * i], x[10 + 3 * i]])
        .collect();
    JointFit {
        homography,
        heights,
        covariance,
        ts,
        td_inv,
    }
}

/// The calibrated extrinsic of one LiDAR.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExtrinsicResult {
    pub translation_m: [f64; 3],
    pub quaternion_xyzw: [f64; 4],
    /// Pixel error of the extrinsic's projection on the correspondences it was fitted to.
    pub train_rms_px: f64,
    /// The same on each pose left out of the fit.
    pub heldout_rms_px: f64,
    /// One-sigma uncertainty of the rotation (about camera x, y, z), degrees.
    pub rotation_std_deg: [f64; 3],
    /// One-sigma uncertainty of the translation (camera x, y, z), centimetres.
    pub translation_std_cm: [f64; 3],
    #[serde(skip)]
    pub camera_from_lidar: Pose3,
}

/// Where another pose would help most.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PoseSuggestion {
    /// Position in the LiDAR frame.
    pub x_m: f64,
    pub y_m: f64,
    pub range_m: f64,
    /// Counter-clockwise from the LiDAR's forward axis (positive: to the left).
    pub bearing_deg: f64,
    /// Predicted one-sigma pixel error of the homography there now.
    pub predicted_std_px: f64,
    /// The median of that prediction over the usable area, for comparison.
    pub median_std_px: f64,
}

/// Comparison with the simulator's truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TruthComparison {
    pub rotation_error_deg: Option<f64>,
    pub translation_error_cm: Option<f64>,
    /// Fitted homography against the true projection on fresh scan-plane points, pixels.
    pub heldout_truth_rms_px: f64,
    /// The extrinsic's projection against the true projection on the same points.
    pub extrinsic_truth_rms_px: Option<f64>,
    pub fresh_points: usize,
}

/// The calibration of one LiDAR.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LidarCalibrationResult {
    pub name: String,
    pub poses_used: usize,
    /// Indices of the poses used.
    pub poses: Vec<usize>,
    pub correspondences: usize,
    /// Scan plane (x, y, 1) to pixels, row-major, last element 1 (see `ideal_pixels`).
    pub homography: [f64; 9],
    /// True when `homography` maps to ideal (undistorted) pixels; false: raw pixels.
    pub ideal_pixels: bool,
    pub train_rms_px: f64,
    pub heldout_rms_px: f64,
    /// Held-out RMS of each used pose, in the order of `poses`.
    pub heldout_per_pose_px: Vec<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub extrinsic: Option<ExtrinsicResult>,
    pub warnings: Vec<String>,
    pub suggestion: Option<PoseSuggestion>,
    /// Poses of this LiDAR dropped by the fit, with why.
    pub rejected: Vec<RejectedPose>,
    #[serde(skip)]
    pub homography_matrix: Matrix3<f64>,
    /// Sign of the homogeneous scale of points in front of the camera (the board's).
    #[serde(skip)]
    pub front_sign: f64,
    #[serde(skip)]
    pub camera: Option<PinholeCamera>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RejectedPose {
    pub pose: usize,
    pub reason: String,
}

impl LidarCalibrationResult {
    /// Raw image pixel of a scan-plane point through the calibrated homography; `None` for
    /// points behind the camera (a homography alone would mirror them into the image).
    pub fn pixel(&self, p: &Point2<f64>) -> Option<Point2<f64>> {
        let w = (self.homography_matrix * nalgebra::Vector3::new(p.x, p.y, 1.0)).z;
        if w * self.front_sign <= 1e-9 {
            return None;
        }
        let q = homography::apply(&self.homography_matrix, p);
        Some(match (&self.camera, self.ideal_pixels) {
            (Some(cam), true) => cam.pixel_from_ideal(&q),
            _ => q,
        })
    }

    /// Raw pixel of a scan-plane point through the extrinsic, when there is one.
    pub fn pixel_by_extrinsic(&self, p: &Point2<f64>) -> Option<Point2<f64>> {
        let (cam, ext) = (self.camera.as_ref()?, self.extrinsic.as_ref()?);
        cam.project(&(ext.camera_from_lidar * Point3::new(p.x, p.y, 0.0)))
    }
}

fn to_raw(camera: Option<&PinholeCamera>, p: &Point2<f64>) -> Point2<f64> {
    camera.map(|c| c.pixel_from_ideal(p)).unwrap_or(*p)
}

/// Residuals of the extrinsic on the poses given: wing points on wing planes, apex on the
/// fold, ends on the slanted edges (metres, whitened by their expected noise).
fn extrinsic_residuals(
    camera_from_lidar: &Pose3,
    poses: &[(&PoseCorrespondences, [Pose3; 2])],
    board: &VBoard,
) -> DVector<f64> {
    const SIGMA_PLANE_M: f64 = 0.005;
    const SIGMA_APEX_M: f64 = 0.002;
    let mut r = Vec::new();
    for (p, camera_from_wing) in poses {
        let wing_from_lidar = [
            camera_from_wing[0].inverse() * camera_from_lidar,
            camera_from_wing[1].inverse() * camera_from_lidar,
        ];
        for w in 0..2 {
            let pts = &p.wing_points[w];
            let step = (pts.len() / 40).max(1);
            // Spread the weight of a wing over its points: each pose counts alike.
            let weight = (40.0 / pts.len().clamp(1, 40) as f64).sqrt().min(1.0);
            for q in pts.iter().step_by(step) {
                let c = wing_from_lidar[w] * Point3::new(q.x, q.y, 0.0);
                r.push(weight * c.z / SIGMA_PLANE_M);
            }
            let apex = wing_from_lidar[w] * Point3::new(p.scan[1].x, p.scan[1].y, 0.0);
            r.push(apex.x / (SIGMA_APEX_M * std::f64::consts::SQRT_2));
            let end = wing_from_lidar[w] * Point3::new(p.scan[2 * w].x, p.scan[2 * w].y, 0.0);
            r.push((end.x - board.width_at(end.y)) / p.length_sigma[w].max(0.002));
        }
    }
    DVector::from_vec(r)
}

fn refine_extrinsic(
    initial: &Pose3,
    poses: &[(&PoseCorrespondences, [Pose3; 2])],
    board: &VBoard,
) -> PoseRefinement {
    refine_pose(initial, &|pose: &Pose3| {
        extrinsic_residuals(pose, poses, board)
    })
}

/// Calibrates one LiDAR from its pose observations.
pub fn calibrate_lidar(
    name: &str,
    observations: &[PoseObservation],
    board: &VBoard,
    camera: Option<&PinholeCamera>,
    cfg: &VBoardCalibrationConfig,
) -> Result<LidarCalibrationResult, CalibError> {
    let too_few = |actual| CalibError::TooFewPoses {
        lidar: name.into(),
        required: cfg.min_poses,
        actual,
    };
    if observations.len() < cfg.min_poses {
        return Err(too_few(observations.len()));
    }
    let all: Vec<PoseCorrespondences> = observations
        .iter()
        .map(|o| PoseCorrespondences::new(o, board))
        .collect();

    // Collinear poses leave the homography undetermined across the line they lie on.
    let apexes: Vec<Point2<f64>> = all.iter().map(|p| p.scan[1]).collect();
    let spread = minor_spread(&apexes);
    if spread < 0.05 {
        return Err(CalibError::NearlyCollinear {
            lidar: name.into(),
            spread_cm: spread * 100.0,
        });
    }

    // RANSAC over all correspondences; a pose with any outlier is dropped.
    let src: Vec<Point2<f64>> = all.iter().flat_map(|p| p.scan).collect();
    let dst: Vec<Point2<f64>> = all.iter().flat_map(|p| p.measured_pixels(board)).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
    let ransac = homography::ransac(&src, &dst, cfg.ransac_threshold_px, 500, &mut rng).map_err(
        |source| CalibError::Homography {
            lidar: name.into(),
            source,
        },
    )?;
    let mut rejected = Vec::new();
    let mut used: Vec<&PoseCorrespondences> = Vec::new();
    for (i, p) in all.iter().enumerate() {
        if ransac.inliers[3 * i..3 * i + 3].iter().all(|x| *x) {
            used.push(p);
        } else {
            rejected.push(RejectedPose {
                pose: p.pose,
                reason: "a correspondence is a RANSAC outlier".into(),
            });
        }
    }
    if used.len() < cfg.min_poses {
        return Err(too_few(used.len()));
    }
    let mut fit = fit_joint(&used, board, &ransac.homography, cfg.sigma_px);
    // Drop poses the joint fit cannot explain, once.
    let pose_rms = |fit: &JointFit, i: usize, p: &PoseCorrespondences| {
        rms((0..3).map(|k| {
            (homography::apply(&fit.homography, &p.scan[k])
                - board_pixel(p.image, board, k, fit.heights[i][k]))
            .norm()
        }))
    };
    let bad: Vec<usize> = (0..used.len())
        .filter(|&i| pose_rms(&fit, i, used[i]) > cfg.max_pose_rms_px)
        .collect();
    if !bad.is_empty() {
        for &i in bad.iter().rev() {
            rejected.push(RejectedPose {
                pose: used[i].pose,
                reason: format!(
                    "residual {:.1} px after the fit",
                    pose_rms(&fit, i, used[i])
                ),
            });
            used.remove(i);
        }
        if used.len() < cfg.min_poses {
            return Err(too_few(used.len()));
        }
        fit = fit_joint(&used, board, &fit.homography, cfg.sigma_px);
    }
    let h = fit.homography;

    // Train and held-out errors, both against the measured correspondences (heights from the
    // segment lengths alone), in raw pixels.
    let errors_of = |h: &Matrix3<f64>, p: &PoseCorrespondences| -> Vec<f64> {
        let measured = p.measured_pixels(board);
        (0..3)
            .map(|k| {
                (to_raw(camera, &homography::apply(h, &p.scan[k])) - to_raw(camera, &measured[k]))
                    .norm()
            })
            .collect()
    };
    let train_rms = rms(used.iter().flat_map(|p| errors_of(&h, p)));
    let mut heldout_all = Vec::new();
    let mut heldout_per_pose = Vec::new();
    for i in 0..used.len() {
        let others: Vec<&PoseCorrespondences> = used
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .map(|(_, p)| *p)
            .collect();
        let loo = fit_joint(&others, board, &h, cfg.sigma_px);
        let e = errors_of(&loo.homography, used[i]);
        heldout_per_pose.push(rms(e.iter().copied()));
        heldout_all.extend(e);
    }
    let heldout_rms = rms(heldout_all);

    // Extrinsic, with intrinsics.
    let extrinsic = camera.and_then(|cam| {
        let k = cam.k_matrix();
        let with_wings: Vec<(&PoseCorrespondences, [Pose3; 2])> = used
            .iter()
            .filter_map(|p| {
                let mut poses = [Pose3::identity(); 2];
                for w in 0..2 {
                    let wing = &p.image.wings[w];
                    let init = pose_from_homography(&wing.homography, &k, &Point2::new(0.3, 0.4))?;
                    let refined =
                        refine_plane_pose(&k, &board.wing_corners(), &wing.corners, &init);
                    // Wing frame: x along the wing, y up the fold, z its normal.
                    poses[w] = refined.pose;
                }
                Some((*p, poses))
            })
            .collect();
        let init = pose_from_homography(&h, &k, &used[0].scan[1])?;
        let full = refine_extrinsic(&init, &with_wings, board);
        let project = |pose: &Pose3, p: &PoseCorrespondences| -> Vec<f64> {
            let measured = p.measured_pixels(board);
            (0..3)
                .filter_map(|kk| {
                    let uv = cam.project(&(pose * Point3::new(p.scan[kk].x, p.scan[kk].y, 0.0)))?;
                    Some((uv - cam.pixel_from_ideal(&measured[kk])).norm())
                })
                .collect()
        };
        let train = rms(with_wings.iter().flat_map(|(p, _)| project(&full.pose, p)));
        let mut held = Vec::new();
        for i in 0..with_wings.len() {
            let others: Vec<_> = with_wings
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, x)| *x)
                .collect();
            let loo = refine_extrinsic(&full.pose, &others, board);
            held.extend(project(&loo.pose, with_wings[i].0));
        }
        let c = &full.covariance;
        let rec = PoseRecord::from(&full.pose);
        Some(ExtrinsicResult {
            translation_m: rec.translation_m,
            quaternion_xyzw: rec.quaternion_xyzw,
            train_rms_px: train,
            heldout_rms_px: rms(held),
            rotation_std_deg: [0, 1, 2].map(|i| c[(i, i)].max(0.0).sqrt().to_degrees()),
            translation_std_cm: [3, 4, 5].map(|i| c[(i, i)].max(0.0).sqrt() * 100.0),
            camera_from_lidar: full.pose,
        })
    });

    let mut warnings = spread_warnings(&apexes);
    let suggestion = suggest_pose(&fit, camera, &apexes);
    if let Some(s) = &suggestion
        && s.predicted_std_px > 0.3
        && s.predicted_std_px > 2.0 * s.median_std_px
    {
        warnings.push(format!(
            "the fit is weakly constrained near range {:.1} m, bearing {:+.0} deg (predicted error {:.2} px there, {:.2} px typical): \
             another pose there would help most",
            s.range_m, s.bearing_deg, s.predicted_std_px, s.median_std_px
        ));
    }
    if let Some(e) = &extrinsic {
        let worst_rot = e.rotation_std_deg.iter().cloned().fold(0.0, f64::max);
        let worst_trans = e.translation_std_cm.iter().cloned().fold(0.0, f64::max);
        if worst_rot > 0.1 || worst_trans > 0.5 {
            warnings.push(format!(
                "the extrinsic is weakly constrained (one sigma up to {worst_rot:.2} deg, {worst_trans:.2} cm): add poses at other distances and bearings"
            ));
        }
    }
    if used.len() < 10 {
        warnings.push(format!(
            "only {} poses: 10-20 well-spread poses give a low error",
            used.len()
        ));
    }
    let hn = homography::normalized(&h);
    Ok(LidarCalibrationResult {
        name: name.into(),
        poses_used: used.len(),
        poses: used.iter().map(|p| p.pose).collect(),
        correspondences: 3 * used.len(),
        homography: homography::to_row_major(&hn),
        ideal_pixels: camera.is_some(),
        train_rms_px: train_rms,
        heldout_rms_px: heldout_rms,
        heldout_per_pose_px: heldout_per_pose,
        extrinsic,
        warnings,
        suggestion,
        rejected,
        homography_matrix: hn,
        front_sign: (hn * nalgebra::Vector3::new(used[0].scan[1].x, used[0].scan[1].y, 1.0))
            .z
            .signum(),
        camera: camera.copied(),
    })
}

/// Standard deviation of points across their principal direction.
fn minor_spread(points: &[Point2<f64>]) -> f64 {
    principal_axes(points)
        .map(|(_, minor, _)| minor)
        .unwrap_or(0.0)
}

/// (major std, minor std, major direction) of a point set.
fn principal_axes(points: &[Point2<f64>]) -> Option<(f64, f64, Vector2<f64>)> {
    if points.len() < 2 {
        return None;
    }
    let n = points.len() as f64;
    let c = points.iter().fold(Vector2::zeros(), |a, p| a + p.coords) / n;
    let mut m = nalgebra::Matrix2::zeros();
    for p in points {
        let d = p.coords - c;
        m += d * d.transpose() / n;
    }
    let e = m.symmetric_eigen();
    let (imax, imin) = if e.eigenvalues[0] >= e.eigenvalues[1] {
        (0, 1)
    } else {
        (1, 0)
    };
    Some((
        e.eigenvalues[imax].max(0.0).sqrt(),
        e.eigenvalues[imin].max(0.0).sqrt(),
        e.eigenvectors.column(imax).into_owned(),
    ))
}

fn spread_warnings(apexes: &[Point2<f64>]) -> Vec<String> {
    let mut w = Vec::new();
    if let Some((major, minor, dir)) = principal_axes(apexes)
        && minor < 0.25
    {
        let along = dir.y.atan2(dir.x).to_degrees();
        w.push(format!(
            "the poses spread only {:.0} cm across their main direction (which points {along:+.0} deg from the LiDAR's x axis, \
             spread {:.0} cm): add poses off that line",
            minor * 100.0,
            major * 100.0
        ));
    }
    let ranges: Vec<f64> = apexes.iter().map(|p| p.coords.norm()).collect();
    let (rmin, rmax) = ranges
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), r| (a.min(*r), b.max(*r)));
    if rmax - rmin < 0.6 {
        w.push(format!(
            "all poses are {rmin:.1}-{rmax:.1} m away: add poses nearer and farther"
        ));
    }
    w
}

/// The candidate board position where the homography is least certain.
fn suggest_pose(
    fit: &JointFit,
    camera: Option<&PinholeCamera>,
    apexes: &[Point2<f64>],
) -> Option<PoseSuggestion> {
    let x0: Vec<f64> = homography::to_params(
        &(fit.td_inv.try_inverse()? * fit.homography * fit.ts.try_inverse()?),
    )
    .to_vec();
    let (width, height) = camera
        .map(|c| (c.width as f64, c.height as f64))
        .unwrap_or((f64::MAX, f64::MAX));
    // Candidates where a board can stand: no nearer than the nearest pose (closer, the board
    // would not fit in the image), a little beyond the farthest, well inside the image.
    let rmin = apexes
        .iter()
        .map(|p| p.coords.norm())
        .fold(f64::MAX, f64::min);
    let rmax = apexes.iter().map(|p| p.coords.norm()).fold(0.0, f64::max) + 0.5;
    let mut candidates = Vec::new();
    let mut r = rmin;
    while r <= rmax {
        for b in (-30..=30).step_by(5) {
            let bearing = (b as f64).to_radians();
            let q = Point2::new(r * bearing.cos(), r * bearing.sin());
            let uv = homography::apply(&fit.homography, &q);
            let (m_u, m_v) = (0.15 * width.min(1e6), 0.1 * height.min(1e6));
            if !(uv.x >= m_u && uv.y >= m_v && uv.x < width - m_u && uv.y < height - m_v) {
                continue;
            }
            // Pixel Jacobian with respect to the 8 parameters, then J C J^T.
            let mut j = nalgebra::DMatrix::zeros(2, 8);
            for k in 0..8 {
                let mut xp = x0.clone();
                let h = 1e-6 * x0[k].abs().max(1e-3);
                xp[k] += h;
                let d = (homography::apply(&fit.homography_from(&xp), &q) - uv) / h;
                j[(0, k)] = d.x;
                j[(1, k)] = d.y;
            }
            let cov = &j * &fit.covariance * j.transpose();
            let std = (cov[(0, 0)] + cov[(1, 1)]).max(0.0).sqrt();
            if std.is_finite() {
                candidates.push((q, std));
            }
        }
        r += 0.25;
    }
    let median = crate::geometry::median(&candidates.iter().map(|c| c.1).collect::<Vec<_>>())?;
    let (q, std) = candidates
        .iter()
        .copied()
        .max_by(|a, b| a.1.total_cmp(&b.1))?;
    Some(PoseSuggestion {
        x_m: q.x,
        y_m: q.y,
        range_m: q.coords.norm(),
        bearing_deg: q.y.atan2(q.x).to_degrees(),
        predicted_std_px: std,
        median_std_px: median,
    })
}

/// Compares a result with the truth: `true_pixel` gives the true raw pixel of a scan-plane
/// point, `camera_from_lidar` the true extrinsic. Fresh points are drawn (seeded) over the
/// range and bearing the used poses span.
pub fn compare_with_truth(
    result: &LidarCalibrationResult,
    used_scan_points: &[Point2<f64>],
    true_pixel: &dyn Fn(&Point2<f64>) -> Option<Point2<f64>>,
    true_camera_from_lidar: Option<&Pose3>,
    image_size: (u32, u32),
    seed: u64,
) -> TruthComparison {
    use rand::Rng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let ranges: Vec<f64> = used_scan_points.iter().map(|p| p.coords.norm()).collect();
    let bearings: Vec<f64> = used_scan_points.iter().map(|p| p.y.atan2(p.x)).collect();
    let (rmin, rmax) = ranges
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), r| (a.min(*r), b.max(*r)));
    let (bmin, bmax) = bearings
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), r| (a.min(*r), b.max(*r)));
    let mut h_err = Vec::new();
    let mut e_err = Vec::new();
    for _ in 0..2000 {
        if h_err.len() >= 500 {
            break;
        }
        let (r, b) = (rng.random_range(rmin..=rmax), rng.random_range(bmin..=bmax));
        let q = Point2::new(r * b.cos(), r * b.sin());
        let Some(t) = true_pixel(&q) else { continue };
        if !(t.x >= 0.0 && t.y >= 0.0 && t.x < image_size.0 as f64 && t.y < image_size.1 as f64) {
            continue;
        }
        let Some(uv) = result.pixel(&q) else { continue };
        h_err.push((uv - t).norm());
        if let Some(uv) = result.pixel_by_extrinsic(&q) {
            e_err.push((uv - t).norm());
        }
    }
    let (rot, trans) = match (true_camera_from_lidar, &result.extrinsic) {
        (Some(t), Some(e)) => (
            Some(rotation_error_deg(
                &e.camera_from_lidar.rotation,
                &t.rotation,
            )),
            Some((e.camera_from_lidar.translation.vector - t.translation.vector).norm() * 100.0),
        ),
        _ => (None, None),
    };
    TruthComparison {
        rotation_error_deg: rot,
        translation_error_cm: trans,
        heldout_truth_rms_px: rms(h_err.iter().copied()),
        extrinsic_truth_rms_px: (!e_err.is_empty()).then(|| rms(e_err.iter().copied())),
        fresh_points: h_err.len(),
    }
}
