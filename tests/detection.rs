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
