//! Bounded time (issue 14, item 6): every device wait ends within its deadline whatever the
//! device does, says why, and keeps what it had; no input is processed in quadratic time.
//!
//! Each fault mode runs the built binary against an emulator, with a short `--timeout`, and
//! checks that the command ends within the deadline plus a generous slack (connecting,
//! choosing a mode and the emulator's own start take a few seconds on a busy machine).

use std::process::Command;
use std::time::{Duration, Instant};

use lidarcam::devices::kobuki_emulator::{self, KobukiEmulatorConfig};
use lidarcam::devices::rplidar_emulator::{self, EmulatorConfig, EmulatorHandle, Faults};
use lidarcam::lidar2d::{LaserScan, LidarModel};
use lidarcam::vboard::VBoard;
use lidarcam::vboard::scan::{ScanDetectorConfig, detect_in_scans};

use crate::common::link_path;

/// Seconds the binary may take beyond its `--timeout`.
const SLACK_S: f64 = 8.0;

struct Run {
    status: Option<i32>,
    stdout: String,
    stderr: String,
    seconds: f64,
}

fn run(args: &[&str]) -> Run {
    let start = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_lidarcam"))
        .args(args)
        .output()
        .unwrap();
    Run {
        status: out.status.code(),
        stdout: String::from_utf8_lossy(&out.stdout).into(),
        stderr: String::from_utf8_lossy(&out.stderr).into(),
        seconds: start.elapsed().as_secs_f64(),
    }
}

fn lidar_emulator(name: &str, faults: Faults) -> (EmulatorHandle, String) {
    let mut config = EmulatorConfig::new(link_path(name), LidarModel::A1);
    config.faults = faults;
    let port = config.link.to_str().unwrap().to_string();
    (rplidar_emulator::spawn(config).unwrap(), port)
}

/// `lidar scan` in the default (Express) mode against a faulty emulator, `--timeout 2`.
fn scan_under(name: &str, faults: Faults) -> Run {
    let (_emu, port) = lidar_emulator(name, faults);
    let r = run(&[
        "lidar",
        "scan",
        "--port",
        &port,
        "--count",
        "3",
        "--timeout",
        "2",
        "--json",
    ]);
    assert!(
        r.seconds < 2.0 + SLACK_S,
        "{name}: {:.1} s for a 2 s timeout: {}",
        r.seconds,
        r.stderr
    );
    assert!(!r.stderr.contains("panicked"), "{name}: {}", r.stderr);
    r
}

#[test]
fn lidar_scan_gives_up_on_a_device_sending_only_junk() {
    let _exclusive = crate::common::cpu_exclusive();
    let r = scan_under(
        "hostile-junk",
        Faults {
            junk_rate: 1.0,
            ..Faults::default()
        },
    );
    assert_eq!(r.status, Some(1), "{}", r.stderr);
    assert!(
        r.stderr.contains("gave up waiting for"),
        "the message says it gave up: {}",
        r.stderr
    );
    // What it has, and why, in the JSON too.
    let v: serde_json::Value = serde_json::from_str(&r.stdout)
        .unwrap_or_else(|e| panic!("{e}: {} / {}", r.stdout, r.stderr));
    assert_eq!(v["complete"], false);
    assert_eq!(v["requested"], 3);
    assert!(v["scans"].as_array().unwrap().len() < 3);
    let why = v["gave_up"].as_str().unwrap();
    assert!(why.contains("gave up waiting for"), "{why}");
    assert!(why.contains("bytes skipped"), "{why}");
}

#[test]
fn lidar_info_gives_up_on_a_port_that_never_answers() {
    let _exclusive = crate::common::cpu_exclusive();
    // A pseudo-terminal nobody answers on. (The emulator's faults do not stop it answering:
    // the driver finds its answers through junk and retries through drops.)
    let (_master, slave) = serialport::TTYPort::pair().unwrap();
    let port = serialport::SerialPort::name(&slave).unwrap();
    let r = run(&["lidar", "info", "--port", &port, "--timeout", "2"]);
    assert!(
        r.seconds < 2.0 + SLACK_S,
        "{:.1} s for a 2 s timeout: {}",
        r.seconds,
        r.stderr
    );
    assert_eq!(r.status, Some(1), "{}", r.stderr);
    assert!(!r.stderr.contains("panicked"), "{}", r.stderr);
    assert!(
        r.stderr.contains("GET_INFO"),
        "names what it waited for: {}",
        r.stderr
    );
    // The option is checked where it enters.
    let r = run(&["lidar", "info", "--port", &port, "--timeout", "nan"]);
    assert_eq!(r.status, Some(2), "{}", r.stderr);
    assert!(r.stderr.contains("--timeout"), "{}", r.stderr);
}

#[test]
fn lidar_scan_gives_up_on_a_line_that_drops_most_bytes() {
    let _exclusive = crate::common::cpu_exclusive();
    let r = scan_under(
        "hostile-drop",
        Faults {
            drop_rate: 0.9,
            ..Faults::default()
        },
    );
    assert_eq!(r.status, Some(1), "{}", r.stderr);
    // Either the connection's answers never come whole, or no revolution does.
    assert!(
        r.stderr.contains("gave up waiting for") || r.stderr.contains("no answer to"),
        "{}",
        r.stderr
    );
}

#[test]
fn lidar_scan_gives_up_on_a_device_that_keeps_hanging_up() {
    let _exclusive = crate::common::cpu_exclusive();
    let r = scan_under(
        "hostile-hangup",
        Faults {
            hangup_every_s: Some(0.2),
            down_for_s: 0.05,
            ..Faults::default()
        },
    );
    assert_eq!(r.status, Some(1), "{}", r.stderr);
    assert!(
        r.stderr.contains("gave up waiting for")
            || r.stderr.contains("went away")
            || r.stderr.contains("no answer to")
            || r.stderr.contains("cannot open"),
        "{}",
        r.stderr
    );
    // A hang-up leaves the port either gone (noticed as a drop-out) or silent.
    if r.stderr
        .contains("gave up waiting for a complete revolution")
    {
        assert!(
            r.stderr.contains("kept going away") || r.stderr.contains("fell silent"),
            "{}",
            r.stderr
        );
    }
}

#[test]
fn a_healthy_lidar_scan_is_complete_within_its_timeout() {
    let _exclusive = crate::common::cpu_exclusive();
    let (_emu, port) = lidar_emulator("hostile-healthy", Faults::default());
    let r = run(&["lidar", "scan", "--port", &port, "--count", "2", "--json"]);
    assert_eq!(r.status, Some(0), "{}", r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["complete"], true);
    assert!(v["gave_up"].is_null());
    assert_eq!(v["scans"].as_array().unwrap().len(), 2);
}

#[test]
fn kobuki_odom_gives_up_on_a_base_gone_for_good_with_the_poses_it_has() {
    let _exclusive = crate::common::cpu_exclusive();
    let emu =
        kobuki_emulator::spawn(KobukiEmulatorConfig::new(link_path("hostile-kobuki"))).unwrap();
    let port = emu.link().to_str().unwrap().to_string();
    // 100000 poses would take half an hour: the base goes away for good first.
    let mut child = Command::new(env!("CARGO_BIN_EXE_lidarcam"))
        .args([
            "kobuki",
            "odom",
            "--port",
            &port,
            "--count",
            "100000",
            "--timeout",
            "2",
            "--json",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(2500));
    emu.stop();
    let gone = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if gone.elapsed() > Duration::from_secs_f64(2.0 + SLACK_S + 30.0) {
            child.kill().ok();
            panic!(
                "kobuki odom still waiting {:.0} s after the base went away",
                gone.elapsed().as_secs_f64()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let seconds = gone.elapsed().as_secs_f64();
    let out = child.wait_with_output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(
        seconds < 2.0 + SLACK_S,
        "{seconds:.1} s after the base went away: {stderr}"
    );
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(stderr.contains("gave up"), "{stderr}");
    let v: serde_json::Value =
        serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{e}: {stdout} / {stderr}"));
    assert_eq!(v["complete"], false);
    assert!(v["gave_up"].as_str().unwrap().contains("gave up"), "{v}");
    // The poses read while the base was there are kept (50 Hz for about 2 s).
    assert!(v["poses"].as_array().unwrap().len() > 20, "{}", v["poses"]);
}

#[test]
fn kobuki_odom_gives_up_on_a_silent_port() {
    let _exclusive = crate::common::cpu_exclusive();
    // An RPLiDAR emulator answers nothing a Kobuki driver understands and sends no frames.
    let (_emu, port) = lidar_emulator("hostile-not-a-kobuki", Faults::default());
    let r = run(&[
        "kobuki",
        "odom",
        "--port",
        &port,
        "--count",
        "5",
        "--timeout",
        "2",
    ]);
    assert_eq!(r.status, Some(1), "{}", r.stderr);
    assert!(r.seconds < 2.0 + SLACK_S, "{:.1} s", r.seconds);
    assert!(r.stderr.contains("no feedback"), "{}", r.stderr);
    assert!(!r.stderr.contains("panicked"), "{}", r.stderr);
}

#[test]
fn a_fifo_without_a_writer_is_not_waited_on_for_ever() {
    let _exclusive = crate::common::cpu_exclusive();
    let fifo = link_path("hostile-fifo");
    let _ = std::fs::remove_file(&fifo);
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    // SAFETY: a NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let r = run(&["lidar", "decode", "--input", fifo.to_str().unwrap()]);
    std::fs::remove_file(&fifo).ok();
    assert_eq!(r.status, Some(1), "{}", r.stderr);
    let wait = lidarcam::input::STREAM_WAIT.as_secs_f64();
    assert!(r.seconds < wait + SLACK_S, "{:.1} s", r.seconds);
    assert!(r.stderr.contains("FIFO"), "{}", r.stderr);
    assert!(!r.stderr.contains("panicked"), "{}", r.stderr);
}

/// A scan of 10^5 rays whose angles wrap the circle 50 times and a bit: every ray at 2 m, so
/// consecutive points are millimetres apart and the whole scan is one segment, whose ends are
/// a wing's width apart (so that it is split into two lines, the step that was quadratic in
/// the segment's length).
fn wrapped_scan(board: &VBoard) -> LaserScan {
    let n = 100_000;
    let range = 2.0;
    let chord = board.bottom_width_m;
    let span = 50.0 * std::f64::consts::TAU + 2.0 * (chord / (2.0 * range)).asin();
    LaserScan {
        stamp: 0.0,
        angle_min: 0.0,
        angle_increment: span / n as f64,
        time_increment: 1e-6,
        range_min: 0.15,
        range_max: 12.0,
        ranges: vec![range as f32; n],
        intensities: vec![47.0; n],
    }
}

#[test]
fn a_scan_wrapping_the_circle_many_times_is_processed_in_linear_time() {
    let _exclusive = crate::common::cpu_exclusive();
    let board = lidarcam::rig::default_rig().vboard.unwrap();
    let scan = wrapped_scan(&board);
    let start = Instant::now();
    let result = detect_in_scans(
        &[scan.clone(), scan],
        &board,
        &ScanDetectorConfig::default(),
    );
    let took = start.elapsed();
    // A circle of constant range holds no V: nothing is found, and quickly.
    assert!(result.is_err());
    assert!(
        took < Duration::from_secs(5),
        "{:.1} s for two 10^5-ray scans",
        took.as_secs_f64()
    );
}
