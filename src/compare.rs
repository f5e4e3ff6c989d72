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

use crate::calib::checkerboard::{
    CheckerboardCalibration, CheckerboardError, CheckerboardOptions, LidarCorners, analyse_shot,
    solve,
};
use crate::calib::session::calibrate_session;
use crate::calib::vboard::VBoardCalibrationConfig;
use crate::camera::{Intrinsics, LensModel, PinholeCamera};
use crate::checkerboard::gray_f32;
use crate::geometry::{Pose3, rotation_error_deg};
use crate::lidar3d::Lidar3dModel;
use crate::rig::{Rig, default_rig};
use crate::session::Session;
use crate::sim::camera::CameraProfile;
use crate::sim::checkerboard::{
    CheckerboardSimConfig, CheckerboardTruth, checkerboard_camera_with, heldout_errors,
    simulate_checkerboard,
};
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

/// What to compare beyond the default: another 3D LiDAR beside the Avia, another lens on the
/// robot's camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CompareOptions {
    /// A 3D LiDAR whose rows join the Avia's (`None`, or the Avia: the Avia alone). A model
    /// whose rings cannot resolve the squares (a VLP-16) gets the many-shot panel session:
    /// 20 shots of the 6 x 8, 100 mm board on its 1000 x 800 mm panel, and its first shot
    /// alone.
    pub lidar3d: Option<Lidar3dModel>,
    /// The robot camera's lens: plumb_bob (the default rig's), or the same camera through an
    /// equidistant lens of f = 320 px or with rational_polynomial distortion.
    pub lens: LensModel,
    /// What the robot camera does after the lens, for every method (the rig states its tone
    /// curve). Default realistic.
    pub camera: CameraProfile,
}

impl Default for CompareOptions {
    fn default() -> Self {
        CompareOptions {
            lidar3d: None,
            lens: LensModel::PlumbBob,
            camera: CameraProfile::Realistic,
        }
    }
}

/// The default rig with its camera through `lens` (the fisheye of the end-to-end tests:
/// f = 320 px at 640x480, about 115 degrees across).
pub fn rig_with_lens(lens: LensModel) -> Result<Rig, String> {
    let mut rig = default_rig();
    let camera = rig
        .cameras
        .first_mut()
        .ok_or("the default rig has no camera")?;
    let k = camera
        .intrinsics
        .ok_or("the default rig's camera has no intrinsics")?;
    camera.intrinsics = Some(match lens {
        LensModel::PlumbBob => k,
        LensModel::Equidistant => Intrinsics::with_model(
            320.0,
            320.0,
            k.cx,
            k.cy,
            LensModel::Equidistant,
            &[-0.013, 0.0031, -0.0012, 0.0002],
        )
        .map_err(|e| e.to_string())?,
        LensModel::RationalPolynomial => Intrinsics::with_model(
            k.fx,
            k.fy,
            k.cx,
            k.cy,
            LensModel::RationalPolynomial,
            checkerboard_camera_with(LensModel::RationalPolynomial)
                .intrinsics
                .coefficients(),
        )
        .map_err(|e| e.to_string())?,
    });
    Ok(rig)
}

/// Runs the comparison, writing the V-board session under `dir/vboard`.
pub fn compare(seed: u64, dir: &Path) -> Result<Comparison, String> {
    compare_with(seed, dir, &CompareOptions::default())
}

/// [`compare`] with another 3D LiDAR beside the Avia, or another lens.
pub fn compare_with(seed: u64, dir: &Path, options: &CompareOptions) -> Result<Comparison, String> {
    let mut rig: Rig = rig_with_lens(options.lens)?;
    rig.set_tone_curve(options.camera.tone_curve());
    let cam_spec = rig.cameras.first().ok_or("the default rig has no camera")?;
    let cam = cam_spec
        .model()
        .ok_or("the default rig's camera has no intrinsics")?;
    let mut methods = Vec::new();

    // 2D: the V-board session.
    let mut config = VBoardSessionConfig::new(15, seed);
    config.camera_profile = options.camera;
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
    shot_config.camera_profile = options.camera;
    let shot = simulate_checkerboard(&shot_config);
    let gray = gray_f32(&image::DynamicImage::ImageRgb8(shot.image.clone()));
    let board = shot.truth.board;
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
        methods.push(checkerboard_row(
            label.into(),
            inputs,
            seconds,
            result,
            &cam,
            &shot.truth,
            &shot.cloud,
        ));
    }
    if let Some(model) = options.lidar3d.filter(|m| *m != Lidar3dModel::Avia) {
        methods.extend(other_lidar3d(
            model,
            seed,
            &cam,
            &base_from_camera,
            &cam_spec.base_from_camera(),
            options.camera,
        ));
    }
    Ok(Comparison {
        seed,
        camera: format!(
            "{} ({}x{}, {})",
            cam_spec.name,
            cam.width,
            cam.height,
            cam.intrinsics.model.ros_name()
        ),
        methods,
    })
}

/// A checkerboard calibration's row: its extrinsic against the shot's truth, held out on the
/// shot's cloud away from the board.
fn checkerboard_row(
    name: String,
    inputs: String,
    seconds: f64,
    result: Result<CheckerboardCalibration, CheckerboardError>,
    cam: &PinholeCamera,
    truth: &CheckerboardTruth,
    cloud: &crate::pointcloud::PointCloud,
) -> MethodResult {
    match result {
        Ok(c) => {
            let p = c.camera_from_lidar;
            let t = truth.camera_from_lidar();
            MethodResult {
                heldout_rms_px: heldout_errors(truth, cam, cloud, &p).map(|(_, rms, _)| rms),
                rotation_error_deg: Some(rotation_error_deg(&p.rotation, &t.rotation)),
                translation_error_cm: Some(
                    (p.translation.vector - t.translation.vector).norm() * 100.0,
                ),
                name,
                inputs,
                seconds,
                error: None,
            }
        }
        Err(e) => failed(&name, &inputs, seconds, e.to_string()),
    }
}

/// Rows for another 3D LiDAR on the mast, seen by the same camera: a sparse one (VLP-16)
/// with 20 panel shots solved jointly and its first shot alone; a dense one with one shot of
/// the default board, its corners fitted.
fn other_lidar3d(
    model: Lidar3dModel,
    seed: u64,
    cam: &PinholeCamera,
    base_from_camera: &Pose3,
    camera_nominal: &Pose3,
    camera: CameraProfile,
) -> Vec<MethodResult> {
    let nominal = camera_nominal.inverse() * mast_lidar();
    let shots = if model.sparse_rings() { 20 } else { 1 };
    let mut sims = Vec::new();
    for k in 0..shots {
        let mut config = if model.sparse_rings() {
            CheckerboardSimConfig::panel_session(model, seed)
        } else {
            let mut c = CheckerboardSimConfig::new(model, seed);
            c.distance_m = (1.3, 2.2);
            c
        };
        config.shot = k;
        config.camera_profile = camera;
        config.camera = Some((*cam, *base_from_camera, *camera_nominal));
        config.lidar_nominal = Some(mast_lidar());
        sims.push(simulate_checkerboard(&config));
    }
    let options = CheckerboardOptions::for_model(model);
    let start = Instant::now();
    let mut analyses = Vec::new();
    let mut first_error = None;
    for (k, s) in sims.iter().enumerate() {
        let gray = gray_f32(&image::DynamicImage::ImageRgb8(s.image.clone()));
        match analyse_shot(
            k,
            cam,
            &s.truth.board,
            &gray,
            &s.cloud,
            Some(&nominal),
            &options,
        ) {
            Ok(a) => analyses.push((k, a)),
            Err(e) => {
                first_error.get_or_insert(e.to_string());
            }
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    let row = |name: String,
               inputs: String,
               seconds: f64,
               set: &[crate::calib::checkerboard::ShotAnalysis],
               shot: usize| {
        checkerboard_row(
            name,
            inputs,
            seconds,
            solve(cam, set),
            cam,
            &sims[shot].truth,
            &sims[shot].cloud,
        )
    };
    let name = model.name();
    if analyses.is_empty() {
        return vec![failed(
            &format!("checkerboard ({name})"),
            &format!("{shots} image(s) + 1 s clouds"),
            seconds,
            first_error.unwrap_or_else(|| "no shot".into()),
        )];
    }
    let all: Vec<_> = analyses.iter().map(|(_, a)| a.clone()).collect();
    if model.sparse_rings() {
        vec![
            row(
                format!(
                    "checkerboard on a panel, {} shots jointly ({name})",
                    all.len()
                ),
                format!("{shots} images + 1 s clouds ({} read)", all.len()),
                seconds,
                &all,
                analyses[0].0,
            ),
            row(
                format!("checkerboard on a panel, one shot ({name})"),
                "1 image + 1 s cloud".into(),
                seconds / all.len() as f64,
                &all[..1],
                analyses[0].0,
            ),
        ]
    } else {
        vec![row(
            format!("checkerboard, board pose fitted to all points ({name})"),
            "1 image + 1 s cloud".into(),
            seconds,
            &all,
            analyses[0].0,
        )]
    }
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
