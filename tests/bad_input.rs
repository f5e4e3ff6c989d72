//! Bad input: clear errors, non-zero exits, no panics; usable poses still calibrate.

use std::path::{Path, PathBuf};

use lidarcam::session::Session;

use crate::common;
use crate::end_to_end::tempdir;

use crate::common::lidarcam;

fn rig_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/kobuki-two-rplidar.toml")
}

/// `lidarcam calibrate vboard` with the default rig on `data`, plus `extra` arguments.
fn calibrate_cli(data: &Path, extra: &[&str]) -> (bool, String, String) {
    let rig = rig_path();
    let mut args = vec![
        "calibrate",
        "vboard",
        "--rig",
        rig.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    lidarcam(&args)
}

fn write_session(name: &str, poses: usize, seed: u64) -> PathBuf {
    let sim = common::session(poses, seed);
    let dir = tempdir(name);
    Session::write(&dir, &sim.camera, &sim.lidars, &sim.poses, Some(&sim.truth)).unwrap();
    dir
}

#[test]
fn missing_data_directory_and_rig_are_named() {
    let _exclusive = crate::common::cpu_exclusive();
    let (ok, _, err) = lidarcam(&[
        "calibrate",
        "vboard",
        "--rig",
        rig_path().to_str().unwrap(),
        "--data",
        "/nonexistent/session",
    ]);
    assert!(!ok);
    assert!(err.contains("/nonexistent/session/session.toml"), "{err}");
    let (ok, _, err) = lidarcam(&[
        "calibrate",
        "vboard",
        "--rig",
        "/nonexistent/rig.toml",
        "--data",
        "/tmp",
    ]);
    assert!(!ok);
    assert!(
        err.contains("cannot read rig file /nonexistent/rig.toml"),
        "{err}"
    );
    assert!(!err.contains("panicked"));
}

#[test]
fn rig_with_a_wrong_key_is_refused_with_key_and_line() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("badrig");
    let text =
        std::fs::read_to_string(rig_path())
            .unwrap()
            .replacen("fx = 500.0", "fxx = 500.0", 1);
    let line = text.lines().position(|l| l.starts_with("fxx")).unwrap() + 1;
    let path = dir.join("rig.toml");
    std::fs::write(&path, text).unwrap();
    let (ok, _, err) = lidarcam(&[
        "calibrate",
        "vboard",
        "--rig",
        path.to_str().unwrap(),
        "--data",
        dir.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(
        err.contains("fxx") && err.contains(&format!("line {line}")),
        "{err}"
    );
}

#[test]
fn unreadable_files_in_a_session_are_named() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = write_session("broken-files", 4, 21);
    std::fs::write(
        dir.join("pose_001/lidar_high.json"),
        b"{\"scans\": [{\"stamp\": 0.0,",
    )
    .unwrap();
    let (ok, _, err) = calibrate_cli(&dir, &[]);
    assert!(!ok);
    assert!(
        err.contains("pose_001/lidar_high.json") && err.contains("line 1"),
        "{err}"
    );
    std::fs::write(dir.join("pose_001/lidar_high.json"), b"{}").unwrap();
    std::fs::write(dir.join("pose_002/camera.png"), b"not a png").unwrap();
    let (ok, _, err) = calibrate_cli(&dir, &[]);
    assert!(!ok);
    assert!(
        err.contains("lidar_high.json") || err.contains("camera.png"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn too_few_poses_is_a_clear_error() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = write_session("too-few", 3, 22);
    let (ok, _, err) = calibrate_cli(&dir, &[]);
    assert!(!ok);
    assert!(
        err.contains("only 3 usable poses, at least 4 are needed"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn board_missing_from_some_poses_is_reported_and_the_rest_calibrate() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = write_session("missing-board", 8, 23);
    // Pose 2's image shows no board (a grey picture), pose 5's low LiDAR saw nothing.
    let grey = image::RgbImage::from_pixel(640, 480, image::Rgb([128, 128, 128]));
    grey.save(dir.join("pose_002/camera.png")).unwrap();
    let empty = lidarcam::session::read_scans(&dir.join("pose_005/lidar_low.json"))
        .unwrap()
        .into_iter()
        .map(|mut s| {
            s.ranges.iter_mut().for_each(|r| *r = 0.0);
            s
        })
        .collect();
    std::fs::write(
        dir.join("pose_005/lidar_low.json"),
        serde_json::to_vec(&lidarcam::session::ScanFile { scans: empty }).unwrap(),
    )
    .unwrap();
    let (ok, out, err) = calibrate_cli(&dir, &["--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let skipped = v["skipped"].as_array().unwrap();
    assert!(
        skipped
            .iter()
            .any(|s| s["pose"] == 2 && s["sensor"] == "camera"),
        "{out}"
    );
    assert!(
        skipped
            .iter()
            .any(|s| s["pose"] == 5 && s["sensor"] == "lidar_low"),
        "{out}"
    );
    let lidars = v["lidars"].as_array().unwrap();
    let low = lidars.iter().find(|l| l["name"] == "lidar_low").unwrap();
    let high = lidars.iter().find(|l| l["name"] == "lidar_high").unwrap();
    assert_eq!(low["poses_used"], 6);
    assert_eq!(high["poses_used"], 7);
    for l in lidars {
        for key in [
            "name",
            "poses_used",
            "correspondences",
            "homography",
            "train_rms_px",
            "heldout_rms_px",
            "extrinsic",
        ] {
            assert!(!l[key].is_null(), "missing {key}");
        }
        assert_eq!(l["homography"].as_array().unwrap().len(), 9);
        assert_eq!(l["homography"][8], 1.0);
        assert!(l["extrinsic"]["translation_m"].as_array().unwrap().len() == 3);
        assert!(l["extrinsic"]["quaternion_xyzw"].as_array().unwrap().len() == 4);
        for key in [
            "rotation_error_deg",
            "translation_error_cm",
            "heldout_truth_rms_px",
        ] {
            assert!(l[key].as_f64().is_some(), "missing {key}");
        }
    }
    // The outputs exist beside the default result path.
    assert!(dir.join("calibrated-rig.toml").exists());
    assert!(dir.join("camera_camera_info.yaml").exists());
    assert!(
        std::fs::read_to_string(dir.join("static_transforms.sh"))
            .unwrap()
            .contains("--child-frame-id lidar_low")
    );
    assert!(dir.join("overlays/pose_007.png").exists());
    // Kalibr's camchain: the rig's intrinsics, and each LiDAR's T_cam_lidar is its extrinsic.
    let camchain = std::fs::read_to_string(dir.join("camera_camchain.yaml")).unwrap();
    let read = lidarcam::camera_info::parse_calibration_yaml(&camchain, &[]).unwrap();
    assert_eq!(
        Some(read.intrinsics),
        common::rig().cameras[0].intrinsics,
        "{camchain}"
    );
    let doc: serde_norway::Value = serde_norway::from_str(&camchain).unwrap();
    for l in lidars {
        let name = l["name"].as_str().unwrap();
        let rows = doc["cam0"]["T_cam_lidar"][name].as_sequence().unwrap();
        for (k, t) in l["extrinsic"]["translation_m"]
            .as_array()
            .unwrap()
            .iter()
            .enumerate()
        {
            let m = rows[k][3].as_f64().unwrap();
            assert!((m - t.as_f64().unwrap()).abs() < 1e-9, "{name}: {camchain}");
        }
    }
    // The calibrated rig loads again.
    lidarcam::rig::Rig::load(&dir.join("calibrated-rig.toml")).unwrap();
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn nearly_collinear_poses_are_refused() {
    let _exclusive = crate::common::cpu_exclusive();
    use lidarcam::calib::vboard::{
        CalibError, PoseObservation, VBoardCalibrationConfig, calibrate_lidar,
    };
    use lidarcam::vboard::image::{ImageDetectorConfig, detect_in_image};
    use lidarcam::vboard::scan::{ScanDetectorConfig, detect_in_scans};
    let sim = common::session(6, 24);
    let rig = common::rig();
    let board = rig.vboard.as_ref().unwrap();
    let cam = rig.cameras[0].model().unwrap();
    let images: Vec<_> = sim
        .poses
        .iter()
        .map(|p| {
            detect_in_image(&p.image, board, Some(&cam), &ImageDetectorConfig::default()).unwrap()
        })
        .collect();
    // Every pose keeps the first pose's scans: the board never moved for the LiDAR.
    let scan = detect_in_scans(
        &sim.poses[0].scans["lidar_low"],
        board,
        &ScanDetectorConfig::default(),
    )
    .unwrap();
    let obs: Vec<PoseObservation> = images
        .iter()
        .enumerate()
        .map(|(i, im)| PoseObservation {
            pose: i,
            scan: scan.clone(),
            image: im,
        })
        .collect();
    let err = calibrate_lidar(
        "lidar_low",
        &obs,
        board,
        Some(&cam),
        &VBoardCalibrationConfig::default(),
    )
    .unwrap_err();
    assert!(matches!(err, CalibError::NearlyCollinear { .. }), "{err}");
    assert!(err.to_string().contains("nearly collinear"));
}

#[test]
fn sim_and_calibrate_commands_round_trip() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("cli");
    let data = dir.join("session");
    let (ok, _, err) = lidarcam(&[
        "sim",
        "vboard",
        "--rig",
        rig_path().to_str().unwrap(),
        "--poses",
        "5",
        "--seed",
        "3",
        "--scans",
        "12",
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(data.join("truth.toml").exists() && data.join("pose_004/lidar_high.json").exists());
    let out_rig = dir.join("result/rig.toml");
    let (ok, out, err) = lidarcam(&[
        "calibrate",
        "vboard",
        "--rig",
        rig_path().to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--out",
        out_rig.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(
        out.contains("lidar_low") && out.contains("held-out"),
        "{out}"
    );
    assert!(out_rig.exists() && dir.join("result/overlays/pose_000.png").exists());
    std::fs::remove_dir_all(&dir).ok();
}
