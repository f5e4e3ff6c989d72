//! Board detection against the simulator's truth.

use lidarcam::sim::vboard::true_crossings;
use lidarcam::vboard::scan::{ScanDetectorConfig, detect_in_scans};

use crate::common;

#[test]
fn scan_detection_finds_apex_and_ends_near_truth() {
    let s = common::session(6, 11);
    let board = common::rig().vboard.unwrap();
    let mut apex_err = Vec::new();
    let mut end_err = Vec::new();
    for pose in &s.poses {
        for lidar in &s.lidars {
            let det = detect_in_scans(&pose.scans[lidar], &board, &ScanDetectorConfig::default()).unwrap();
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
    assert!(max_apex < 0.006, "apex error up to {:.1} mm", max_apex * 1e3);
    assert!(rms_end < 0.006, "end RMS error {:.1} mm", rms_end * 1e3);
}
