//! 2D versus 3D LiDAR calibration on one simulated robot: the default rig's two 2D LiDARs
//! calibrated with the V-board, and a Livox-Avia-like 3D LiDAR on a mast calibrated with a
//! single checkerboard shot, all against the same camera, each compared with the truth.
//!
//! Held-out points are points no fit used, projected with the estimate and with the truth
//! (true intrinsics both times): fresh scan-plane points for the 2D LiDARs (their view of the
//! world), and the 3D cloud's points away from the board for the 3D LiDAR.
//!
//! Not for: the methods themselves (see [`crate::calib`]).

use std::path::Path;
use std::time::Instant;

use nalgebra::{Translation3, UnitQuaternion};
use serde::Serialize;

use crate::calib::checkerboard::{CheckerboardOptions, LidarCorners, analyse_shot, solve};
use crate::calib::session::calibrate_session;
use crate::calib::vboard::VBoardCalibrationConfig;
use crate::checkerboard::gray_f32;
use crate::geometry::{Pose3, rotation_error_deg};
use crate::lidar3d::Lidar3dModel;
use crate::rig::{Rig, default_rig};
use crate::session::Session;
use crate::sim::checkerboard::{CheckerboardSimConfig, heldout_errors, simulate_checkerboard};
use crate::sim::{VBoardSessionConfig, simulate_vboard_session};

/// One method's row of the comparison.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MethodResult {
    pub name: String,
    /// What the method was given.
    pub inputs: String,
    /// RMS pixel error on held-out points against the truth.
    pub heldout_rms_px: Option<f64>,
    /// Rotation and translation error of the extrinsic (none for a homography alone).
    pub rotation_error_deg: Option<f64>,
    pub translation_error_cm: Option<f64>,
    /// Calibration time (detection included, simulation excluded).
    pub seconds: f64,
    /// Why the method gave no result, if it failed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// The whole comparison.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    pub seed: u64,
    pub camera: String,
    pub methods: Vec<MethodResult>,
}

/// Where the 3D LiDAR sits on the default rig: on the mast, 40 cm up, looking forward.
fn mast_lidar() -> Pose3 {
    Pose3::from_parts(
        Translation3::new(0.05, 0.0, 0.40),
        UnitQuaternion::identity(),
    )
}

fn failed(name: &str, inputs: &str, seconds: f64, error: String) -> MethodResult {
    MethodResult {
        name: name.into(),
        inputs: inputs.into(),
        heldout_rms_px: None,
        rotation_error_deg: None,
        translation_error_cm: None,
        seconds,
        error: Some(error),
    }
}

/// Runs the comparison, writing the V-board session under `dir/vboard`.
pub fn compare(seed: u64, dir: &Path) -> Result<Comparison, String> {
    let rig: Rig = default_rig();
    let cam_spec = rig.cameras.first().ok_or("the default rig has no camera")?;
    let cam = cam_spec
        .model()
        .ok_or("the default rig's camera has no intrinsics")?;
    let mut methods = Vec::new();

    // 2D: the V-board session.
    let config = VBoardSessionConfig::new(15, seed);
    let sim = simulate_vboard_session(&rig, &config).map_err(|e| e.to_string())?;
    let session = Session::write(
        &dir.join("vboard"),
        &sim.camera,
        &sim.lidars,
        &sim.poses,
        Some(&sim.truth),
    )
    .map_err(|e| e.to_string())?;
    let start = Instant::now();
    let inputs_2d = format!(
        "{} V-board poses: 1 image + {} scans each",
        config.poses, config.scans_per_pose
    );
    match calibrate_session(
        &session,
        &rig,
        Path::new("calib/kobuki-two-rplidar.toml"),
        &VBoardCalibrationConfig::default(),
    ) {
        Ok((report, _)) => {
            let seconds = start.elapsed().as_secs_f64();
            for l in &report.lidars {
                let truth = l.truth.as_ref();
                methods.push(MethodResult {
                    name: format!("vboard homography ({})", l.result.name),
                    inputs: inputs_2d.clone(),
                    heldout_rms_px: truth.map(|t| t.heldout_truth_rms_px),
                    rotation_error_deg: None,
                    translation_error_cm: None,
                    seconds,
                    error: None,
                });
                methods.push(MethodResult {
                    name: format!("vboard 6-DoF ({})", l.result.name),
                    inputs: inputs_2d.clone(),
                    heldout_rms_px: truth.and_then(|t| t.extrinsic_truth_rms_px),
                    rotation_error_deg: truth.and_then(|t| t.rotation_error_deg),
                    translation_error_cm: truth.and_then(|t| t.translation_error_cm),
                    seconds,
                    error: None,
                });
            }
        }
        Err(e) => methods.push(failed(
            "vboard",
            &inputs_2d,
            start.elapsed().as_secs_f64(),
            e.to_string(),
        )),
    }

    // 3D: one checkerboard shot seen by the same camera, at its true pose.
    let base_from_camera = sim
        .truth
        .base_from_camera
        .to_pose()
        .map_err(|e| e.to_string())?;
    let mut shot_config = CheckerboardSimConfig::new(Lidar3dModel::Avia, seed);
    shot_config.camera = Some((cam, base_from_camera, cam_spec.base_from_camera()));
    shot_config.lidar_nominal = Some(mast_lidar());
    shot_config.distance_m = (1.3, 2.2);
    let shot = simulate_checkerboard(&shot_config);
    let gray = gray_f32(&image::DynamicImage::ImageRgb8(shot.image.clone()));
    let board = shot.truth.board;
    let truth_pose = shot.truth.camera_from_lidar();
    let nominal = cam_spec.base_from_camera().inverse() * mast_lidar();
    for (method, label) in [
        (
            LidarCorners::Fitted,
            "checkerboard, board pose fitted to all points (avia)",
        ),
        (
            LidarCorners::Lifted,
            "checkerboard, lifted corners as in the paper (avia)",
        ),
    ] {
        let inputs = "1 image + 1 s cloud".to_string();
        let start = Instant::now();
        let mut options = CheckerboardOptions::new(Lidar3dModel::Avia.default_projection());
        options.lidar_corners = method;
        let result = analyse_shot(
            0,
            &cam,
            &board,
            &gray,
            &shot.cloud,
            Some(&nominal),
            &options,
        )
        .and_then(|a| solve(&cam, &[a]));
        let seconds = start.elapsed().as_secs_f64();
        methods.push(match result {
            Ok(c) => {
                let p = c.camera_from_lidar;
                MethodResult {
                    name: label.into(),
                    inputs,
                    heldout_rms_px: heldout_errors(&shot.truth, &cam, &shot.cloud, &p)
                        .map(|(_, rms, _)| rms),
                    rotation_error_deg: Some(rotation_error_deg(&p.rotation, &truth_pose.rotation)),
                    translation_error_cm: Some(
                        (p.translation.vector - truth_pose.translation.vector).norm() * 100.0,
                    ),
                    seconds,
                    error: None,
                }
            }
            Err(e) => failed(label, &inputs, seconds, e.to_string()),
        });
    }
    Ok(Comparison {
        seed,
        camera: format!("{} ({}x{})", cam_spec.name, cam.width, cam.height),
        methods,
    })
}

/// The comparison as a table.
pub fn table(c: &Comparison) -> String {
    let fmt = |v: Option<f64>, digits: usize| match v {
        Some(x) => format!("{x:.digits$}"),
        None => "-".into(),
    };
    let mut out = format!(
        "{:<52} {:<40} {:>11} {:>9} {:>9} {:>7}\n",
        "method", "inputs", "held-out px", "rot deg", "trans cm", "s"
    );
    for m in &c.methods {
        out += &format!(
            "{:<52} {:<40} {:>11} {:>9} {:>9} {:>7.2}\n",
            m.name,
            m.inputs,
            fmt(m.heldout_rms_px, 3),
            fmt(m.rotation_error_deg, 3),
            fmt(m.translation_error_cm, 2),
            m.seconds
        );
        if let Some(e) = &m.error {
            out += &format!("    failed: {e}\n");
        }
    }
    out
}
