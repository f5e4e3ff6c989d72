//! Right causes, said once (issue 14, item 8): each failure names its own cause, and an
//! error's chain never says a cause twice. Through the built binary.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use lidarcam::session::Session;
use lidarcam::sim::checkerboard::{CheckerboardSimConfig, simulate_checkerboard, write_shot};

use crate::common::lidarcam;
use crate::end_to_end::tempdir;
use crate::map::drive;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The `error: ` line of `stderr`, checked for no panic and no clause said twice.
fn error_line(stderr: &str) -> String {
    assert!(!stderr.contains("panicked"), "{stderr}");
    let line = stderr
        .lines()
        .find_map(|l| l.strip_prefix("error: "))
        .unwrap_or_else(|| panic!("no error line in {stderr}"))
        .to_string();
    let clauses: Vec<&str> = line.split(": ").map(str::trim).collect();
    for (i, c) in clauses.iter().enumerate() {
        // Short clauses ("byte 12") may recur legitimately; a repeated cause is longer.
        if c.len() >= 12 {
            assert!(
                !clauses[i + 1..].iter().any(|d| d.contains(c)),
                "`{c}` said twice in: {line}"
            );
        }
    }
    line
}

#[test]
fn errors_say_each_cause_once() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("causes-once");
    let d = s(&dir);
    // The map's output folder apart from its inputs (an output over an input is refused first).
    let out_dir = dir.join("map-out");
    let o = s(&out_dir);
    let eisdir = std::io::Error::from_raw_os_error(libc::EISDIR).to_string();
    let enoent = std::io::Error::from_raw_os_error(libc::ENOENT).to_string();
    let rig = Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/kobuki-two-rplidar.toml");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        // A rig that is a directory.
        (vec!["map", "--rig", d, "--log", d, "--out", o], &eisdir),
        (
            vec!["calibrate", "vboard", "--rig", d, "--data", d],
            &eisdir,
        ),
        // A capture that is a directory.
        (vec!["lidar", "decode", "--input", d], &eisdir),
        // A session without a manifest.
        (
            vec!["calibrate", "vboard", "--rig", s(&rig), "--data", d],
            &enoent,
        ),
        // An image that is a directory.
        (vec!["contour", "detect", "--image", d], &eisdir),
    ];
    for (args, cause) in cases {
        let (ok, _, err) = lidarcam(&args);
        assert!(!ok, "{args:?}");
        let line = error_line(&err);
        assert_eq!(
            line.matches(cause).count(),
            1,
            "{args:?}: the cause once: {line}"
        );
    }
}

#[test]
fn max_frames_zero_is_no_frames_requested() {
    let _exclusive = crate::common::cpu_exclusive();
    let (log, rig) = drive();
    let out = tempdir("causes-max0");
    let (ok, _, err) = lidarcam(&[
        "map",
        "--rig",
        s(rig),
        "--log",
        s(log),
        "--out",
        s(&out),
        "--max-frames",
        "0",
    ]);
    assert!(!ok);
    let line = error_line(&err);
    assert!(line.contains("no frames requested"), "{line}");
    assert!(!line.contains("lacks"), "{line}");
}

fn map_args<'a>(rig: &'a Path, log: &'a str, out: &'a Path, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = vec![
        "map",
        "--rig",
        s(rig),
        "--log",
        log,
        "--out",
        s(out),
        "--json",
    ];
    args.extend_from_slice(extra);
    args
}

#[test]
fn max_frames_n_maps_at_most_n_frames() {
    let _exclusive = crate::common::cpu_exclusive();
    let (log, rig) = drive();
    let out = tempdir("causes-maxn");
    for n in [1usize, 3] {
        let cap = n.to_string();
        let (ok, stdout, err) = lidarcam(&map_args(rig, s(log), &out, &["--max-frames", &cap]));
        assert!(ok, "{err}");
        let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        let frames = v["frames"].as_u64().unwrap() as usize;
        assert!(
            frames >= 1 && frames <= n,
            "--max-frames {n}: {frames} frames"
        );
    }
}

#[test]
fn an_odometry_topic_of_another_type_is_named_with_its_type() {
    let _exclusive = crate::common::cpu_exclusive();
    let (log, rig) = drive();
    let out = tempdir("causes-tf");
    let (ok, _, err) = lidarcam(&map_args(rig, s(log), &out, &["--odom-topic", "/tf"]));
    assert!(!ok);
    let line = error_line(&err);
    assert!(line.contains("/tf is of type"), "{line}");
    assert!(line.contains("TFMessage"), "{line}");
    assert!(!line.contains("could be paired"), "{line}");
}

/// `lidarcam map` with `stdin` as its standard input.
fn map_from_stdin(rig: &Path, log_arg: &str, out: &Path, stdin: Stdio) -> (bool, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_lidarcam"))
        .args(map_args(rig, log_arg, out, &["--max-frames", "2"]))
        .stdin(stdin)
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into(),
        String::from_utf8_lossy(&o.stderr).into(),
    )
}

#[test]
fn a_log_through_stdin_or_a_fifo_is_read_as_a_stream() {
    let _exclusive = crate::common::cpu_exclusive();
    let (log, rig) = drive();
    let out = tempdir("causes-stdin");
    // A pipe on stdin (`cat drive.mcap | lidarcam map --log /dev/stdin`).
    let mut cat = Command::new("cat")
        .arg(log)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let pipe = cat.stdout.take().unwrap();
    let (ok, stdout, err) = map_from_stdin(rig, "/dev/stdin", &out, Stdio::from(pipe));
    cat.wait().unwrap();
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert!(v["frames"].as_u64().unwrap() >= 1, "{v}");
    assert_eq!(v["log"], "/dev/stdin");
    assert_eq!(v["format"], "mcap");

    // A FIFO a writer fills.
    let fifo = tempdir("causes-fifo").join("log.fifo");
    let _ = std::fs::remove_file(&fifo);
    let c = std::ffi::CString::new(s(&fifo)).unwrap();
    // SAFETY: a NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let (f2, bytes) = (fifo.clone(), std::fs::read(log).unwrap());
    let writer = std::thread::spawn(move || {
        let mut w = std::fs::OpenOptions::new().write(true).open(f2).unwrap();
        let _ = w.write_all(&bytes);
    });
    let (ok, stdout, err) = map_from_stdin(rig, s(&fifo), &out, Stdio::null());
    writer.join().unwrap();
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert!(v["frames"].as_u64().unwrap() >= 1, "{v}");

    // Junk on stdin is refused from its first bytes, with the format's cause.
    // (Kept out of the output folder: stdin naming a file there is refused as an overlap.)
    let junk = tempdir("causes-junk").join("junk.bin");
    std::fs::write(&junk, vec![0x5au8; 4096]).unwrap();
    let (ok, _, err) = map_from_stdin(
        rig,
        "/dev/stdin",
        &out,
        Stdio::from(std::fs::File::open(&junk).unwrap()),
    );
    assert!(!ok);
    let line = error_line(&err);
    assert!(line.contains("not an MCAP file"), "{line}");
    // A device that is not a pipe is refused, not read for ever.
    let (ok, _, err) = map_from_stdin(rig, "/dev/zero", &out, Stdio::null());
    assert!(!ok);
    assert!(error_line(&err).contains("not a regular file"), "{err}");
}

/// A simulated checkerboard shot written to a fresh directory: (dir, rig, cloud, image).
fn checkerboard_shot(name: &str) -> (PathBuf, String, PathBuf, String) {
    let shot = simulate_checkerboard(&CheckerboardSimConfig::new(
        lidarcam::lidar3d::Lidar3dModel::Avia,
        3,
    ));
    let dir = tempdir(name);
    write_shot(&shot, &dir).unwrap();
    let rig = dir.join("rig.toml").display().to_string();
    let image = dir.join("image.png").display().to_string();
    (dir.clone(), rig, dir.join("cloud.pcd"), image)
}

fn calibrate(rig: &str, cloud: &Path, image: &str, extra: &[&str]) -> (bool, String, String) {
    let mut args = vec![
        "calibrate",
        "checkerboard",
        "--rig",
        rig,
        "--cloud",
        s(cloud),
        "--image",
        image,
        "--json",
    ];
    args.extend_from_slice(extra);
    lidarcam(&args)
}

#[test]
fn the_time_window_counts_from_the_first_point_and_clouds_without_intensity_are_named() {
    let _exclusive = crate::common::cpu_exclusive();
    let (dir, rig, cloud_path, image) = checkerboard_shot("causes-window");
    let cloud = lidarcam::pointcloud::read_cloud(&cloud_path).unwrap();
    let t0 = cloud
        .time
        .as_ref()
        .unwrap()
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    // The same shot stamped in Unix time (as many drivers stamp points).
    let mut epoch = cloud.clone();
    for t in epoch.time.as_mut().unwrap() {
        *t += 1.7e9 - t0;
    }
    let epoch_path = dir.join("epoch.pcd");
    lidarcam::pointcloud::write_cloud(&epoch_path, &epoch).unwrap();
    let (ok, own, err) = calibrate(&rig, &cloud_path, &image, &["--window", "0.5"]);
    assert!(ok, "{err}");
    let (ok, shifted, err) = calibrate(&rig, &epoch_path, &image, &["--window", "0.5"]);
    assert!(
        ok,
        "a window from the first point keeps half the shot: {err}"
    );
    let points = |out: &str| {
        let v: serde_json::Value = serde_json::from_str(out).unwrap();
        v["shots"][0]["board_points"].as_u64().unwrap()
    };
    // The same points are kept whatever the clock's base (an independent count: the window's
    // points by their own times).
    let kept = cloud
        .time
        .as_ref()
        .unwrap()
        .iter()
        .filter(|&&t| t >= t0 && t < t0 + 0.5)
        .count();
    assert!(kept > 0 && kept < cloud.points.len());
    let (a, b) = (points(&own), points(&shifted));
    assert!(
        a.abs_diff(b) <= a / 100 + 1,
        "{a} and {b} board points with the same window"
    );

    // A window that keeps nothing says so, not "image unusable".
    let mut late = cloud.clone();
    for t in late.time.as_mut().unwrap() {
        *t = f64::NAN;
    }
    let late_path = dir.join("nan-times.pcd");
    lidarcam::pointcloud::write_cloud(&late_path, &late).unwrap();
    let (ok, _, err) = calibrate(&rig, &late_path, &image, &["--window", "0.5"]);
    assert!(!ok);
    let line = error_line(&err);
    assert!(line.contains("time window empty"), "{line}");
    assert!(!line.contains("unusable"), "{line}");

    // No intensity field: its own cause.
    let mut bare = cloud.clone();
    bare.intensity = None;
    let bare_path = dir.join("no-intensity.pcd");
    lidarcam::pointcloud::write_cloud(&bare_path, &bare).unwrap();
    let (ok, _, err) = calibrate(&rig, &bare_path, &image, &[]);
    assert!(!ok);
    let line = error_line(&err);
    assert!(line.contains("no intensity field"), "{line}");
    assert!(!line.contains("unusable"), "{line}");
}

#[test]
fn two_poses_with_one_index_are_named_with_both_files() {
    let _exclusive = crate::common::cpu_exclusive();
    let sim = crate::common::session(3, 1);
    let dir = tempdir("causes-dup-pose");
    Session::write(&dir, &sim.camera, &sim.lidars, &sim.poses, Some(&sim.truth)).unwrap();
    let manifest = dir.join("session.toml");
    let mut m: lidarcam::session::Manifest =
        toml::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
    m.poses[2].index = m.poses[0].index;
    let (first, second) = (m.poses[0].image.clone(), m.poses[2].image.clone());
    std::fs::write(&manifest, toml::to_string(&m).unwrap()).unwrap();
    let rig = Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/kobuki-two-rplidar.toml");
    let (ok, _, err) = lidarcam(&["calibrate", "vboard", "--rig", s(&rig), "--data", s(&dir)]);
    assert!(!ok);
    let line = error_line(&err);
    assert!(line.contains("two poses have index"), "{line}");
    assert!(line.contains(&first) && line.contains(&second), "{line}");
}

#[test]
fn a_model_of_another_output_shape_is_refused_with_its_shape() {
    let _exclusive = crate::common::cpu_exclusive();
    let (log, rig) = drive();
    let out = tempdir("causes-model");
    // tools/wrong_output_onnx.py: the detector's input, a 2x2 average pool's output.
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/wrong-output.onnx");
    let (ok, _, err) = lidarcam(&map_args(rig, s(log), &out, &["--model", s(&model)]));
    assert!(!ok);
    let line = error_line(&err);
    assert!(line.contains("the model gives [1, 3, 160, 160]"), "{line}");
    assert!(!line.contains("could be paired"), "{line}");
}
