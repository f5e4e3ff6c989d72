//! Hostile numbers through the built binary: every numeric option of every subcommand, and
//! every number of a rig file, given NaN, infinities, negative values where they mean nothing
//! and sizes that only allocate. Each must be refused with exit status != 0, a message naming
//! the option (or the rig's key and line) and what is allowed, quickly and without a panic.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::end_to_end::tempdir;

/// Longest any refusal may take: they all happen before any work.
const LIMIT: Duration = Duration::from_secs(30);

/// Runs the binary with a deadline: (exit code, stderr, seconds).
fn run(args: &[&str]) -> (Option<i32>, String, f64) {
    let start = Instant::now();
    let mut child = Command::new(env!("CARGO_BIN_EXE_lidarcam"))
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > LIMIT {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let out = child.wait_with_output().unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into(),
        start.elapsed().as_secs_f64(),
    )
}

/// Checks one refusal: not success, no panic, in time, every word in stderr.
fn refused(args: &[&str], words: &[&str]) -> Result<(), String> {
    let (code, stderr, seconds) = run(args);
    let mut problems = Vec::new();
    if code.is_none_or(|c| c == 0) {
        problems.push(format!("exit {code:?}"));
    }
    if stderr.contains("panicked at") {
        problems.push("a panic".into());
    }
    if seconds > LIMIT.as_secs_f64() {
        problems.push(format!("{seconds:.1} s"));
    }
    for w in words {
        if !stderr.contains(w) {
            problems.push(format!("no `{w}` in the message"));
        }
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(format!(
            "lidarcam {}: {}\n{stderr}",
            args.join(" "),
            problems.join(", ")
        ))
    }
}

fn rig_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/kobuki-two-rplidar.toml")
}

#[test]
fn every_subcommand_refuses_bad_numbers_by_option_and_range() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("hostile-numbers");
    let rig = rig_path();
    let rig = rig.to_str().unwrap();
    let out = dir.join("out");
    let out = out.to_str().unwrap();
    let log = dir.join("log.mcap");
    let log = log.to_str().unwrap();
    let none = dir.join("missing.png");
    let none = none.to_str().unwrap();
    let link = dir.join("link");
    let link = link.to_str().unwrap();
    let real = "a finite number in";
    let cases: Vec<(Vec<&str>, Vec<&str>)> = vec![
        // The cases.
        (
            vec![
                "sim",
                "vboard",
                "--rig",
                rig,
                "--out",
                out,
                "--scans",
                "4000000000",
            ],
            vec!["--scans", "1 to 1000"],
        ),
        (
            vec!["sim", "checkerboard", "--out", out, "--duration", "1e6"],
            vec!["--duration", "(0, 10]"],
        ),
        (
            vec![
                "calibrate",
                "intrinsics",
                "--images",
                none,
                "--board",
                "100000x100000",
            ],
            vec!["--board", "2 to 64"],
        ),
        (
            vec![
                "contour",
                "label",
                "--image",
                none,
                "--out",
                out,
                "--canny-high",
                "5",
            ],
            vec!["--canny-high 5", "--canny-low 20"],
        ),
        (
            vec!["lidar", "emulate", "--link", link, "--hangup-every", "nan"],
            vec!["--hangup-every", real],
        ),
        (
            vec!["lidar", "emulate", "--link", link, "--hangup-every=-1"],
            vec!["--hangup-every", real],
        ),
        (
            vec![
                "lidar",
                "emulate",
                "--link",
                link,
                "--hangup-every",
                "1e300",
            ],
            vec!["--hangup-every", "86400"],
        ),
        (
            vec!["kobuki", "odom", "--port", link, "--linear", "1e300"],
            vec!["--linear", "[-10, 10]"],
        ),
        (
            vec!["kobuki", "odom", "--port", link, "--angular", "inf"],
            vec!["--angular", "[-20, 20]"],
        ),
        // demo
        (
            vec!["demo", "--out", out, "--poses", "0"],
            vec!["--poses", "1 to 200"],
        ),
        (
            vec!["demo", "--out", out, "--drive-seconds", "nan"],
            vec!["--drive-seconds", real],
        ),
        // sim
        (
            vec!["sim", "intrinsics", "--out", out, "--views", "1000000"],
            vec!["--views", "1 to 200"],
        ),
        (
            vec!["sim", "checkerboard", "--out", out, "--duration=-1"],
            vec!["--duration", "(0, 10]"],
        ),
        (
            vec!["sim", "contours", "--out", out, "--count", "0"],
            vec!["--count", "1 to 100000"],
        ),
        (
            vec![
                "sim",
                "drive",
                "--rig",
                rig,
                "--out",
                log,
                "--seconds",
                "inf",
            ],
            vec!["--seconds", "(0, 3600]"],
        ),
        (
            vec!["sim", "drive", "--rig", rig, "--out", log, "--fps", "0"],
            vec!["--fps", "(0, 60]"],
        ),
        (
            vec![
                "sim", "vboard", "--rig", rig, "--out", out, "--poses", "100000",
            ],
            vec!["--poses", "1 to 200"],
        ),
        (
            vec!["sim", "vboard", "--rig", rig, "--log", log, "--fps", "nan"],
            vec!["--fps", real],
        ),
        (
            vec![
                "sim", "vboard", "--rig", rig, "--out", out, "--poses", "200", "--scans", "1000",
            ],
            vec!["--poses 200", "--scans 1000", "10000"],
        ),
        // calibrate
        (
            vec![
                "calibrate",
                "intrinsics",
                "--images",
                none,
                "--square",
                "nan",
            ],
            vec!["--square", real],
        ),
        (
            vec![
                "calibrate",
                "checkerboard",
                "--rig",
                rig,
                "--cloud",
                none,
                "--image",
                none,
                "--window",
                "inf",
            ],
            vec!["--window", real],
        ),
        (
            vec![
                "calibrate",
                "vboard",
                "--rig",
                rig,
                "--log",
                log,
                "--scans",
                "0",
            ],
            vec!["--scans", "1 to 1000"],
        ),
        // record, map, run
        (
            vec!["record", "--rig", rig, "--out", log, "--duration", "nan"],
            vec!["--duration", real],
        ),
        (
            vec!["record", "--rig", rig, "--out", log, "--duration", "1e300"],
            vec!["--duration", "2592000"],
        ),
        (
            vec!["map", "--rig", rig, "--log", log, "--voxel", "0"],
            vec!["--voxel", "[0.001, 10]"],
        ),
        (
            vec!["map", "--rig", rig, "--log", log, "--max-scan-gap", "inf"],
            vec!["--max-scan-gap", real],
        ),
        (
            vec!["map", "--rig", rig, "--log", log, "--min-frames", "0"],
            vec!["--min-frames"],
        ),
        (
            vec!["map", "--rig", rig, "--log", log, "--frames-every", "0"],
            vec!["--frames-every"],
        ),
        (
            vec!["run", "--rig", rig, "--duration", "inf"],
            vec!["--duration", real],
        ),
        (
            vec!["run", "--rig", rig, "--emulate", "--camera-fps", "0"],
            vec!["--camera-fps", "(0, 60]"],
        ),
        // lidar
        (
            vec!["lidar", "info", "--port", link, "--baud", "0"],
            vec!["--baud", "1 to 4000000"],
        ),
        (
            vec!["lidar", "scan", "--port", link, "--count", "0"],
            vec!["--count", "1 to 100000"],
        ),
        (
            vec!["lidar", "emulate", "--link", link, "--junk-rate", "2"],
            vec!["--junk-rate", "[0, 1]"],
        ),
        (
            vec!["lidar", "emulate", "--link", link, "--drop-rate", "nan"],
            vec!["--drop-rate", "[0, 1]"],
        ),
        (
            vec!["lidar", "emulate", "--link", link, "--stall-every", "0"],
            vec!["--stall-every", real],
        ),
        (
            vec!["lidar", "emulate", "--link", link, "--stall-for", "inf"],
            vec!["--stall-for", real],
        ),
        (
            vec!["lidar", "emulate", "--link", link, "--down-for=-1"],
            vec!["--down-for", real],
        ),
        (
            vec!["lidar", "emulate", "--link", link, "--no-return-share", "1"],
            vec!["--no-return-share", "[0, 0.99]"],
        ),
        (
            vec!["lidar", "emulate", "--link", link, "--duration", "nan"],
            vec!["--duration", real],
        ),
        // kobuki
        (
            vec!["kobuki", "odom", "--port", link, "--linear", "nan"],
            vec!["--linear", real],
        ),
        (
            vec!["kobuki", "odom", "--port", link, "--every", "0"],
            vec!["--every"],
        ),
        (
            vec!["kobuki", "odom", "--port", link, "--count", "0"],
            vec!["--count"],
        ),
        (
            vec!["kobuki", "odom", "--port", link, "--duration=-5"],
            vec!["--duration", real],
        ),
        (
            vec!["kobuki", "emulate", "--link", link, "--slip", "2"],
            vec!["--slip", "[0, 1]"],
        ),
        (
            vec!["kobuki", "emulate", "--link", link, "--wheel-noise", "nan"],
            vec!["--wheel-noise", "[0, 1]"],
        ),
        (
            vec![
                "kobuki",
                "emulate",
                "--link",
                link,
                "--hangup-every",
                "1e300",
            ],
            vec!["--hangup-every", "86400"],
        ),
        (
            vec!["kobuki", "emulate", "--link", link, "--junk-rate=-0.1"],
            vec!["--junk-rate", "[0, 1]"],
        ),
        // contour
        (
            vec!["contour", "detect", "--image", none, "--threshold", "2"],
            vec!["--threshold", "[0, 1]"],
        ),
        (
            vec!["contour", "eval", "--data", out, "--limit", "0"],
            vec!["--limit"],
        ),
        (
            vec![
                "contour",
                "label",
                "--image",
                none,
                "--out",
                out,
                "--canny-low",
                "nan",
            ],
            vec!["--canny-low", real],
        ),
        (
            vec![
                "contour",
                "label",
                "--image",
                none,
                "--out",
                out,
                "--close-radius",
                "200",
            ],
            vec!["--close-radius", "0 to 50"],
        ),
        (
            vec![
                "contour",
                "label",
                "--image",
                none,
                "--out",
                out,
                "--min-saturation",
                "1.5",
            ],
            vec!["--min-saturation", "[0, 1]"],
        ),
        (
            vec![
                "contour",
                "label",
                "--image",
                none,
                "--out",
                out,
                "--background-distance=-1",
            ],
            vec!["--background-distance", "[0, 442]"],
        ),
        (
            vec![
                "contour",
                "label",
                "--image",
                none,
                "--out",
                out,
                "--min-area",
                "inf",
            ],
            vec!["--min-area", real],
        ),
        // seeds are any u64: anything else is refused by clap's own parser.
        (vec!["compare", "--seed", "nan"], vec!["--seed"]),
    ];
    let failures: Vec<String> = cases
        .iter()
        .filter_map(|(args, words)| refused(args, words).err())
        .collect();
    assert!(
        failures.is_empty(),
        "{} of {} cases failed:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
    // Nothing was written by any of them.
    assert!(!Path::new(out).exists() && !Path::new(log).exists());
}

#[test]
fn every_number_of_a_rig_is_checked_and_named_with_its_line() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("hostile-rig-numbers");
    let base = std::fs::read_to_string(rig_path()).unwrap();
    let log = dir.join("drive.mcap");
    // (text to replace, its replacement, key named, words of the reason)
    let cases: &[(&str, &str, &str, &str)] = &[
        ("cx = 319.5", "cx = nan", "cx", "finite"),
        ("cy = 239.5", "cy = inf", "cy", "finite"),
        ("fx = 500.0", "fx = nan", "fx", "positive"),
        ("fy = 500.0", "fy = -inf", "fy", "positive"),
        (
            "distortion = [-0.06,",
            "distortion = [nan,",
            "distortion",
            "element 1 is NaN",
        ),
        (
            "translation_m = [0.12, 0.0, 0.12]",
            "translation_m = [0.12, nan, 0.12]",
            "translation_m",
            "element 2 is NaN",
        ),
        (
            "quaternion_xyzw = [-0.5, 0.5, -0.5, 0.5]",
            "quaternion_xyzw = [-0.5, inf, -0.5, 0.5]",
            "quaternion_xyzw",
            "element 2 is inf",
        ),
        (
            "quaternion_xyzw = [-0.5, 0.5, -0.5, 0.5]",
            "quaternion_xyzw = [0.0, 0.0, 0.0, 0.0]",
            "base_from_camera",
            "quaternion",
        ),
        (
            "heading = \"gyro\"",
            "heading = \"gyro\"\nlatency_s = nan",
            "latency_s",
            "finite",
        ),
        (
            "heading = \"gyro\"",
            "heading = \"gyro\"\nlatency_s = 1e300",
            "latency_s",
            "at most 60",
        ),
        (
            "heading = \"gyro\"",
            "heading = \"gyro\"\nmax_linear_m_s = nan",
            "max_linear_m_s",
            "positive",
        ),
        (
            "heading = \"gyro\"",
            "heading = \"gyro\"\nmax_angular_rad_s = inf",
            "max_angular_rad_s",
            "positive",
        ),
        (
            "heading = \"gyro\"",
            "heading = \"gyro\"\nmax_linear_m_s = 0",
            "max_linear_m_s",
            "positive",
        ),
        (
            "wheel_base_m = 0.230",
            "wheel_base_m = nan",
            "wheel_base_m",
            "positive",
        ),
        (
            "ticks_per_metre = 11724.41658",
            "ticks_per_metre = inf",
            "ticks_per_metre",
            "positive",
        ),
        ("height_m = 0.12", "height_m = inf", "height_m", "positive"),
        ("baud = 115200", "baud = 0", "baud", "1 to 4000000"),
        ("height = 480", "height = 480\nfps = nan", "fps", "positive"),
        (
            "height = 480",
            "height = 480\nfps = 1e6",
            "fps",
            "at most 1000",
        ),
        (
            "height = 480",
            "height = 480\nlatency_s = -1",
            "latency_s",
            "at least 0",
        ),
        ("width = 640", "width = 100000", "width", "1 to 16384"),
        (
            "width = 640\nheight = 480",
            "width = 10000\nheight = 10000",
            "width",
            "50 megapixels",
        ),
        (
            "fold_height_m = 0.80",
            "fold_height_m = nan",
            "fold_height_m",
            "positive",
        ),
        (
            "opening_angle_deg = 100.0",
            "opening_angle_deg = inf",
            "opening_angle_deg",
            "30-170",
        ),
    ];
    let mut failures = Vec::new();
    for (i, (from, to, key, words)) in cases.iter().enumerate() {
        assert!(base.contains(from), "{from}");
        let src = base.replacen(from, to, 1);
        // The line of the value named: the replacement's line holding the key.
        let at = src.find(to).unwrap();
        let line = src[..at].matches('\n').count()
            + 1
            + to.lines().position(|l| l.contains(key)).unwrap_or(0);
        let path = dir.join(format!("rig-{i}.toml"));
        std::fs::write(&path, &src).unwrap();
        let args = [
            "sim",
            "drive",
            "--rig",
            path.to_str().unwrap(),
            "--out",
            log.to_str().unwrap(),
            "--seconds",
            "1",
        ];
        let line = format!("line {line}");
        // The key as the message quotes it, bare (`cx`) or under its table
        // (`camera.camera.width`).
        let key = format!("{key}`");
        if let Err(e) = refused(&args, &[&key, &line, words]) {
            failures.push(e);
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} rig cases failed:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
    assert!(!log.exists());
    // The emulators refuse such faults themselves too, before their thread starts.
    let mut config = lidarcam::devices::kobuki_emulator::KobukiEmulatorConfig::new(dir.join("k"));
    config.faults.hangup_every_s = Some(f64::NAN);
    let err = lidarcam::devices::kobuki_emulator::spawn(config)
        .err()
        .unwrap();
    assert!(err.to_string().contains("hang-up period"), "{err}");
    let mut config =
        lidarcam::devices::EmulatorConfig::new(dir.join("l"), lidarcam::lidar2d::LidarModel::A1);
    config.faults.drop_rate = 1.5;
    let err = lidarcam::devices::rplidar_emulator::spawn(config)
        .err()
        .unwrap();
    assert!(err.to_string().contains("drop rate"), "{err}");
    // The new [base] limits load, and a rig without them takes a Kobuki's.
    let src = base.replacen(
        "heading = \"gyro\"",
        "heading = \"gyro\"\nmax_linear_m_s = 0.5\nmax_angular_rad_s = 1.5",
        1,
    );
    let rig = lidarcam::rig::Rig::from_toml_str(&src, Path::new("x")).unwrap();
    let limits = lidarcam::kobuki::VelocityLimits::from_base(rig.base.as_ref().unwrap());
    assert_eq!(
        (limits.max_linear_m_s, limits.max_angular_rad_s),
        (0.5, 1.5)
    );
    let rig = lidarcam::rig::default_rig();
    let limits = lidarcam::kobuki::VelocityLimits::from_base(rig.base.as_ref().unwrap());
    assert_eq!(
        (limits.max_linear_m_s, limits.max_angular_rad_s),
        (0.7, std::f64::consts::PI)
    );
}
