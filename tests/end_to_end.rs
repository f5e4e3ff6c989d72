//! Simulate sessions, calibrate, and check the errors against the truth (issue 2's targets).

use lidarcam::calib::session::{VBoardReport, calibrate_session};
use lidarcam::calib::vboard::VBoardCalibrationConfig;
use lidarcam::geometry::median;
use lidarcam::session::Session;
use std::path::Path;

use crate::common;

fn calibrate(seed: u64) -> VBoardReport {
    let sim = common::session(15, seed);
    calibrate_simulated(&sim, &common::rig(), &format!("e2e-{seed}"))
}

fn calibrate_simulated(
    sim: &lidarcam::sim::SimulatedSession,
    rig: &lidarcam::rig::Rig,
    name: &str,
) -> VBoardReport {
    let dir = tempdir(name);
    let session =
        Session::write(&dir, &sim.camera, &sim.lidars, &sim.poses, Some(&sim.truth)).unwrap();
    let (report, _) = calibrate_session(
        &session,
        rig,
        Path::new("rig.toml"),
        &VBoardCalibrationConfig::default(),
    )
    .unwrap();
    std::fs::remove_dir_all(&dir).ok();
    report
}

pub fn tempdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("lidarcam-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn five_seeds_meet_the_accuracy_targets() {
    let _exclusive = crate::common::cpu_exclusive();
    let reports: Vec<VBoardReport> = (1..=5).map(calibrate).collect();
    assert_targets(&reports, 13);
    // The proportion factor from the calibration matches the true geometry within 5 %.
    for r in &reports {
        for s in &r.proportion_factor[0].samples {
            let t = s.metres_per_px_true.unwrap();
            assert!(
                (s.metres_per_px - t).abs() / t < 0.05,
                "proportion factor {} vs true {t} at {} m",
                s.metres_per_px,
                s.range_m
            );
        }
    }
}

/// The same targets through a fisheye: the default rig's camera replaced by an equidistant
/// lens of f = 320 px (640x480, about 115 degrees across), simulated and calibrated through
/// that lens. At least 12 of 15 poses per seed (a wing's foot spans fewer pixels than through
/// the f = 500 camera, and at 12-20 px its sub-pixel edge can come up short).
#[test]
fn a_fisheye_camera_meets_the_same_targets() {
    let _exclusive = crate::common::cpu_exclusive();
    use lidarcam::camera::LensModel;
    // The default rig with its camera behind the fisheye (`compare --camera-model equidistant`).
    let rig = lidarcam::compare::rig_with_lens(LensModel::Equidistant).unwrap();
    assert_eq!(
        rig.cameras[0].intrinsics.unwrap().model,
        LensModel::Equidistant
    );
    let reports: Vec<VBoardReport> = (1..=5)
        .map(|seed| {
            let sim = lidarcam::sim::simulate_vboard_session(
                &rig,
                &lidarcam::sim::VBoardSessionConfig::new(15, seed),
            )
            .unwrap();
            calibrate_simulated(&sim, &rig, &format!("e2e-fisheye-{seed}"))
        })
        .collect();
    assert_targets(&reports, 12);
}

/// The same targets through the simulator's first camera, linear in light (`--camera
/// linear`), calibrated with a rig that says so (`tone_curve = "linear"`); the default is the
/// realistic camera (auto exposure, vignetting, the sRGB curve, noise after it), which the
/// tests above use with the shipped rig's `tone_curve = "srgb"`.
#[test]
fn a_linear_camera_meets_the_same_targets() {
    let _exclusive = crate::common::cpu_exclusive();
    let mut rig = crate::common::rig();
    assert_eq!(
        rig.cameras[0].tone_curve,
        Some(lidarcam::camera::ToneCurve::Srgb),
        "the shipped rig states its camera's curve"
    );
    rig.set_tone_curve(lidarcam::camera::ToneCurve::Linear);
    let reports: Vec<VBoardReport> = [7301, 1, 2]
        .into_iter()
        .map(|seed| {
            let mut config = lidarcam::sim::VBoardSessionConfig::new(15, seed);
            config.camera_profile = lidarcam::sim::camera::CameraProfile::Linear;
            let sim = lidarcam::sim::simulate_vboard_session(&rig, &config).unwrap();
            calibrate_simulated(&sim, &rig, &format!("e2e-linear-{seed}"))
        })
        .collect();
    assert_targets(&reports, 13);
}

/// Issue 2's targets on the median over the reports' seeds, and at least `min_poses` of 15
/// poses used in each.
fn assert_targets(reports: &[VBoardReport], min_poses: usize) {
    for name in ["lidar_low", "lidar_high"] {
        let per: Vec<_> = reports
            .iter()
            .map(|r| r.lidars.iter().find(|l| l.result.name == name).unwrap())
            .collect();
        let pick = |f: &dyn Fn(&lidarcam::calib::session::LidarReport) -> f64| {
            median(&per.iter().map(|l| f(l)).collect::<Vec<_>>()).unwrap()
        };
        let heldout = pick(&|l| l.result.heldout_rms_px);
        let truth_px = pick(&|l| l.truth.as_ref().unwrap().heldout_truth_rms_px);
        let rot = pick(&|l| l.truth.as_ref().unwrap().rotation_error_deg.unwrap());
        let trans = pick(&|l| l.truth.as_ref().unwrap().translation_error_cm.unwrap());
        eprintln!(
            "{name}: median held-out {heldout:.2} px, vs truth {truth_px:.2} px, rotation {rot:.3} deg, translation {trans:.2} cm"
        );
        for l in &per {
            assert!(
                l.result.poses_used >= min_poses,
                "{name}: only {} of 15 simulated poses usable",
                l.result.poses_used
            );
            assert!(
                l.result.train_rms_px <= l.result.heldout_rms_px + 0.05,
                "held-out error is not below the training error"
            );
        }
        assert!(heldout <= 1.5, "{name}: held-out RMS {heldout:.2} px");
        assert!(
            truth_px <= 1.0,
            "{name}: error against the true projection {truth_px:.2} px"
        );
        assert!(rot <= 0.3, "{name}: rotation error {rot:.3} deg");
        assert!(trans <= 1.5, "{name}: translation error {trans:.2} cm");
    }
}
