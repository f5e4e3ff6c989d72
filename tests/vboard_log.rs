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
