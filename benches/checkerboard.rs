//! Single-shot checkerboard calibration: accuracy over seeds and speed per stage, on one core.
//! `cargo bench --bench checkerboard` (5 seeds; without `--bench`, 2 seeds as a smoke run).
//!
//! Per seed: a simulated Avia shot (1 s, default scene), then the whole pipeline timed on one
//! thread: camera-image detection, intensity image, intensity-image detection, plane, lattice
//! matching and pattern fit, EPnP + LM. Accuracy against the truth: rotation, translation,
//! held-out reprojection (cloud points away from the board, estimate against truth), with
//! the pattern-fit corners (ours) and the lifted corners (the paper's way). The camera images
//! are written to `target/checkerboard-bench/` so that `tools/opencv_chessboard.py` can time
//! OpenCV's `findChessboardCornersSB` on the same images.

use std::time::Instant;

use lidarcam::calib::checkerboard::{CheckerboardOptions, LidarCorners, analyse_shot, solve};
use lidarcam::checkerboard::{BoardSpec, DetectOptions, detect_checkerboard, gray_f32};
use lidarcam::geometry::rotation_error_deg;
use lidarcam::lidar3d::{Lidar3dModel, intensity_image};
use lidarcam::sim::checkerboard::{CheckerboardSimConfig, heldout_errors, simulate_checkerboard};

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// seed, method, rotation deg, translation cm, held-out px, corners, seconds.
type Row = (u64, LidarCorners, f64, f64, f64, usize, f64);

fn main() {
    let quick = !std::env::args().any(|a| a == "--bench");
    let seeds: Vec<u64> = if quick { vec![1, 2] } else { (1..=5).collect() };
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build_global()
        .expect("one thread");
    let out_dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/checkerboard-bench");
    std::fs::create_dir_all(&out_dir).expect("bench output folder");
    let mut stages: [Vec<f64>; 4] = Default::default();
    let mut camera_rms = Vec::new();
    let mut rows = Vec::new();
    for &seed in &seeds {
        let shot = simulate_checkerboard(&CheckerboardSimConfig::new(Lidar3dModel::Avia, seed));
        shot.image
            .save(out_dir.join(format!("{seed:02}.png")))
            .expect("image written");
        let truth_csv: String = shot
            .truth
            .corners
            .iter()
            .map(|c| format!("{},{},{},{}\n", c.i, c.j, c.camera_px[0], c.camera_px[1]))
            .collect();
        std::fs::write(out_dir.join(format!("{seed:02}.csv")), truth_csv).expect("truth written");
        let cam = shot.rig.cameras[0].model().expect("intrinsics");
        let board = shot.truth.board;
        let spec = BoardSpec {
            inner_cols: board.inner_cols,
            inner_rows: board.inner_rows,
            square_m: board.square_m,
        };
        let projection = Lidar3dModel::Avia.default_projection();
        let truth = shot.truth.camera_from_lidar();
        for method in [LidarCorners::Fitted, LidarCorners::Lifted] {
            let mut options = CheckerboardOptions::new(projection);
            options.lidar_corners = method;
            // The whole pipeline, image decoding excluded (the image is in memory).
            let t0 = Instant::now();
            let gray = gray_f32(&image::DynamicImage::ImageRgb8(shot.image.clone()));
            let analysis = analyse_shot(0, &cam, &board, &gray, &shot.cloud, None, &options);
            let result = analysis.and_then(|a| solve(&cam, &[a]).map(|c| (a_matched(&c), c)));
            let total = t0.elapsed().as_secs_f64();
            match result {
                Ok((matched, c)) => {
                    let p = c.camera_from_lidar;
                    let rot = rotation_error_deg(&p.rotation, &truth.rotation);
                    let trans = (p.translation.vector - truth.translation.vector).norm() * 100.0;
                    let held = heldout_errors(&shot.truth, &cam, &shot.cloud, &p)
                        .map_or(f64::NAN, |h| h.0);
                    rows.push((seed, method, rot, trans, held, matched, total));
                }
                Err(e) => println!("seed {seed} {method:?}: failed: {e}"),
            }
        }
        // Stage timings (fitted corners).
        let t = Instant::now();
        let gray = gray_f32(&image::DynamicImage::ImageRgb8(shot.image.clone()));
        let det = detect_checkerboard(&gray, &spec, &DetectOptions::camera());
        stages[0].push(t.elapsed().as_secs_f64() * 1e3);
        if let Ok(det) = det {
            let errors: Vec<f64> = det
                .corners
                .iter()
                .map(|c| {
                    shot.truth
                        .corners
                        .iter()
                        .map(|t| {
                            (c.pixel - nalgebra::Point2::new(t.camera_px[0], t.camera_px[1])).norm()
                        })
                        .fold(f64::INFINITY, f64::min)
                })
                .collect();
            camera_rms.push(lidarcam::geometry::rms(errors.iter().copied()));
        }
        let t = Instant::now();
        let img = intensity_image(&shot.cloud, &projection);
        stages[1].push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let _ = detect_checkerboard(&img.image, &spec, &DetectOptions::lidar_intensity());
        stages[2].push(t.elapsed().as_secs_f64() * 1e3);
    }
    println!("seed  corners  matched  rotation deg  translation cm  held-out mean px  seconds");
    for &(seed, method, rot, trans, held, matched, total) in &rows {
        println!(
            "{seed:>4}  {:<7}  {matched:>7}  {rot:>12.4}  {trans:>14.3}  {held:>16.3}  {total:>7.3}",
            match method {
                LidarCorners::Fitted => "fitted",
                LidarCorners::Lifted => "lifted",
                LidarCorners::Panel => "panel",
            }
        );
    }
    for method in [LidarCorners::Fitted, LidarCorners::Lifted] {
        let pick = |f: &dyn Fn(&Row) -> f64| {
            let mut v: Vec<f64> = rows.iter().filter(|r| r.1 == method).map(f).collect();
            if v.is_empty() {
                f64::NAN
            } else {
                median(&mut v)
            }
        };
        println!(
            "median over {} seeds, {method:?} corners: rotation {:.4} deg, translation {:.3} cm, held-out mean {:.3} px, whole pipeline {:.3} s on one core",
            seeds.len(),
            pick(&|r| r.2),
            pick(&|r| r.3),
            pick(&|r| r.4),
            pick(&|r| r.6),
        );
    }
    println!(
        "stages (median ms, one core): camera detection {:.1}, intensity image {:.1}, intensity-image detection {:.1}",
        median(&mut stages[0]),
        median(&mut stages[1]),
        median(&mut stages[2])
    );
    println!(
        "camera corners against the truth: median RMS {:.4} px over {} images",
        median(&mut camera_rms),
        camera_rms.len()
    );
    println!(
        "camera images and truth CSVs for tools/opencv_chessboard.py: {}",
        out_dir.display()
    );
    vlp16_sessions(quick);
}

/// Issue 15's many-shot session: a VLP-16 and a 1920x1200 equidistant camera, 20 shots of a
/// 6 x 8 inner-corner, 100 mm board on a 1000 x 800 mm panel 2.5-6 m away (5 seeds; the
/// smoke run 1 seed of 5 shots). Timed on one core: every shot's detection and panel fit,
/// then the joint solve with its placement labelling, drops and jackknife. Also each shot
/// alone, calibrated by itself.
fn vlp16_sessions(quick: bool) {
    let (seeds, shots): (Vec<u64>, u64) = if quick {
        (vec![1], 5)
    } else {
        ((1..=5).collect(), 20)
    };
    let (mut joint_rot, mut joint_trans, mut joint_s) = (Vec::new(), Vec::new(), Vec::new());
    let (mut one_rot, mut one_trans) = (Vec::new(), Vec::new());
    for &seed in &seeds {
        let mut sims = Vec::new();
        for k in 0..shots {
            let mut config = CheckerboardSimConfig::panel_session(Lidar3dModel::Vlp16, seed);
            config.lens = lidarcam::camera::LensModel::Equidistant;
            config.shot = k;
            if quick {
                config.samples_per_side = 2;
            }
            sims.push(simulate_checkerboard(&config));
        }
        let rig = &sims[0].rig;
        let cam = rig.cameras[0].model().expect("intrinsics");
        let nominal = rig.cameras[0]
            .base_from_camera
            .to_pose()
            .expect("pose")
            .inverse()
            * rig
                .lidar3d
                .as_ref()
                .and_then(|l| l.base_from_lidar.as_ref())
                .expect("nominal")
                .to_pose()
                .expect("pose");
        let truth = sims[0].truth.camera_from_lidar();
        let options = CheckerboardOptions::for_model(Lidar3dModel::Vlp16);
        let start = Instant::now();
        let analyses: Vec<_> = sims
            .iter()
            .enumerate()
            .filter_map(|(k, s)| {
                let gray = gray_f32(&image::DynamicImage::ImageRgb8(s.image.clone()));
                analyse_shot(
                    k,
                    &cam,
                    &s.truth.board,
                    &gray,
                    &s.cloud,
                    Some(&nominal),
                    &options,
                )
                .ok()
            })
            .collect();
        let calib = solve(&cam, &analyses);
        let seconds = start.elapsed().as_secs_f64();
        let Ok(calib) = calib else {
            println!(
                "vlp-16 seed {seed}: no calibration ({} shots read)",
                analyses.len()
            );
            continue;
        };
        let err = |p: &lidarcam::geometry::Pose3| {
            (
                rotation_error_deg(&p.rotation, &truth.rotation),
                (p.translation.vector - truth.translation.vector).norm() * 100.0,
            )
        };
        let (rot, trans) = err(&calib.camera_from_lidar);
        println!(
            "vlp-16 seed {seed}: {} of {shots} shots read, {} used; rotation {rot:.4} deg, translation {trans:.3} cm; one sigma {:?} deg, {:?} m; {seconds:.2} s on one core",
            analyses.len(),
            calib.shots_used.len(),
            calib
                .sigma_rotation_deg
                .map(|s| s.map(|v| (v * 1e4).round() / 1e4)),
            calib
                .sigma_translation_m
                .map(|s| s.map(|v| (v * 1e5).round() / 1e5)),
        );
        joint_rot.push(rot);
        joint_trans.push(trans);
        joint_s.push(seconds);
        for a in &analyses {
            if let Ok(c) = solve(&cam, std::slice::from_ref(a)) {
                let (r, t) = err(&c.camera_from_lidar);
                one_rot.push(r);
                one_trans.push(t);
            }
        }
    }
    if joint_rot.is_empty() {
        return;
    }
    println!(
        "vlp-16, {shots} panel shots: median over {} seeds rotation {:.4} deg, translation {:.3} cm, {:.2} s on one core",
        joint_rot.len(),
        median(&mut joint_rot),
        median(&mut joint_trans),
        median(&mut joint_s)
    );
    let n = one_rot.len();
    println!(
        "vlp-16, one panel shot alone: median over {n} shots rotation {:.3} deg, translation {:.2} cm (90th percentile {:.3} deg, {:.2} cm)",
        median(&mut one_rot),
        median(&mut one_trans),
        one_rot[(n * 9 / 10).min(n - 1)],
        one_trans[(n * 9 / 10).min(n - 1)]
    );
}

fn a_matched(c: &lidarcam::calib::checkerboard::CheckerboardCalibration) -> usize {
    c.corners_used
}
