//! Board detection against the simulator's truth.

use lidarcam::sim::vboard::true_crossings;
use lidarcam::vboard::scan::{ScanDetectorConfig, detect_in_scans};

use crate::common;

#[test]
fn scan_detection_finds_apex_and_ends_near_truth() {
    let _exclusive = crate::common::cpu_exclusive();
    let s = common::session(6, 11);
    let board = common::rig().vboard.unwrap();
    let mut apex_err = Vec::new();
    let mut end_err = Vec::new();
    for pose in &s.poses {
        for lidar in &s.lidars {
            let det = detect_in_scans(&pose.scans[lidar], &board, &ScanDetectorConfig::default())
                .unwrap();
            let (apex, ends, _) = true_crossings(&s.truth, lidar, pose.index).unwrap();
            apex_err.push((det.apex - apex).norm());
            for w in 0..2 {
                end_err.push((det.ends[w] - ends[w]).norm());
            }
            eprintln!(
                "pose {} {lidar}: apex err {:.1} mm, end errs {:.1} {:.1} mm, scans {}/{}",
                pose.index,
                (det.apex - apex).norm() * 1e3,
                (det.ends[0] - ends[0]).norm() * 1e3,
                (det.ends[1] - ends[1]).norm() * 1e3,
                det.scans_used,
                det.scans_total
            );
        }
    }
    let max_apex = apex_err.iter().cloned().fold(0.0, f64::max);
    let rms_end = lidarcam::geometry::rms(end_err.iter().copied());
    assert!(
        max_apex < 0.006,
        "apex error up to {:.1} mm",
        max_apex * 1e3
    );
    assert!(rms_end < 0.006, "end RMS error {:.1} mm", rms_end * 1e3);
}

#[test]
fn image_detection_finds_corners_near_truth() {
    let _exclusive = crate::common::cpu_exclusive();
    use lidarcam::vboard::Wing;
    use lidarcam::vboard::image::{ImageDetectorConfig, detect_in_image};
    let s = common::session(6, 11);
    let rig = common::rig();
    let board = &s.truth.board;
    let cam = rig.cameras[0].model().unwrap();
    let base_from_camera = s.truth.base_from_camera.to_pose().unwrap();
    let mut errs = Vec::new();
    for pose in &s.poses {
        let det = detect_in_image(
            &pose.image,
            rig.vboard.as_ref().unwrap(),
            Some(&cam),
            &ImageDetectorConfig::default(),
        )
        .unwrap();
        let camera_from_board = base_from_camera.inverse()
            * s.truth.poses[pose.index].base_from_board.to_pose().unwrap();
        for wing in Wing::BOTH {
            for (i, c) in board.wing_corners().iter().enumerate() {
                let truth = cam
                    .project(&(camera_from_board * board.board_point(wing, c)))
                    .unwrap();
                let e = (det.wings[wing.index()].corners_px[i] - truth).norm();
                errs.push(e);
                eprintln!(
                    "pose {} {wing:?} corner {i}: {e:.3} px (samples {:?})",
                    pose.index,
                    det.wings[wing.index()].edge_samples
                );
            }
        }
    }
    let rms = lidarcam::geometry::rms(errs.iter().copied());
    let max = errs.iter().cloned().fold(0.0, f64::max);
    eprintln!("corner RMS {rms:.3} px, max {max:.3} px");
    assert!(rms < 0.3, "corner RMS {rms:.3} px");
}

/// The same poses rendered by a linear camera and by a realistic one (auto exposure,
/// vignetting, the sRGB curve), both without noise: with the curve undone, the wing corners
/// found in the realistic images are those found in the linear ones to within 0.05 px on
/// average; taking the realistic images as linear moves them by more, so the undoing is what
/// keeps the sub-pixel edges unbiased.
#[test]
fn wing_corners_are_unbiased_under_the_srgb_tone_curve() {
    let _exclusive = crate::common::cpu_exclusive();
    use lidarcam::camera::ToneCurve;
    use lidarcam::sim::camera::CameraProfile;
    use lidarcam::sim::vboard::{VBoardSessionConfig, simulate_vboard_session};
    use lidarcam::vboard::image::{ImageDetectorConfig, detect_in_image};
    let rig = common::rig();
    let board = rig.vboard.as_ref().unwrap();
    let cam = rig.cameras[0].model().unwrap();
    let render = |profile| {
        let mut cfg = VBoardSessionConfig::new(6, 7301);
        cfg.image_noise_sigma = 0.0;
        cfg.scans_per_pose = 1;
        cfg.camera_profile = profile;
        simulate_vboard_session(&rig, &cfg).unwrap()
    };
    let linear = render(CameraProfile::Linear);
    let realistic = render(CameraProfile::Realistic);
    let detect = |img: &image::RgbImage, tone_curve| {
        let cfg = ImageDetectorConfig {
            tone_curve,
            ..ImageDetectorConfig::default()
        };
        detect_in_image(img, board, Some(&cam), &cfg)
    };
    let (mut undone, mut taken_as_linear) = (Vec::new(), Vec::new());
    for (l, r) in linear.poses.iter().zip(&realistic.poses) {
        let Ok(reference) = detect(&l.image, ToneCurve::Linear) else {
            continue;
        };
        let srgb = detect(&r.image, ToneCurve::Srgb)
            .unwrap_or_else(|e| panic!("pose {}: realistic image, sRGB undone: {e}", r.index));
        let as_linear = detect(&r.image, ToneCurve::Linear)
            .unwrap_or_else(|e| panic!("pose {}: realistic image taken as linear: {e}", r.index));
        for w in 0..2 {
            for i in 0..4 {
                let truth = reference.wings[w].corners_px[i];
                undone.push((srgb.wings[w].corners_px[i] - truth).norm());
                taken_as_linear.push((as_linear.wings[w].corners_px[i] - truth).norm());
            }
        }
    }
    assert!(undone.len() >= 32, "only {} corners compared", undone.len());
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    eprintln!(
        "corner shift from the linear render: {:.3} px with the curve undone, {:.3} px taken as linear",
        mean(&undone),
        mean(&taken_as_linear)
    );
    assert!(mean(&undone) < 0.05, "{:.3} px", mean(&undone));
    assert!(
        mean(&taken_as_linear) > mean(&undone),
        "{taken_as_linear:?}"
    );
}
