//! V-board calibration from a log, end to end: `sim vboard --log` (the board carried between
//! poses, still 2-4 s at each), then `calibrate vboard --log --save-session`, then
//! `calibrate vboard --data` on the saved session.

use std::path::{Path, PathBuf};

use lidarcam::log::LogReader;
use lidarcam::sim::vboard_log::{TRUTH_TOPIC, VBoardLogTruth};

use crate::common::{cpu_exclusive, lidarcam};

fn rig_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/kobuki-two-rplidar.toml")
}

fn log_truth(log: &Path) -> VBoardLogTruth {
    let reader = LogReader::open(log).unwrap();
    for m in reader {
        if m.topic == TRUTH_TOPIC {
            return VBoardLogTruth::parse(&m.data).unwrap().unwrap();
        }
    }
    panic!("no truth in {}", log.display());
}

fn json_of(stdout: &str) -> serde_json::Value {
    serde_json::from_str(stdout).unwrap_or_else(|e| panic!("not JSON ({e}): {stdout}"))
}

#[test]
fn calibrate_vboard_from_a_simulated_log() {
    let _cpu = cpu_exclusive();
    let dir = std::env::temp_dir().join(format!("lidarcam-vboard-log-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let rig = rig_path();
    let rig = rig.to_str().unwrap();
    let log = dir.join("board.mcap");
    let poses = 5;
    let (ok, _, err) = lidarcam(&[
        "sim",
        "vboard",
        "--rig",
        rig,
        "--poses",
        &poses.to_string(),
        "--seed",
        "1",
        "--fps",
        "3",
        "--log",
        log.to_str().unwrap(),
    ]);
    assert!(ok, "sim vboard --log failed: {err}");
    let truth = log_truth(&log);
    assert_eq!(truth.still.len(), poses);

    let session = dir.join("session");
    let (ok, out, err) = lidarcam(&[
        "calibrate",
        "vboard",
        "--rig",
        rig,
        "--log",
        log.to_str().unwrap(),
        "--save-session",
        session.to_str().unwrap(),
        "--out",
        dir.join("from-log/rig.toml").to_str().unwrap(),
        "--json",
    ]);
    assert!(ok, "calibrate vboard --log failed: {err}\n{out}");
    let from_log = json_of(&out);

    // One interval per true still period, in order, inside it (give or take the settling
    // board), and its frame taken where the board truly stood still (a sharp frame).
    let intervals = from_log["intervals"].as_array().unwrap();
    let taken: Vec<&serde_json::Value> =
        intervals.iter().filter(|i| !i["pose"].is_null()).collect();
    assert_eq!(taken.len(), poses, "{intervals:#?}");
    for (k, iv) in taken.iter().enumerate() {
        assert_eq!(iv["pose"], k);
        assert_eq!(
            iv["truth_pose"], k,
            "interval {k} matched the wrong still period"
        );
        let still = &truth.still[k];
        let (start, end) = (
            iv["start_s"].as_f64().unwrap(),
            iv["end_s"].as_f64().unwrap(),
        );
        assert!(
            start > still.start_s - 0.5 && end < still.end_s + 0.5,
            "interval {k} {start:.2}-{end:.2} reaches far outside the still period {:.2}-{:.2}",
            still.start_s,
            still.end_s
        );
        let overlap = end.min(still.end_s) - start.max(still.start_s);
        assert!(
            overlap > 0.7 * (still.end_s - still.start_s),
            "interval {k} covers only {overlap:.2} s of the still period"
        );
        let frame = iv["frame_stamp_s"].as_f64().unwrap();
        assert!(
            frame - 0.02 >= still.start_s && frame + 0.02 <= still.end_s,
            "interval {k}: frame at {frame:.3} s, the board stood still {:.3}-{:.3}",
            still.start_s,
            still.end_s
        );
        for s in iv["scans"].as_array().unwrap() {
            let first = s["first_stamp_s"].as_f64().unwrap();
            let last = s["last_stamp_s"].as_f64().unwrap();
            assert!(
                // 0.2 s into a minimum-jerk carry the board has moved by a few millimetres.
                s["taken"].as_u64().unwrap() >= 5
                    && first >= still.start_s - 0.2
                    && last <= still.end_s + 0.2,
                "interval {k}: scans {s} not all from the still period {:.3}-{:.3}",
                still.start_s,
                still.end_s
            );
        }
    }

    // The calibration against the truth (bounds a few times what the session path gives on
    // five poses: 0.1-0.4 degrees, 0.1-1.5 cm, 0.3-0.8 px).
    let lidars = from_log["lidars"].as_array().unwrap();
    assert_eq!(lidars.len(), 2);
    for l in lidars {
        assert_eq!(l["poses_used"], poses, "{l}");
        let rot = l["rotation_error_deg"].as_f64().unwrap();
        let trans = l["translation_error_cm"].as_f64().unwrap();
        let px = l["heldout_truth_rms_px"].as_f64().unwrap();
        assert!(
            rot < 1.0 && trans < 3.0 && px < 2.5,
            "{}: {rot} deg, {trans} cm, {px} px",
            l["name"]
        );
    }

    // The saved session calibrates to the same result.
    let (ok, out, err) = lidarcam(&[
        "calibrate",
        "vboard",
        "--rig",
        rig,
        "--data",
        session.to_str().unwrap(),
        "--out",
        dir.join("from-session/rig.toml").to_str().unwrap(),
        "--json",
    ]);
    assert!(
        ok,
        "calibrate vboard --data on the saved session failed: {err}"
    );
    let from_session = json_of(&out);
    for (a, b) in lidars
        .iter()
        .zip(from_session["lidars"].as_array().unwrap())
    {
        assert_eq!(a["name"], b["name"]);
        assert_eq!(a["poses"], b["poses"]);
        for key in [
            "heldout_rms_px",
            "rotation_error_deg",
            "translation_error_cm",
        ] {
            let (x, y) = (a[key].as_f64().unwrap(), b[key].as_f64().unwrap());
            // The saved scans round-trip through JSON text; the fit agrees to far below any
            // figure the report gives.
            assert!(
                (x - y).abs() <= 1e-5 * x.abs().max(1.0),
                "{key}: {x} vs {y}"
            );
        }
        let (ha, hb) = (
            a["homography"].as_array().unwrap(),
            b["homography"].as_array().unwrap(),
        );
        for (x, y) in ha.iter().zip(hb) {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!(
                (x - y).abs() <= 1e-6 * x.abs().max(1.0),
                "homography {x} vs {y}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn calibrate_vboard_log_input_errors_are_clear() {
    let _cpu = cpu_exclusive();
    let dir = std::env::temp_dir().join(format!("lidarcam-vboard-log-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let rig = rig_path();
    let rig = rig.to_str().unwrap();
    // Not a log.
    let bad = dir.join("notes.txt");
    std::fs::write(&bad, "not a log at all").unwrap();
    let (ok, _, err) = lidarcam(&[
        "calibrate",
        "vboard",
        "--rig",
        rig,
        "--log",
        bad.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(
        err.contains("notes.txt") && !err.contains("panicked"),
        "{err}"
    );
    // A log without the rig's topics: says which topic it looked for and which it found.
    let empty = dir.join("other.mcap");
    let mut w = lidarcam::log::LogWriter::create(&empty).unwrap();
    w.write_json("/chatter", 1, &serde_json::json!({"hello": 1}))
        .unwrap();
    w.finish().unwrap();
    let (ok, _, err) = lidarcam(&[
        "calibrate",
        "vboard",
        "--rig",
        rig,
        "--log",
        empty.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(
        err.contains("/lidar_low/scan") && err.contains("/chatter"),
        "{err}"
    );
    // --data and --log are alternatives.
    let (ok, _, err) = lidarcam(&[
        "calibrate",
        "vboard",
        "--rig",
        rig,
        "--log",
        empty.to_str().unwrap(),
        "--data",
        dir.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("cannot be used with"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// How far the log path's held-out RMS may be from the session path's on the same scans per
/// pose (a fraction): the two differ by their noise draws only (6 poses).
const HELDOUT_TOLERANCE: f64 = 0.3;
/// How far the log path's error against the true projection may exceed the session path's on
/// the same scans per pose (a factor, plus 0.1 px).
const TRUTH_FACTOR: f64 = 1.6;

/// Stamps (first and last ray) of every scan of `topic` in `log`.
fn scan_spans(log: &Path, topic: &str) -> Vec<(f64, f64)> {
    let reader = LogReader::open(log).unwrap();
    let mut spans = Vec::new();
    for m in reader {
        if m.topic == topic {
            let s = lidarcam::log::reader::decode_scan(&m).unwrap().unwrap();
            let last = s.stamp + s.time_increment * (s.ranges.len() - 1) as f64;
            spans.push((s.stamp.min(last), s.stamp.max(last)));
        }
    }
    spans
}

/// Copies the session in `from` to `to`, keeping of each pose's scans of each LiDAR the first
/// `keep[(pose, lidar)]`.
fn cut_session(from: &Path, to: &Path, keep: &[(usize, String, usize)]) {
    let _ = std::fs::remove_dir_all(to);
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            std::fs::create_dir_all(&target).unwrap();
            for f in std::fs::read_dir(entry.path()).unwrap() {
                let f = f.unwrap();
                std::fs::copy(f.path(), target.join(f.file_name())).unwrap();
            }
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
    for (pose, lidar, k) in keep {
        let path = to.join(format!("pose_{pose:03}/{lidar}.json"));
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        v["scans"].as_array_mut().unwrap().truncate(*k);
        std::fs::write(&path, v.to_string()).unwrap();
    }
}

/// The log path against the session path on the same seed (the same robot and board poses):
/// the log takes every scan that lies wholly inside a true still period (less the settling
/// board's last millimetres), and with the session cut to the same scans per pose the log's
/// figures are no worse than the session's, within the scatter of the noise.
#[test]
fn log_path_matches_the_session_path_on_the_same_scans() {
    let _cpu = cpu_exclusive();
    let dir = std::env::temp_dir().join(format!("lidarcam-vboard-log-vs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let rig = rig_path();
    let rig = rig.to_str().unwrap();
    let log = dir.join("board.mcap");
    let session = dir.join("session");
    let poses = 6;
    let (ok, _, err) = lidarcam(&[
        "sim",
        "vboard",
        "--rig",
        rig,
        "--poses",
        &poses.to_string(),
        "--seed",
        "2",
        "--fps",
        "3",
        "--out",
        session.to_str().unwrap(),
        "--log",
        log.to_str().unwrap(),
    ]);
    assert!(ok, "sim vboard --out --log failed: {err}");
    let truth = log_truth(&log);
    let calibrate = |args: &[&str], out: &str| {
        let out_path = dir.join(out).join("rig.toml");
        let mut all = vec!["calibrate", "vboard", "--rig", rig, "--json", "--out"];
        all.push(out_path.to_str().unwrap());
        all.extend_from_slice(args);
        let (ok, stdout, err) = lidarcam(&all);
        assert!(ok, "calibrate vboard {args:?} failed: {err}\n{stdout}");
        json_of(&stdout)
    };
    let from_log = calibrate(&["--log", log.to_str().unwrap()], "from-log");

    // Every scan wholly inside a true still period is taken, but for those of the board's
    // last millimetres of settling (at most two a pose at each end), and none from outside.
    let mut keep = Vec::new();
    for iv in from_log["intervals"].as_array().unwrap() {
        let Some(pose) = iv["pose"].as_u64() else {
            continue;
        };
        let k = iv["truth_pose"].as_u64().unwrap() as usize;
        assert_eq!(pose as usize, k);
        let still = &truth.still[k];
        for s in iv["scans"].as_array().unwrap() {
            let lidar = s["lidar"].as_str().unwrap();
            let inside = scan_spans(&log, &format!("/{lidar}/scan"))
                .iter()
                .filter(|(a, b)| *a >= still.start_s && *b <= still.end_s)
                .count();
            let taken = s["taken"].as_u64().unwrap() as usize;
            // The settled trim may keep a scan or two of the board's last 2 mm of settling.
            assert!(
                taken + 2 >= inside && taken <= inside + 3,
                "pose {k} {lidar}: {taken} scans taken, {inside} lie inside the still period"
            );
            keep.push((k, lidar.to_string(), taken));
        }
    }
    assert_eq!(keep.len(), 2 * poses);

    let from_session = calibrate(&["--data", session.to_str().unwrap()], "from-session");
    let cut = dir.join("cut");
    cut_session(&session, &cut, &keep);
    let from_cut = calibrate(&["--data", cut.to_str().unwrap()], "from-cut");
    for ((l, s), c) in from_log["lidars"]
        .as_array()
        .unwrap()
        .iter()
        .zip(from_session["lidars"].as_array().unwrap())
        .zip(from_cut["lidars"].as_array().unwrap())
    {
        let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap();
        eprintln!(
            "{}: held-out {:.3} / {:.3} / {:.3} px, truth {:.3} / {:.3} / {:.3} px (log / session cut / session)",
            l["name"],
            f(l, "heldout_rms_px"),
            f(c, "heldout_rms_px"),
            f(s, "heldout_rms_px"),
            f(l, "heldout_truth_rms_px"),
            f(c, "heldout_truth_rms_px"),
            f(s, "heldout_truth_rms_px"),
        );
        // The same scan count gives the same held-out RMS (it is set by the scan noise) up to
        // the scatter of six poses' cross-validation; the log path must lose nothing to the
        // session path (taking scans from the middle of each stand, it can do better).
        let (hl, hc) = (f(l, "heldout_rms_px"), f(c, "heldout_rms_px"));
        assert!(
            hl / hc - 1.0 < HELDOUT_TOLERANCE,
            "{}: held-out RMS {hl:.3} px from the log, {hc:.3} px from the session cut to its scans",
            l["name"]
        );
        let (tl, tc) = (f(l, "heldout_truth_rms_px"), f(c, "heldout_truth_rms_px"));
        assert!(
            tl < TRUTH_FACTOR * tc + 0.1,
            "{}: {tl:.3} px from the true projection from the log, {tc:.3} px from the session cut to its scans",
            l["name"]
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
