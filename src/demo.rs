//! The end-to-end demo and the commands' shared workflow: simulate a V-board session,
//! calibrate it, write the results (calibrated rig, ROS `camera_info`, static transforms,
//! overlays) and summarise.

use std::path::{Path, PathBuf};

use crate::calib::session::{
    VBoardReport, calibrate_session, calibrated_rig, static_transform_lines,
};
use crate::calib::vboard::VBoardCalibrationConfig;
use crate::overlay::draw_overlay;
use crate::rig::Rig;
use crate::session::Session;

/// Errors of writing results.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("cannot write {path}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write image {path}")]
    Image {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error(transparent)]
    Rig(#[from] crate::rig::RigError),
}

/// Files a calibration wrote.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct WrittenFiles {
    pub rig: PathBuf,
    pub camera_info: Option<PathBuf>,
    /// Kalibr's camchain YAML (`<camera>_camchain.yaml`), when the lens has a Kalibr form.
    pub camchain: Option<PathBuf>,
    /// Why no camchain was written, when none was.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camchain_skipped: Option<String>,
    pub static_transforms: PathBuf,
    pub overlays: Vec<PathBuf>,
}

/// Creates the folder a file goes into.
fn ensure_parent(path: &Path) -> Result<(), OutputError> {
    match path.parent() {
        Some(parent) if !parent.as_os_str().is_empty() => {
            std::fs::create_dir_all(parent).map_err(|source| OutputError::Write {
                path: parent.into(),
                source,
            })
        }
        _ => Ok(()),
    }
}

fn write(path: &Path, text: &str) -> Result<(), OutputError> {
    ensure_parent(path)?;
    crate::output_file::write_atomic(path, text).map_err(|source| OutputError::Write {
        path: path.into(),
        source,
    })
}

/// Calibrates `session` and writes the results: the calibrated rig at `out_rig`, and beside it
/// `<camera>_camera_info.yaml`, `static_transforms.sh` and `overlays/pose_NNN.png`.
pub fn calibrate_and_write(
    session: &Session,
    rig: &Rig,
    rig_path: &Path,
    out_rig: &Path,
) -> Result<(VBoardReport, WrittenFiles), Box<dyn std::error::Error + Send + Sync>> {
    let (report, poses) =
        calibrate_session(session, rig, rig_path, &VBoardCalibrationConfig::default())?;
    let files = write_calibration(&report, &poses, rig, rig_path, out_rig, &session.dir)?;
    Ok((report, files))
}

/// Writes what a calibration found (from the session or log `source`): the calibrated rig at
/// `out_rig`, and beside it the camera_info, the static transforms and one overlay per pose.
/// Refuses a calibration output ([`write_calibration`]'s files: the rig, the camera_info
/// files, `static_transforms.sh` and the `overlays` folder beside it) that is, or holds, one of
/// `inputs`; run before calibrating.
pub fn refuse_calibration_overlap(
    inputs: &[&Path],
    rig: &Rig,
    out_rig: &Path,
) -> Result<(), crate::output_file::OverlapError> {
    use crate::output_file::Output;
    let dir = out_rig.parent().map(Path::to_path_buf).unwrap_or_default();
    let mut files = vec![out_rig.to_path_buf(), dir.join("static_transforms.sh")];
    for c in &rig.cameras {
        files.push(dir.join(format!("{}_camera_info.yaml", c.name)));
        files.push(dir.join(format!("{}_camchain.yaml", c.name)));
    }
    let overlays = dir.join("overlays");
    let mut outputs: Vec<Output<'_>> = files.iter().map(|f| Output::File(f)).collect();
    outputs.push(Output::Dir(&overlays));
    crate::output_file::refuse_overlap(inputs, &outputs)
}

pub fn write_calibration(
    report: &VBoardReport,
    poses: &[crate::calib::session::LoadedPose],
    rig: &Rig,
    rig_path: &Path,
    out_rig: &Path,
    source: &Path,
) -> Result<WrittenFiles, Box<dyn std::error::Error + Send + Sync>> {
    let dir = out_rig.parent().map(Path::to_path_buf).unwrap_or_default();
    let calibrated = calibrated_rig(rig, report, &report.camera);
    ensure_parent(out_rig)?;
    calibrated.save(
        out_rig,
        &format!("Calibrated by `lidarcam calibrate vboard` from {}.\nbase_from_lidar = base_from_camera (nominal) * camera_from_lidar (calibrated).", source.display()),
    )?;
    let cam_spec = rig.camera(&report.camera, rig_path)?;
    let camera_info = match cam_spec.model() {
        Some(model) => {
            let p = dir.join(format!("{}_camera_info.yaml", cam_spec.name));
            write(&p, &model.camera_info_yaml(&cam_spec.name))?;
            Some(p)
        }
        None => None,
    };
    let (camchain, camchain_skipped) = match cam_spec.model() {
        Some(model) => {
            let lidars: Vec<(String, crate::geometry::Pose3)> = report
                .lidars
                .iter()
                .filter_map(|l| {
                    Some((
                        l.result.name.clone(),
                        l.result.extrinsic.as_ref()?.camera_from_lidar,
                    ))
                })
                .collect();
            let p = dir.join(format!("{}_camchain.yaml", cam_spec.name));
            crate::camera_info::write_kalibr_camchain(&p, &model, &cam_spec.topics().raw, &lidars)
                .map_err(|source| OutputError::Write { path: p, source })?
        }
        None => (None, Some("the camera has no intrinsics".to_string())),
    };
    let tf_path = dir.join("static_transforms.sh");
    let mut tf = String::from(
        "#!/bin/sh\n# One static transform per calibrated LiDAR: camera optical frame -> LiDAR.\n",
    );
    for line in static_transform_lines(report, &cam_spec.frame_id()) {
        tf.push_str(&line);
        tf.push_str(" &\n");
    }
    write(&tf_path, &tf)?;
    let mut overlays = Vec::new();
    let results: Vec<_> = report.lidars.iter().map(|l| &l.result).collect();
    for pose in poses {
        let points: Vec<&[nalgebra::Point2<f64>]> = results
            .iter()
            .map(|r| {
                pose.scan_points
                    .iter()
                    .find(|(n, _)| *n == r.name)
                    .map(|(_, p)| p.as_slice())
                    .unwrap_or(&[])
            })
            .collect();
        let img = draw_overlay(&pose.image, &results, &points);
        let p = dir
            .join("overlays")
            .join(format!("pose_{:03}.png", pose.index));
        ensure_parent(&p)?;
        crate::output_file::save_image(&img, &p).map_err(|source| OutputError::Image {
            path: p.clone(),
            source,
        })?;
        overlays.push(p);
    }
    Ok(WrittenFiles {
        rig: out_rig.into(),
        camera_info,
        camchain,
        camchain_skipped,
        static_transforms: tf_path,
        overlays,
    })
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map(|x| format!("{x:.digits$}"))
        .unwrap_or_else(|| "-".into())
}

/// The robot as a simulated session built it: `rig` with the session's true mounting of the
/// camera and of every LiDAR (and the board as built), so that a drive simulated with it sees
/// the world through the same sensors that were calibrated.
pub fn as_built_rig(rig: &Rig, truth: &crate::session::VBoardTruth) -> Rig {
    let mut out = rig.clone();
    for c in out.cameras.iter_mut().filter(|c| c.name == truth.camera) {
        c.base_from_camera = truth.base_from_camera;
        c.intrinsics = Some(truth.intrinsics);
    }
    for l in out.lidars.iter_mut() {
        if let Some(t) = truth.lidars.iter().find(|t| t.name == l.name) {
            l.base_from_lidar = t.base_from_lidar;
            l.model = t.model;
        }
    }
    out.vboard = Some(truth.board.clone());
    out
}

/// A short human-readable summary of a report.
pub fn summary_table(report: &VBoardReport) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "{:<12} {:>5} {:>5} {:>9} {:>11} {:>10} {:>11} {:>10} {:>12}\n",
        "lidar",
        "poses",
        "corr",
        "train px",
        "held-out px",
        "truth px",
        "ext held px",
        "rot deg",
        "trans cm"
    ));
    for l in &report.lidars {
        let r = &l.result;
        let t = l.truth.as_ref();
        s.push_str(&format!(
            "{:<12} {:>5} {:>5} {:>9.2} {:>11.2} {:>10} {:>11} {:>10} {:>12}\n",
            r.name,
            r.poses_used,
            r.correspondences,
            r.train_rms_px,
            r.heldout_rms_px,
            opt(t.map(|t| t.heldout_truth_rms_px), 2),
            opt(r.extrinsic.as_ref().map(|e| e.heldout_rms_px), 2),
            opt(t.and_then(|t| t.rotation_error_deg), 3),
            opt(t.and_then(|t| t.translation_error_cm), 2),
        ));
    }
    s
}

/// Longer notes: skipped poses, warnings, suggestions, proportion factor.
pub fn notes(report: &VBoardReport) -> String {
    let mut s = String::new();
    for sk in &report.skipped {
        s.push_str(&format!(
            "skipped pose {} ({}): {}\n",
            sk.pose, sk.sensor, sk.reason
        ));
    }
    for f in &report.failed {
        s.push_str(&format!("not calibrated: {}\n", f.reason));
    }
    for l in &report.lidars {
        for rj in &l.result.rejected {
            s.push_str(&format!(
                "{}: pose {} rejected: {}\n",
                l.result.name, rj.pose, rj.reason
            ));
        }
        for w in &l.result.warnings {
            s.push_str(&format!("warning: {}: {w}\n", l.result.name));
        }
        if let Some(e) = &l.result.extrinsic {
            s.push_str(&format!(
                "{}: camera_from_lidar translation_m [{:.4}, {:.4}, {:.4}] quaternion_xyzw [{:.5}, {:.5}, {:.5}, {:.5}] (1-sigma {:.3} deg, {:.2} cm)\n",
                l.result.name,
                e.translation_m[0],
                e.translation_m[1],
                e.translation_m[2],
                e.quaternion_xyzw[0],
                e.quaternion_xyzw[1],
                e.quaternion_xyzw[2],
                e.quaternion_xyzw[3],
                e.rotation_std_deg.iter().cloned().fold(0.0, f64::max),
                e.translation_std_cm.iter().cloned().fold(0.0, f64::max),
            ));
        }
        if let Some(sg) = &l.result.suggestion {
            s.push_str(&format!(
                "{}: another pose would help most near range {:.1} m, bearing {:+.0} deg (predicted error {:.2} px there, median {:.2} px)\n",
                l.result.name, sg.range_m, sg.bearing_deg, sg.predicted_std_px, sg.median_std_px
            ));
        }
    }
    for pf in &report.proportion_factor {
        s.push_str(&format!(
            "proportion factor {} / {} (dh {:.3} m), straight ahead:\n",
            pf.lower, pf.upper, pf.height_difference_m
        ));
        for smp in pf.samples.iter().filter(|x| x.bearing_deg == 0.0) {
            s.push_str(&format!(
                "  {:.1} m: v {:.1} / {:.1} px, {:.3} mm/px{}\n",
                smp.range_m,
                smp.v_lower_px,
                smp.v_upper_px,
                smp.metres_per_px * 1e3,
                smp.metres_per_px_true
                    .map(|t| format!(" (true {:.3})", t * 1e3))
                    .unwrap_or_default()
            ));
        }
    }
    s
}
