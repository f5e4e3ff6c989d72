//! Calibrating a whole V-board session: load each pose, detect the board in the image and in
//! every LiDAR's scans, calibrate each LiDAR, compare with the truth when the session has one,
//! and compute the proportion-factor geometry for each pair of LiDARs.

use std::path::Path;

use nalgebra::{Point2, Point3};
use serde::Serialize;

use crate::calib::vboard::{
    CalibError, LidarCalibrationResult, PoseObservation, TruthComparison, VBoardCalibrationConfig,
    calibrate_lidar, compare_with_truth,
};
use crate::camera::PinholeCamera;
use crate::geometry::{Pose3, PoseRecord};
use crate::rig::{LidarCalibration, Rig, RigError};
use crate::session::{PoseData, Session, SessionError, VBoardTruth};
use crate::vboard::image::{ImageDetectorConfig, detect_in_image};
use crate::vboard::scan::{ScanDetectorConfig, detect_in_scans};

/// Errors of a session calibration.
#[derive(Debug, thiserror::Error)]
pub enum SessionCalibrationError {
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error(transparent)]
    Rig(#[from] RigError),
    #[error("the rig has no [vboard] table: the board's geometry is needed")]
    NoBoard,
    #[error(transparent)]
    Calib(#[from] CalibError),
    #[error(
        "only {usable} usable poses, at least {needed} are needed ({} of {total} skipped):\n{details}", total - usable
    )]
    TooFewPoses {
        usable: usize,
        total: usize,
        needed: usize,
        details: String,
    },
    #[error("{lidars} of the session's LiDARs could not be calibrated:\n{details}{skipped}")]
    Failed {
        lidars: usize,
        details: String,
        /// Why each pose left out was left out (empty when none was), so that "0 usable
        /// poses" comes with its causes.
        skipped: String,
    },
}

/// A pose left out, and why.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SkippedPose {
    pub pose: usize,
    /// The sensor in which the board was not found (a LiDAR or the camera).
    pub sensor: String,
    /// The image that could not be read or has the wrong size, when that is why.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image: Option<std::path::PathBuf>,
    pub reason: String,
}

/// One LiDAR's calibration with, when there is a truth file, its errors against it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LidarReport {
    #[serde(flatten)]
    pub result: LidarCalibrationResult,
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub truth: Option<TruthComparison>,
}

/// Proportion factor (metres per pixel) of a pair of LiDARs at one place.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProportionSample {
    /// Where, from the camera's foot on the floor.
    pub range_m: f64,
    pub bearing_deg: f64,
    /// Height between the two scan planes used here: the calibrated planes' when both LiDARs
    /// have an extrinsic, else the rig's mounting heights'.
    pub height_difference_m: f64,
    pub u_px: f64,
    pub v_lower_px: f64,
    pub v_upper_px: f64,
    pub metres_per_px: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub metres_per_px_true: Option<f64>,
}

/// The proportion-factor geometry of a pair: `k = (h_upper - h_lower) / (v_lower - v_upper)`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProportionFactor {
    pub lower: String,
    pub upper: String,
    pub height_difference_m: f64,
    pub samples: Vec<ProportionSample>,
}

/// Everything a session calibration found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VBoardReport {
    pub camera: String,
    pub poses_total: usize,
    pub lidars: Vec<LidarReport>,
    pub skipped: Vec<SkippedPose>,
    pub proportion_factor: Vec<ProportionFactor>,
    /// LiDARs that could not be calibrated, with why (the others still are).
    pub failed: Vec<SkippedPose>,
}

/// What a calibration needs from each loaded pose, kept for overlays.
pub struct LoadedPose {
    pub index: usize,
    pub image: image::RgbImage,
    /// Scan points per LiDAR (all scans of the pose), in the LiDAR frame.
    pub scan_points: Vec<(String, Vec<Point2<f64>>)>,
}

/// Calibrates every LiDAR of `session` against its camera. Returns the report and the poses.
pub fn calibrate_session(
    session: &Session,
    rig: &Rig,
    rig_path: &Path,
    cfg: &VBoardCalibrationConfig,
) -> Result<(VBoardReport, Vec<LoadedPose>), SessionCalibrationError> {
    let poses = PoseSource {
        camera: &session.manifest.camera,
        lidars: &session.manifest.lidars,
        count: session.manifest.poses.len(),
        load: &mut |i| session.load_pose(i),
        truth: session.truth.as_ref(),
    };
    calibrate_poses(poses, rig, rig_path, cfg)
}

/// Where a calibration's poses come from: a session on disk, or poses taken from a log.
pub struct PoseSource<'a> {
    pub camera: &'a str,
    pub lidars: &'a [String],
    pub count: usize,
    /// Loads the `i`-th pose (`i < count`).
    pub load: &'a mut dyn FnMut(usize) -> Result<PoseData, SessionError>,
    pub truth: Option<&'a VBoardTruth>,
}

/// Calibrates every LiDAR of `poses` against its camera, as [`calibrate_session`] does.
pub fn calibrate_poses(
    poses: PoseSource<'_>,
    rig: &Rig,
    rig_path: &Path,
    cfg: &VBoardCalibrationConfig,
) -> Result<(VBoardReport, Vec<LoadedPose>), SessionCalibrationError> {
    let PoseSource {
        camera: camera_name,
        lidars: lidar_names,
        count,
        load,
        truth: session_truth,
    } = poses;
    let board = rig
        .vboard
        .as_ref()
        .ok_or(SessionCalibrationError::NoBoard)?;
    let cam_spec = rig.camera(camera_name, rig_path)?;
    for name in lidar_names {
        rig.lidar(name, rig_path)?;
    }
    let camera: Option<PinholeCamera> = cam_spec.model();
    let mut skipped = Vec::new();
    let mut images = Vec::new();
    let mut scans_by_lidar: Vec<Vec<(usize, crate::vboard::scan::ScanBoardDetection)>> =
        vec![Vec::new(); lidar_names.len()];
    let mut loaded = Vec::new();
    // One bad view costs one view: a pose that cannot be read, or whose image is not the
    // camera's size, is skipped and named; the calibration goes on if enough remain.
    let mut unusable = 0usize;
    for i in 0..count {
        let pose = match load(i) {
            Ok(p) => p,
            Err(SessionError::PoseUnreadable { pose, image, error }) => {
                unusable += 1;
                skipped.push(SkippedPose {
                    pose,
                    sensor: if image.is_some() {
                        camera_name.to_string()
                    } else {
                        "scans".to_string()
                    },
                    image,
                    reason: error.to_string(),
                });
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        let (w, h) = pose.image.dimensions();
        if (w, h) != (cam_spec.width, cam_spec.height) {
            unusable += 1;
            skipped.push(SkippedPose {
                pose: pose.index,
                sensor: camera_name.to_string(),
                image: None,
                reason: format!(
                    "the image is {w}x{h} but camera `{camera_name}` in the rig is {}x{}",
                    cam_spec.width, cam_spec.height
                ),
            });
            continue;
        }
        match detect_in_image(
            &pose.image,
            board,
            camera.as_ref(),
            &ImageDetectorConfig {
                tone_curve: cam_spec.tone_curve.unwrap_or_default(),
                ..ImageDetectorConfig::default()
            },
        ) {
            Ok(d) => images.push((pose.index, d)),
            Err(e) => skipped.push(SkippedPose {
                pose: pose.index,
                sensor: camera_name.to_string(),
                image: None,
                reason: e.to_string(),
            }),
        }
        let mut points = Vec::new();
        for (l, name) in lidar_names.iter().enumerate() {
            let scans = &pose.scans[name];
            match detect_in_scans(scans, board, &ScanDetectorConfig::default()) {
                Ok(d) => scans_by_lidar[l].push((pose.index, d)),
                Err(e) => skipped.push(SkippedPose {
                    pose: pose.index,
                    sensor: name.clone(),
                    image: None,
                    reason: e.to_string(),
                }),
            }
            points.push((
                name.clone(),
                scans
                    .iter()
                    .flat_map(|s| s.points())
                    .map(|p| p.position)
                    .collect(),
            ));
        }
        loaded.push(LoadedPose {
            index: pose.index,
            image: pose.image,
            scan_points: points,
        });
    }

    // (With nothing skipped, too few poses is each LiDAR's own error, below.)
    if unusable > 0 && count - unusable < cfg.min_poses {
        return Err(SessionCalibrationError::TooFewPoses {
            usable: count - unusable,
            total: count,
            needed: cfg.min_poses,
            details: skipped
                .iter()
                .map(|s| format!("  pose {}: {}", s.pose, s.reason))
                .collect::<Vec<_>>()
                .join("\n"),
        });
    }
    let mut lidars = Vec::new();
    let mut failed = Vec::new();
    for (l, name) in lidar_names.iter().enumerate() {
        let observations: Vec<PoseObservation> = scans_by_lidar[l]
            .iter()
            .filter_map(|(pose, scan)| {
                let image = images.iter().find(|(p, _)| p == pose).map(|(_, d)| d)?;
                Some(PoseObservation {
                    pose: *pose,
                    scan: scan.clone(),
                    image,
                })
            })
            .collect();
        let result = match calibrate_lidar(name, &observations, board, camera.as_ref(), cfg) {
            Ok(r) => r,
            Err(e) => {
                failed.push(SkippedPose {
                    pose: usize::MAX,
                    sensor: name.clone(),
                    image: None,
                    reason: e.to_string(),
                });
                continue;
            }
        };
        let truth = session_truth.and_then(|t| {
            let lt = t.lidars.iter().find(|x| &x.name == name)?;
            let camera_from_lidar = lt.camera_from_lidar.to_pose().ok()?;
            let true_cam = PinholeCamera::new(cam_spec.width, cam_spec.height, t.intrinsics);
            let used: Vec<Point2<f64>> = observations
                .iter()
                .filter(|o| result.poses.contains(&o.pose))
                .flat_map(|o| [o.scan.ends[0], o.scan.apex, o.scan.ends[1]])
                .collect();
            let true_pixel = |q: &Point2<f64>| {
                true_cam.project(&(camera_from_lidar * Point3::new(q.x, q.y, 0.0)))
            };
            Some(compare_with_truth(
                &result,
                &used,
                &true_pixel,
                Some(&camera_from_lidar),
                (cam_spec.width, cam_spec.height),
                t.seed,
            ))
        });
        lidars.push(LidarReport { result, truth });
    }
    if lidars.is_empty() {
        return Err(SessionCalibrationError::Failed {
            lidars: failed.len(),
            details: failed
                .iter()
                .map(|f| format!("  {}", f.reason))
                .collect::<Vec<_>>()
                .join("\n"),
            skipped: if skipped.is_empty() {
                String::new()
            } else {
                format!(
                    "\nposes left out:\n{}",
                    skipped
                        .iter()
                        .map(|s| format!("  pose {} ({}): {}", s.pose, s.sensor, s.reason))
                        .collect::<Vec<_>>()
                        .join("\n")
                )
            },
        });
    }
    let proportion_factor = proportion_factors(
        rig,
        rig_path,
        &lidars,
        session_truth,
        cam_spec.base_from_camera(),
    )?;
    let report = VBoardReport {
        camera: camera_name.to_string(),
        poses_total: count,
        lidars,
        skipped,
        proportion_factor,
        failed,
    };
    Ok((report, loaded))
}

/// `base_from_lidar` as calibrated (through the camera's nominal mounting), or nominal.
fn calibrated_base_from_lidar(
    nominal: &Pose3,
    base_from_camera: &Pose3,
    result: &LidarCalibrationResult,
) -> Pose3 {
    result
        .extrinsic
        .as_ref()
        .map(|e| base_from_camera * e.camera_from_lidar)
        .unwrap_or(*nominal)
}

fn proportion_factors(
    rig: &Rig,
    rig_path: &Path,
    lidars: &[LidarReport],
    truth: Option<&VBoardTruth>,
    base_from_camera: Pose3,
) -> Result<Vec<ProportionFactor>, SessionCalibrationError> {
    let mut by_height: Vec<(&LidarReport, f64, Pose3)> = Vec::new();
    for l in lidars {
        let spec = rig.lidar(&l.result.name, rig_path)?;
        by_height.push((
            l,
            spec.height_m,
            calibrated_base_from_lidar(&spec.base_from_lidar(), &base_from_camera, &l.result),
        ));
    }
    by_height.sort_by(|a, b| a.1.total_cmp(&b.1));
    let mut out = Vec::new();
    for pair in by_height.windows(2) {
        let ((lo, h_lo, base_from_lo), (up, h_up, base_from_up)) = (&pair[0], &pair[1]);
        let dh = h_up - h_lo;
        let mut samples = Vec::new();
        for range in [1.0, 1.5, 2.0, 2.5, 3.0] {
            for bearing in [-20.0f64, 0.0, 20.0] {
                let b = bearing.to_radians();
                let (x, y) = (
                    base_from_camera.translation.x + range * b.cos(),
                    base_from_camera.translation.y + range * b.sin(),
                );
                // Where the vertical line at (x, y) crosses a scan plane (base frame height),
                // and that crossing in the LiDAR's frame.
                let crossing = |base_from_lidar: &Pose3| {
                    let n = base_from_lidar.rotation * nalgebra::Vector3::z();
                    let t = base_from_lidar.translation.vector;
                    let z = t.z - (n.x * (x - t.x) + n.y * (y - t.y)) / n.z;
                    let p = base_from_lidar.inverse() * Point3::new(x, y, z);
                    (z, Point2::new(p.x, p.y))
                };
                let ((z_lo, p_lo), (z_up, p_up)) = (crossing(base_from_lo), crossing(base_from_up));
                let (Some(uv_lo), Some(uv_up)) = (lo.result.pixel(&p_lo), up.result.pixel(&p_up))
                else {
                    continue;
                };
                // The paper's height difference is the measured mounting heights'; with both
                // extrinsics calibrated, the scan planes' own difference at this place is better.
                let both_calibrated =
                    lo.result.extrinsic.is_some() && up.result.extrinsic.is_some();
                let dh_here = if both_calibrated { z_up - z_lo } else { dh };
                let k = dh_here / (uv_lo.y - uv_up.y);
                let k_true = truth.and_then(|t| {
                    let cam = PinholeCamera::new(u32::MAX, u32::MAX, t.intrinsics);
                    let camera_from_base = t.base_from_camera.to_pose().ok()?.inverse();
                    // Where the vertical line at (x, y) truly crosses each scan plane.
                    let crossing = |name: &str| -> Option<(f64, f64)> {
                        let p = t
                            .lidars
                            .iter()
                            .find(|l| l.name == name)?
                            .base_from_lidar
                            .to_pose()
                            .ok()?;
                        let n = p.rotation * nalgebra::Vector3::z();
                        let z = p.translation.z
                            - (n.x * (x - p.translation.x) + n.y * (y - p.translation.y)) / n.z;
                        Some((
                            z,
                            cam.project(&(camera_from_base * Point3::new(x, y, z)))?.y,
                        ))
                    };
                    let (z_lo, v_lo) = crossing(&lo.result.name)?;
                    let (z_up, v_up) = crossing(&up.result.name)?;
                    Some((z_up - z_lo) / (v_lo - v_up))
                });
                samples.push(ProportionSample {
                    height_difference_m: dh_here,
                    range_m: range,
                    bearing_deg: bearing,
                    u_px: 0.5 * (uv_lo.x + uv_up.x),
                    v_lower_px: uv_lo.y,
                    v_upper_px: uv_up.y,
                    metres_per_px: k,
                    metres_per_px_true: k_true,
                });
            }
        }
        out.push(ProportionFactor {
            lower: lo.result.name.clone(),
            upper: up.result.name.clone(),
            height_difference_m: dh,
            samples,
        });
    }
    Ok(out)
}

/// The rig with each calibrated LiDAR's result written in (and its `base_from_lidar` updated
/// through the camera's mounting when the extrinsic is known).
pub fn calibrated_rig(rig: &Rig, report: &VBoardReport, camera_name: &str) -> Rig {
    let mut out = rig.clone();
    let base_from_camera = rig
        .cameras
        .iter()
        .find(|c| c.name == camera_name)
        .map(|c| c.base_from_camera());
    for l in &report.lidars {
        if let Some(spec) = out.lidars.iter_mut().find(|s| s.name == l.result.name) {
            let r = &l.result;
            if let (Some(e), Some(bfc)) = (&r.extrinsic, &base_from_camera) {
                spec.base_from_lidar = PoseRecord::from(&(bfc * e.camera_from_lidar));
            }
            spec.calibration = Some(LidarCalibration {
                camera: camera_name.into(),
                homography: r.homography,
                homography_pixels: if r.ideal_pixels {
                    "ideal".into()
                } else {
                    "raw".into()
                },
                camera_from_lidar: r
                    .extrinsic
                    .as_ref()
                    .map(|e| PoseRecord::from(&e.camera_from_lidar)),
                poses_used: r.poses_used,
                heldout_rms_px: r.heldout_rms_px,
            });
        }
    }
    out
}

/// One ROS 2 `static_transform_publisher` command per LiDAR with an extrinsic (camera optical
/// frame as the parent).
pub fn static_transform_lines(report: &VBoardReport, camera_frame: &str) -> Vec<String> {
    report
        .lidars
        .iter()
        .filter_map(|l| {
            let e = l.result.extrinsic.as_ref()?;
            let ([x, y, z], [qx, qy, qz, qw]) = (e.translation_m, e.quaternion_xyzw);
            Some(format!(
                "ros2 run tf2_ros static_transform_publisher --x {x:.6} --y {y:.6} --z {z:.6} --qx {qx:.8} --qy {qy:.8} --qz {qz:.8} --qw {qw:.8} \
                 --frame-id {camera_frame} --child-frame-id {}",
                l.result.name
            ))
        })
        .collect()
}
