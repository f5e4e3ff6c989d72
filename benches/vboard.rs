//! Benchmark of V-board detection and fitting: `cargo bench --bench vboard`.
//!
//! A plain release bench binary (no harness crate): it simulates one 15-pose session once,
//! then times each stage over repeated runs and prints the median and spread. Timings on a
//! shared 2-core machine are noisy; compare figures from the same run.

use std::hint::black_box;
use std::time::Instant;

use lidarcam::calib::homography;
use lidarcam::calib::vboard::{PoseObservation, VBoardCalibrationConfig, calibrate_lidar};
use lidarcam::rig::default_rig;
use lidarcam::sim::{VBoardSessionConfig, simulate_vboard_session};
use lidarcam::vboard::image::{ImageDetectorConfig, detect_in_image};
use lidarcam::vboard::scan::{ScanDetectorConfig, detect_in_scans};

fn time<T>(name: &str, per: &str, reps: usize, mut f: impl FnMut() -> T) {
    let mut samples: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            black_box(f());
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    samples.sort_by(|a, b| a.total_cmp(b));
    let med = samples[samples.len() / 2];
    println!(
        "{name:<46} {med:>9.3} ms {per:<14} (min {:.3}, max {:.3}, {reps} runs)",
        samples[0],
        samples[samples.len() - 1]
    );
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --all-targets` builds and runs it with no
    // arguments: keep that run short.
    let quick = !std::env::args().any(|a| a == "--bench");
    let reps = if quick { 1 } else { 15 };
    let rig = default_rig();
    let board = rig.vboard.clone().unwrap();
    let cam = rig.cameras[0].model().unwrap();
    let sim = simulate_vboard_session(&rig, &VBoardSessionConfig::new(15, 1)).unwrap();
    let pose = &sim.poses[0];
    let scans = &pose.scans["lidar_low"];
    println!(
        "V-board stages on a 15-pose simulated session (640x480 image, {} A1 scans a pose):",
        scans.len()
    );
    time(
        "scan detection (one pose, all scans)",
        "per pose",
        reps * 4,
        || detect_in_scans(scans, &board, &ScanDetectorConfig::default()).unwrap(),
    );
    time(
        "image detection (one 640x480 image)",
        "per image",
        reps * 4,
        || {
            detect_in_image(
                &pose.image,
                &board,
                Some(&cam),
                &ImageDetectorConfig::default(),
            )
            .unwrap()
        },
    );
    let images: Vec<_> = sim
        .poses
        .iter()
        .map(|p| {
            detect_in_image(
                &p.image,
                &board,
                Some(&cam),
                &ImageDetectorConfig::default(),
            )
            .unwrap()
        })
        .collect();
    let obs: Vec<PoseObservation> = sim
        .poses
        .iter()
        .zip(&images)
        .map(|(p, im)| PoseObservation {
            pose: p.index,
            scan: detect_in_scans(
                &p.scans["lidar_low"],
                &board,
                &ScanDetectorConfig::default(),
            )
            .unwrap(),
            image: im,
        })
        .collect();
    let src: Vec<_> = obs
        .iter()
        .flat_map(|o| [o.scan.ends[0], o.scan.apex, o.scan.ends[1]])
        .collect();
    let dst: Vec<_> = obs
        .iter()
        .flat_map(|o| {
            [
                o.image.fold_pixel(0.12),
                o.image.fold_pixel(0.12),
                o.image.fold_pixel(0.12),
            ]
        })
        .collect();
    let dst: Vec<_> = dst
        .iter()
        .enumerate()
        .map(|(i, p)| p + nalgebra::Vector2::new(i as f64, 0.0))
        .collect();
    time(
        "normalised DLT (45 correspondences)",
        "per fit",
        reps * 50,
        || homography::dlt(&src, &dst).unwrap(),
    );
    let cfg = VBoardCalibrationConfig::default();
    time(
        "one LiDAR: fit + extrinsic + leave-one-out",
        "per LiDAR",
        reps,
        || calibrate_lidar("lidar_low", &obs, &board, Some(&cam), &cfg).unwrap(),
    );
    let no_k: Vec<PoseObservation> = obs.clone();
    time(
        "one LiDAR without intrinsics (homography only)",
        "per LiDAR",
        reps,
        || calibrate_lidar("lidar_low", &no_k, &board, None, &cfg).unwrap(),
    );
}
