//! The live pipeline on emulators: `run --emulate` end to end (log read back and mapped to
//! the same map as the live one), devices that drop out, stall or send garbage, and a disk
//! that fills up while recording.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use lidarcam::devices::pty::Faults;
use lidarcam::live::emulate::{EmulateOptions, EmulatedWorld};
use lidarcam::live::{RunConfig, run};
use lidarcam::log::reader::LogReader;
use lidarcam::rig::Rig;
use lidarcam::sim::drive::DRIVE_START;

use crate::common::lidarcam;

fn rig_path() -> String {
    format!(
        "{}/calib/kobuki-two-rplidar.toml",
        env!("CARGO_MANIFEST_DIR")
    )
}

fn topic_counts(log: &Path) -> BTreeMap<String, u64> {
    let mut counts = BTreeMap::new();
    for m in LogReader::open(log).unwrap() {
        *counts.entry(m.topic).or_insert(0) += 1;
    }
    counts
}

#[test]
fn run_emulate_records_and_maps_and_the_log_maps_the_same() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = std::env::temp_dir().join(format!("lidarcam-run-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = dir.to_str().unwrap();
    let (ok, stdout, stderr) = lidarcam(&[
        "run",
        "--rig",
        &rig_path(),
        "--emulate",
        "--duration",
        "16",
        "--out",
        out,
        "--json",
    ]);
    assert!(ok, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let devices = v["devices"].as_array().unwrap();
    let by_name = |n: &str| devices.iter().find(|d| d["name"] == n).unwrap().clone();
    let (low, high, base, camera) = (
        by_name("lidar_low"),
        by_name("lidar_high"),
        by_name("base"),
        by_name("camera"),
    );
    // 16 s of an A1 at 5.5 Hz, the base at 50 Hz, the camera at 2 fps.
    for l in [&low, &high] {
        let n = l["messages"].as_u64().unwrap();
        assert!((75..=92).contains(&n), "{n} scans");
        assert!(l["events"].as_array().unwrap().is_empty(), "{l}");
    }
    let odom = base["messages"].as_u64().unwrap();
    assert!((760..=805).contains(&odom), "{odom} odometry");
    let images = camera["messages"].as_u64().unwrap();
    assert!((25..=33).contains(&images), "{images} images");
    // The emulators sent no less (they go on until the run is over and mapped).
    let emu = &v["emulated"];
    for (i, l) in [&low, &high].iter().enumerate() {
        let sent = emu["lidars"][i][1]["revolutions"].as_u64().unwrap();
        let got = l["messages"].as_u64().unwrap();
        assert!(got <= sent, "{got} of {sent} revolutions");
        assert_eq!(l["lidar"]["decode"]["checksum_errors"], 0);
    }
    let frames = emu["base"]["frames_sent"].as_u64().unwrap();
    assert!(odom <= frames, "{odom} of {frames} frames");
    assert_eq!(v["messages_dropped"], 0);

    // The log reads back with every topic the issue names.
    let log = dir.join("run.mcap");
    let counts = topic_counts(&log);
    assert_eq!(counts["/lidar_low/scan"], low["messages"].as_u64().unwrap());
    assert_eq!(
        counts["/lidar_high/scan"],
        high["messages"].as_u64().unwrap()
    );
    assert_eq!(counts["/odom"], odom);
    assert_eq!(counts["/tf"], odom);
    assert_eq!(counts["/camera/image_raw/compressed"], images);
    assert_eq!(counts["/tf_static"], 1);
    assert_eq!(
        v["recording"]["messages"].as_u64().unwrap(),
        counts.values().sum::<u64>()
    );
    assert!(v["recording"]["stopped"].is_null());
    // No message was dropped between the devices and the log: the base's frames follow each
    // other every 20 ms and each LiDAR's revolutions every 1 / 5.5 s, without a gap.
    let mut stamps: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for m in LogReader::open(&log).unwrap() {
        stamps
            .entry(m.topic.clone())
            .or_default()
            .push(m.log_time_ns as f64 * 1e-9);
    }
    let gaps = |topic: &str| {
        let s = &stamps[topic];
        s.windows(2).map(|w| w[1] - w[0]).fold(0.0f64, f64::max)
    };
    assert!(gaps("/odom") < 0.030, "odometry gap {} s", gaps("/odom"));
    for topic in ["/lidar_low/scan", "/lidar_high/scan"] {
        assert!(gaps(topic) < 1.5 / 5.5, "{topic}: gap {} s", gaps(topic));
    }

    // The live map, against the truth, and the same map from the log.
    let map = &v["map"];
    assert!(map["error"].is_null(), "{map}");
    assert!(map["frames"].as_u64().unwrap() >= 25);
    let truth = &map["truth"];
    assert!(truth["objects_true"].as_u64().unwrap() >= 1, "{truth}");
    assert_eq!(truth["objects_found"], truth["objects_true"], "{truth}");
    assert_eq!(truth["objects_invented"], 0, "{truth}");
    let position = truth["position_error_cm"].as_f64().unwrap();
    assert!(position < 5.0, "{position} cm");
    let (ok, _, stderr) = lidarcam(&[
        "map",
        "--rig",
        dir.join("rig.toml").to_str().unwrap(),
        "--log",
        log.to_str().unwrap(),
        "--out",
        dir.join("map-from-log").to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    for f in ["objects.json", "map.ply"] {
        let live = std::fs::read(dir.join("map").join(f)).unwrap();
        let offline = std::fs::read(dir.join("map-from-log").join(f)).unwrap();
        assert!(
            live == offline,
            "{f} differs between the live map and the log's"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn devices_that_drop_out_stall_or_send_garbage_are_reported_while_the_others_go_on() {
    let _exclusive = crate::common::cpu_exclusive();
    let rig = Rig::load(Path::new(&rig_path())).unwrap();
    let mut options = EmulateOptions::new(3, 9.0);
    options.lidar_faults = vec![(
        "lidar_high".into(),
        Faults {
            hangup_every_s: Some(3.0),
            down_for_s: 1.0,
            ..Faults::default()
        },
    )];
    options.base_faults = Faults {
        junk_rate: 0.1,
        drop_rate: 0.001,
        stall_every_s: Some(4.0),
        stall_for_s: 1.2,
        ..Faults::default()
    };
    let world = EmulatedWorld::start(&rig, &options).unwrap();
    let log = std::env::temp_dir().join(format!("lidarcam-run-faults-{}.mcap", std::process::id()));
    let mut config = RunConfig::new(rig_path());
    config.record = Some(log.clone());
    config.duration = Some(Duration::from_secs(9));
    config.cameras = vec![world.camera_source()];
    config.drive = Some(world.drive_plan());
    config.odom_start = DRIVE_START;
    let report = run(&world.rig, config, Arc::new(AtomicBool::new(false))).unwrap();
    let emulated = world.stop();
    let device = |n: &str| report.devices.iter().find(|d| d.name == n).unwrap();
    let (low, high, base) = (device("lidar_low"), device("lidar_high"), device("base"));
    // The unplugged LiDAR came back and the run says so; the other never noticed.
    assert!(emulated.lidars[1].1.hangups >= 2);
    assert!(
        high.events
            .iter()
            .any(|e| e.message.contains("dropped out")),
        "{:?}",
        high.events
    );
    assert!(high.lidar.unwrap().reconnects >= 1);
    assert!(low.events.is_empty(), "{:?}", low.events);
    assert!(low.messages >= 45, "{}", low.messages);
    // 9 s less two outages of about 1.5 s (down, then the reconnection and the scan start).
    assert!(
        high.messages >= 20 && high.messages < low.messages,
        "{}",
        high.messages
    );
    // The base's garbage was resynchronised and counted; its silence reported, then its
    // return.
    let stats = base.base.unwrap();
    assert!(
        stats.decode.resyncs > 0 && stats.decode.checksum_errors > 0,
        "{stats:?}"
    );
    assert!(
        base.events
            .iter()
            .any(|e| e.message.contains("stopped answering")),
        "{:?}",
        base.events
    );
    assert!(
        base.events
            .iter()
            .any(|e| e.message.contains("answering again"))
    );
    // 9 s at 50 Hz less the 1.2 s stall and the frames the faults broke: a bad frame is
    // dropped whole and the hunt for the next header starts after it (the reference driver's
    // rule), so a frame cut short by a lost byte takes its successor with it.
    assert!(
        base.messages > 200 && base.messages < 400,
        "{}",
        base.messages
    );
    // Everything reported was recorded.
    let counts = topic_counts(&log);
    assert_eq!(counts["/lidar_high/scan"], high.messages);
    assert_eq!(counts["/lidar_low/scan"], low.messages);
    assert_eq!(counts["/odom"], base.messages);
    let _ = std::fs::remove_file(&log);
}

#[test]
fn a_full_disk_stops_the_recording_cleanly_and_keeps_what_was_written() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = std::env::temp_dir().join(format!("lidarcam-run-full-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("run.mcap");
    // A 1.28 MB file-size limit stands in for a disk that fills: writes beyond it fail (25 s
    // of the emulated robot, its JPEG frames included, are about 1.7 MB; chunks close at
    // 1 MiB, so one chunk is whole on disk).
    let command = format!(
        "ulimit -f 2500 && exec '{}' run --rig '{}' --emulate --duration 25 --out '{}' --json",
        env!("CARGO_BIN_EXE_lidarcam"),
        rig_path(),
        dir.display()
    );
    let out = std::process::Command::new("sh")
        .args(["-c", &command])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let stopped = v["recording"]["stopped"].as_str().unwrap_or_default();
    assert!(stopped.contains("recording stopped"), "{}", v["recording"]);
    assert!(stopped.contains(log.to_str().unwrap()), "{stopped}");
    // The devices ran to the end.
    let odom = v["devices"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["name"] == "base")
        .unwrap()["messages"]
        .as_u64()
        .unwrap();
    assert!(odom > 450, "{odom}");
    // What was written before the disk filled reads back: every message of the chunks on
    // disk, scans and odometry among them.
    let size = std::fs::metadata(&log).unwrap().len();
    assert!(size <= 2500 * 512 && size > 500_000, "{size}");
    let counts = topic_counts(&log);
    assert!(counts.get("/odom").copied().unwrap_or(0) > 20, "{counts:?}");
    assert!(
        counts.get("/lidar_low/scan").copied().unwrap_or(0) > 2,
        "{counts:?}"
    );
    let kept: u64 = counts.values().sum();
    assert!(kept <= v["recording"]["messages"].as_u64().unwrap() + 1);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn ctrl_c_finishes_the_run_cleanly_and_loses_nothing() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = std::env::temp_dir().join(format!("lidarcam-run-ctrlc-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_lidarcam"))
        .args([
            "run",
            "--rig",
            &rig_path(),
            "--emulate",
            "--duration",
            "120",
            "--out",
            dir.to_str().unwrap(),
            "--json",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_secs(8));
    // SAFETY: sending a signal to our own child has no preconditions.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGINT);
    }
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let seconds = v["seconds"].as_f64().unwrap();
    assert!(seconds > 6.0 && seconds < 20.0, "{seconds}");
    // Every message handed over is in the log, which was closed (its summary written).
    let log = dir.join("run.mcap");
    let counts = topic_counts(&log);
    assert_eq!(
        counts.values().sum::<u64>(),
        v["recording"]["messages"].as_u64().unwrap()
    );
    let (ok, info, _) = lidarcam(&["log", "info", log.to_str().unwrap(), "--json"]);
    assert!(ok);
    let info: serde_json::Value = serde_json::from_str(&info).unwrap();
    assert!(info["damage"].as_array().unwrap().is_empty(), "{info}");
    // The map was finished and written.
    assert!(v["map"]["error"].is_null(), "{}", v["map"]);
    assert!(dir.join("map/objects.json").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_rig_whose_devices_are_missing_or_uncalibrated_is_refused_before_anything_starts() {
    let _exclusive = crate::common::cpu_exclusive();
    let log =
        std::env::temp_dir().join(format!("lidarcam-run-refused-{}.mcap", std::process::id()));
    let (ok, _, stderr) = lidarcam(&[
        "run",
        "--rig",
        &rig_path(),
        "--record",
        log.to_str().unwrap(),
        "--duration",
        "1",
    ]);
    assert!(!ok);
    assert!(
        stderr.contains("lidar_low") && stderr.contains("/dev/ttyUSB0"),
        "{stderr}"
    );
    assert!(
        !log.exists(),
        "nothing is written before every device answers"
    );
    let (ok, _, stderr) = lidarcam(&[
        "run",
        "--rig",
        &rig_path(),
        "--map",
        "/tmp/x",
        "--duration",
        "1",
    ]);
    assert!(!ok);
    assert!(stderr.contains("calibrate vboard"), "{stderr}");
}
