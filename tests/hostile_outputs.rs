//! Outputs (issue 14, item 2): no command writes over one of its own inputs (by the same path,
//! a symlink, a hard link or `a/../a`), and a command killed while it writes leaves each
//! output as it was or absent, never half-written. Item 3 as seen from the command line: one
//! bad view costs one view, images of the wrong size are refused with both sizes, and pose
//! files with the `null` ranges of `lidar scan --json` load.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use lidarcam::map::write::MAP_FILES;

use crate::common::lidarcam;
use crate::end_to_end::tempdir;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn rig_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/kobuki-two-rplidar.toml")
}

/// Runs a command that must refuse its output: not 0, the reason named, no panic, and the
/// input byte-for-byte as before.
fn assert_refused(what: &str, args: &[&str], input: &Path) {
    let before = std::fs::read(input).unwrap();
    let (ok, out, err) = lidarcam(args);
    assert!(!ok, "{what}: exit 0\n{out}{err}");
    assert!(
        err.contains("refusing to write"),
        "{what}: the overlap is not named\n{err}"
    );
    assert!(!err.contains("panicked"), "{what}: {err}");
    assert_eq!(
        std::fs::read(input).unwrap(),
        before,
        "{what}: the input changed"
    );
}

#[test]
fn no_command_writes_over_its_input() {
    let _exclusive = crate::common::cpu_exclusive();
    let (drive_log, rig) = crate::map::drive();
    let dir = tempdir("hostile-outputs");
    // The case: the map's own map.mcap is the log it reads.
    let log = dir.join("map.mcap");
    std::fs::copy(drive_log, &log).unwrap();
    let map = |out: &Path| {
        vec![
            "map".to_string(),
            "--rig".into(),
            s(rig).into(),
            "--log".into(),
            s(&log).into(),
            "--out".into(),
            s(out).into(),
        ]
    };
    let run = |what: &str, args: Vec<String>, input: &Path| {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        assert_refused(what, &a, input);
    };
    run("map --out DIR holding the log", map(&dir), &log);
    run("map --out DIR/sub/..", map(&dir.join("sub/..")), &log);
    // Through a symlinked folder, and a hard link named as an output file in another folder.
    let linked = tempdir("hostile-outputs-link");
    let _ = std::fs::remove_file(linked.join("to-dir"));
    std::os::unix::fs::symlink(&dir, linked.join("to-dir")).unwrap();
    run(
        "map --out a symlink to DIR",
        map(&linked.join("to-dir")),
        &log,
    );
    let hard = tempdir("hostile-outputs-hard");
    let _ = std::fs::remove_file(hard.join("objects.json"));
    std::fs::hard_link(&log, hard.join("objects.json")).unwrap();
    run("map with a hard link as objects.json", map(&hard), &log);
    // The rig as the output of calibrate vboard, through a symlink.
    let rig_copy = dir.join("rig.toml");
    std::fs::copy(rig_path(), &rig_copy).unwrap();
    let _ = std::fs::remove_file(linked.join("rig-link.toml"));
    std::os::unix::fs::symlink(&rig_copy, linked.join("rig-link.toml")).unwrap();
    run(
        "calibrate vboard --out a symlink to the rig",
        [
            "calibrate",
            "vboard",
            "--rig",
            s(&rig_copy),
            "--log",
            s(&log),
            "--out",
            s(&linked.join("rig-link.toml")),
        ]
        .map(String::from)
        .to_vec(),
        &rig_copy,
    );
    run(
        "log export-scans --csv the log",
        [
            "log",
            "export-scans",
            s(&log),
            "--topic",
            "/lidar_low/scan",
            "--csv",
            s(&log),
        ]
        .map(String::from)
        .to_vec(),
        &log,
    );
    run(
        "rig draft --out the log",
        [
            "rig",
            "draft",
            "--log",
            s(&log),
            "--out",
            s(&log),
            "--force",
        ]
        .map(String::from)
        .to_vec(),
        &log,
    );
    run(
        "sim drive --out the rig",
        ["sim", "drive", "--rig", s(&rig_copy), "--out", s(&rig_copy)]
            .map(String::from)
            .to_vec(),
        &rig_copy,
    );
    run(
        "sim vboard --out DIR holding the rig",
        ["sim", "vboard", "--rig", s(&rig_copy), "--out", s(&dir)]
            .map(String::from)
            .to_vec(),
        &rig_copy,
    );
    let image = dir.join("image.png");
    image::RgbImage::from_pixel(64, 48, image::Rgb([90, 120, 200]))
        .save(&image)
        .unwrap();
    run(
        "contour label --out the image",
        [
            "contour",
            "label",
            "--image",
            s(&image),
            "--out",
            s(&dir.join("./image.png")),
        ]
        .map(String::from)
        .to_vec(),
        &image,
    );
    run(
        "contour detect --out the image",
        [
            "contour",
            "detect",
            "--image",
            s(&image),
            "--out",
            s(&image),
        ]
        .map(String::from)
        .to_vec(),
        &image,
    );
    // A folder beside the inputs is fine.
    let (ok, _, err) = lidarcam(
        &map(&dir.join("map"))
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    assert!(ok, "{err}");
    for f in MAP_FILES {
        assert!(dir.join("map").join(f).is_file(), "{f}");
    }
}

/// Every map output in `dir`, by name, and what else is there (temporary files excepted).
fn outputs(dir: &Path) -> (BTreeMap<String, Vec<u8>>, Vec<String>) {
    let mut files = BTreeMap::new();
    let mut other = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().into_owned();
        if MAP_FILES.contains(&name.as_str()) {
            files.insert(name.clone(), std::fs::read(dir.join(&name)).unwrap());
        } else if !(name.starts_with('.') && name.ends_with(".tmp")) {
            other.push(name);
        }
    }
    (files, other)
}

#[test]
fn a_map_killed_while_it_writes_leaves_the_previous_outputs_or_none() {
    let _exclusive = crate::common::cpu_exclusive();
    let (log, rig) = crate::map::drive();
    let dir = tempdir("hostile-kill");
    let out = dir.join("map");
    let _ = std::fs::remove_dir_all(&out);
    let spawn = || {
        std::process::Command::new(env!("CARGO_BIN_EXE_lidarcam"))
            .args(["map", "--rig", s(rig), "--log", s(log), "--out", s(&out)])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap()
    };
    // A complete run: the previous outputs, and how long a run takes.
    let t0 = Instant::now();
    assert!(spawn().wait().unwrap().success());
    let full = t0.elapsed();
    let (previous, other) = outputs(&out);
    assert_eq!(previous.len(), MAP_FILES.len());
    assert!(other.is_empty(), "{other:?}");
    // The outputs are deterministic, so "the previous ones" means these very bytes.
    assert!(spawn().wait().unwrap().success());
    assert_eq!(outputs(&out).0, previous, "two runs differ");

    let check = |when: &str, fresh: bool| {
        let (now, other) = outputs(&out);
        assert!(other.is_empty(), "{when}: {other:?}");
        if !fresh {
            assert_eq!(now.len(), MAP_FILES.len(), "{when}: an output vanished");
        }
        for (name, bytes) in &now {
            assert!(
                bytes == &previous[name],
                "{when}: {name} is {} bytes, neither the previous nor the complete file ({} bytes)",
                bytes.len(),
                previous[name].len()
            );
        }
    };
    let mut kills = 0;
    // Killed while writing: the moment the n-th temporary output file appears, over a
    // previous map and into a fresh folder (each round costs two map runs: kept to four).
    for (n, fresh) in [(1usize, false), (1, true), (3, false), (6, true)] {
        if fresh {
            std::fs::remove_dir_all(&out).unwrap();
        }
        let mut child = spawn();
        let mut seen = std::collections::BTreeSet::new();
        let deadline = Instant::now() + full * 3 + Duration::from_secs(10);
        let killed = loop {
            if let Ok(entries) = std::fs::read_dir(&out) {
                for e in entries.flatten() {
                    let name = e.file_name().to_string_lossy().into_owned();
                    if name.starts_with('.') && name.ends_with(".tmp") {
                        seen.insert(name);
                    }
                }
            }
            if seen.len() >= n {
                child.kill().unwrap();
                break true;
            }
            if child.try_wait().unwrap().is_some() || Instant::now() > deadline {
                break false;
            }
            std::thread::sleep(Duration::from_micros(200));
        };
        child.wait().unwrap();
        kills += usize::from(killed);
        check(
            &format!("killed at temporary file {n} (fresh {fresh})"),
            fresh,
        );
        // Put the complete outputs back for the next round.
        if fresh || killed {
            assert!(spawn().wait().unwrap().success());
        }
    }
    // And at fixed fractions of a run, whatever it was doing.
    for frac in [0.5, 0.95] {
        let mut child = spawn();
        std::thread::sleep(full.mul_f64(frac));
        let _ = child.kill();
        child.wait().unwrap();
        check(&format!("killed at {frac} of a run"), false);
    }
    assert!(kills >= 3, "only {kills} of 4 kills hit the writing");
}

#[test]
fn one_unreadable_or_wrong_size_view_costs_that_view() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("hostile-views");
    // Intrinsics: six views, one truncated, one of another size.
    let views = dir.join("intrinsics");
    let (ok, _, err) = lidarcam(&["sim", "intrinsics", "--views", "6", "--out", s(&views)]);
    assert!(ok, "{err}");
    let mut images: Vec<PathBuf> = std::fs::read_dir(views.join("images"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    images.sort();
    let bytes = std::fs::read(&images[2]).unwrap();
    std::fs::write(&images[2], &bytes[..bytes.len() / 3]).unwrap();
    let all = |imgs: &[PathBuf]| {
        let mut a = vec!["calibrate", "intrinsics", "--json", "--images"];
        a.extend(imgs.iter().map(|p| s(p)));
        lidarcam(&a)
    };
    let (ok, out, err) = all(&images);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["images_used"], 5, "{v}");
    let skipped = v["skipped"].as_array().unwrap();
    assert_eq!(skipped.len(), 1, "{v}");
    assert_eq!(skipped[0]["image"], s(&images[2]), "{v}");
    assert!(
        skipped[0]["reason"]
            .as_str()
            .unwrap()
            .contains("corrupt PNG"),
        "{v}"
    );
    // The truth is met still (five good views).
    assert!(v["focal_error_pct"].as_f64().unwrap() < 1.0, "{v}");
    // Too few left: an error naming each skipped view and how many are needed.
    let (ok, _, err) = all(&images[1..3]);
    assert!(!ok);
    assert!(
        err.contains("at least 3 are needed") && err.contains(s(&images[2])),
        "{err}"
    );

    // V-board: every image scaled 2x is refused with both sizes, never calibrated.
    let sim = crate::common::session(6, 43);
    let data = dir.join("vboard");
    lidarcam::session::Session::write(
        &data,
        &sim.camera,
        &sim.lidars,
        &sim.poses,
        Some(&sim.truth),
    )
    .unwrap();
    let calibrate = || {
        lidarcam(&[
            "calibrate",
            "vboard",
            "--rig",
            s(&rig_path()),
            "--data",
            s(&data),
            "--json",
        ])
    };
    let scaled: Vec<PathBuf> = (0..6)
        .map(|i| data.join(format!("pose_{i:03}/camera.png")))
        .collect();
    let originals: Vec<Vec<u8>> = scaled.iter().map(|p| std::fs::read(p).unwrap()).collect();
    for p in &scaled {
        let img = image::open(p).unwrap();
        img.resize_exact(
            img.width() * 2,
            img.height() * 2,
            image::imageops::FilterType::Nearest,
        )
        .save(p)
        .unwrap();
    }
    let (ok, _, err) = calibrate();
    assert!(!ok, "scaled images calibrated");
    assert!(
        err.contains("the image is 1280x960 but camera `camera` in the rig is 640x480"),
        "{err}"
    );
    assert!(!data.join("calibrated-rig.toml").exists());
    // One truncated image among five: four calibrate, the fifth is named.
    for (p, b) in scaled.iter().zip(&originals) {
        std::fs::write(p, b).unwrap();
    }
    std::fs::write(&scaled[1], &originals[1][..originals[1].len() / 2]).unwrap();
    // And pose files as `lidar scan --json` writes them: no-return rays are `null`.
    let scans_file = data.join("pose_002/lidar_low.json");
    let text = std::fs::read_to_string(&scans_file).unwrap();
    let mut doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut nulls = 0;
    for scan in doc["scans"].as_array_mut().unwrap() {
        for r in scan["ranges"].as_array_mut().unwrap() {
            if r.as_f64() == Some(0.0) {
                *r = serde_json::Value::Null;
                nulls += 1;
            }
        }
    }
    assert!(nulls > 0, "the simulated scans have no no-return rays");
    std::fs::write(&scans_file, doc.to_string()).unwrap();
    let (ok, out, err) = calibrate();
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    crate::common::assert_pose_skipped(&v, 1, "pose_001/camera.png", "corrupt PNG");
    let skipped = v["skipped"].as_array().unwrap();
    assert!(!skipped.iter().any(|s| s["pose"] == 2), "{v}");
    assert_eq!(v["lidars"].as_array().unwrap().len(), 2, "{v}");
    // Run again on the same folder: the first run's outputs there are replaced, not taken
    // for inputs (they once were, and a second calibration of a session was refused).
    assert!(data.join("camera_camera_info.yaml").exists());
    let (ok, again, err) = calibrate();
    assert!(ok, "{err}");
    let w: serde_json::Value = serde_json::from_str(&again).unwrap();
    assert_eq!(w["lidars"], v["lidars"]);
}
