//! The Kobuki driver against its emulator over pseudo-terminals: identity, odometry over a
//! long path against the emulator's true path, slip, junk, a base that stops answering, one
//! that goes away and comes back, and a port with no Kobuki on it.

use std::io::Write;
use std::time::{Duration, Instant};

use lidarcam::devices::kobuki::{Kobuki, KobukiConfig, KobukiError};
use lidarcam::devices::kobuki_emulator::{self, KobukiEmulatorConfig, KobukiEmulatorHandle};
use lidarcam::devices::pty::{Faults, Pty};
use lidarcam::kobuki::HeadingSource;

use crate::common::{lidarcam, link_path};

fn emulator(name: &str, edit: impl FnOnce(&mut KobukiEmulatorConfig)) -> KobukiEmulatorHandle {
    let mut config = KobukiEmulatorConfig::new(link_path(name));
    edit(&mut config);
    kobuki_emulator::spawn(config).unwrap()
}

fn connect(emu: &KobukiEmulatorHandle, heading: HeadingSource) -> Kobuki {
    let mut c = KobukiConfig::new(emu.link().to_str().unwrap());
    c.odometry.heading = heading;
    c.reconnect_timeout = Duration::from_secs(10);
    Kobuki::connect(c).unwrap()
}

fn wrap_pi(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// Drives legs of (v, w, simulated seconds), re-sending the command every frame as a
/// controller does, and returns the last odometry reading's firmware time.
fn drive(base: &mut Kobuki, legs: &[(f64, f64, f64)]) {
    for &(v, w, seconds) in legs {
        base.set_velocity(v, w).unwrap();
        let start = base.odometry().firmware_time_s;
        loop {
            let r = base.next_odometry().unwrap();
            if r.odom.firmware_time_s - start >= seconds {
                break;
            }
            if r.basic.timestamp_ms % 100 < 20 {
                base.set_velocity(v, w).unwrap();
            }
        }
    }
    base.set_velocity(0.0, 0.0).unwrap();
}

/// A 20 m path: straights, arcs both ways, spins, and a reverse, at up to 0.5 m/s.
const PATH: [(f64, f64, f64); 8] = [
    (0.5, 0.0, 8.0),
    (0.4, 0.5, 6.0),
    (0.0, 1.0, 3.0),
    (0.5, -0.3, 8.0),
    (-0.3, 0.0, 5.0),
    (0.45, 0.2, 10.0),
    (0.0, -1.2, 2.0),
    (0.5, 0.0, 9.0),
];

#[test]
fn identity_battery_and_gains() {
    let _exclusive = crate::common::cpu_exclusive();
    let emu = emulator("kobuki-ident", |_| {});
    let mut base = connect(&emu, HeadingSource::Gyro);
    let info = base.info().unwrap();
    let want = KobukiEmulatorConfig::new("x");
    assert_eq!(info.hardware, want.hardware);
    assert_eq!(info.firmware, want.firmware);
    assert_eq!(info.udid, want.udid);
    assert_eq!(info.udid_hex(), "4B4F4255-454D5530-00000001");
    let r = base.next_odometry().unwrap();
    assert!((r.basic.battery_v() - 16.3).abs() < 1e-9);
    let gains = base.gains().unwrap();
    assert_eq!((gains.p, gains.i, gains.d), (100_000, 100, 2_000));
    // Frames come at 50 Hz: the firmware clock advances 20 ms a frame (a starved emulator
    // skips frames on the same grid), and the host stamps follow the firmware's spacing.
    let a = base.next_odometry().unwrap();
    let b = base.next_odometry().unwrap();
    let dt_ms = b.basic.timestamp_ms.wrapping_sub(a.basic.timestamp_ms);
    assert!(dt_ms >= 20 && dt_ms.is_multiple_of(20), "{dt_ms}");
    let dt = b.stamp_s - a.stamp_s;
    assert!((dt - dt_ms as f64 / 1000.0).abs() < 0.004, "{dt}");
    drop(base);
    let stats = emu.stop();
    assert!(stats.request_extra >= 1);
    assert!(
        stats.base_control >= 1,
        "the driver stops the base when dropped"
    );
    assert_eq!(stats.last_command, (0, 0));
}

/// The target: within 1% of the distance travelled and 1 degree of heading over a
/// 20 m path without slip, against the emulator's true path, with either heading source.
#[test]
fn odometry_over_a_20_m_path_is_within_1_percent_and_1_degree() {
    let _exclusive = crate::common::cpu_exclusive();
    for (heading, seed) in [
        (HeadingSource::Gyro, 1),
        (HeadingSource::Gyro, 2),
        (HeadingSource::Encoders, 3),
    ] {
        let emu = emulator(&format!("kobuki-path-{seed}"), |c| {
            c.seed = seed;
            c.time_scale = 8.0;
        });
        let start = emu.track().latest();
        let mut base = connect(&emu, heading);
        drive(&mut base, &PATH);
        // Let the base come to rest.
        for _ in 0..50 {
            base.next_odometry().unwrap();
        }
        let odom = base.odometry();
        let truth = emu.track().latest();
        let stats = emu.stats();
        assert!(stats.true_distance_m > 20.0, "{}", stats.true_distance_m);
        // The odometry's frame starts at the base's first pose, heading zero.
        let (dx, dy) = (truth.x_m - start.x_m, truth.y_m - start.y_m);
        let (c, s) = (start.yaw_rad.cos(), start.yaw_rad.sin());
        let (tx, ty) = (c * dx + s * dy, -s * dx + c * dy);
        let position_error = ((odom.x_m - tx).powi(2) + (odom.y_m - ty).powi(2)).sqrt();
        let heading_error = wrap_pi(odom.yaw_rad - (truth.yaw_rad - start.yaw_rad)).to_degrees();
        assert!(
            position_error < 0.01 * stats.true_distance_m,
            "{heading:?}: {position_error:.3} m over {:.1} m",
            stats.true_distance_m
        );
        assert!(
            heading_error.abs() < 1.0,
            "{heading:?}: {heading_error:.3} deg"
        );
        assert!(
            (odom.distance_m - stats.true_distance_m).abs() < 0.01 * stats.true_distance_m,
            "{} vs {}",
            odom.distance_m,
            stats.true_distance_m
        );
        assert_eq!(base.stats().decode.checksum_errors, 0);
    }
}

#[test]
fn slip_shows_as_odometry_that_overestimates_the_path() {
    let _exclusive = crate::common::cpu_exclusive();
    let emu = emulator("kobuki-slip", |c| {
        c.wheels.slip = 0.05;
        c.time_scale = 8.0;
    });
    let mut base = connect(&emu, HeadingSource::Gyro);
    drive(&mut base, &[(0.5, 0.0, 10.0)]);
    for _ in 0..50 {
        base.next_odometry().unwrap();
    }
    let odom = base.odometry();
    let truth = emu.stats().true_distance_m;
    // The wheels turn 1 / 0.95 times as far as the base goes.
    let ratio = odom.distance_m / truth;
    assert!((ratio - 1.0 / 0.95).abs() < 0.01, "{ratio}");
}

#[test]
fn junk_and_dropped_bytes_are_resynchronised_and_the_odometry_survives() {
    let _exclusive = crate::common::cpu_exclusive();
    let emu = emulator("kobuki-junk", |c| {
        c.faults = Faults {
            junk_rate: 0.2,
            drop_rate: 0.002,
            ..Faults::default()
        };
        c.time_scale = 4.0;
    });
    let start = emu.track().latest();
    let mut base = connect(&emu, HeadingSource::Gyro);
    drive(&mut base, &[(0.4, 0.3, 8.0), (0.5, 0.0, 4.0)]);
    for _ in 0..50 {
        base.next_odometry().unwrap();
    }
    let stats = base.stats();
    let emu_stats = emu.stats();
    assert!(emu_stats.junk_bytes > 0 && emu_stats.dropped_bytes > 0);
    assert!(stats.decode.checksum_errors > 0, "{stats:?}");
    assert!(
        stats.decode.resyncs > 0 && stats.decode.skipped_bytes > 0,
        "{stats:?}"
    );
    // Encoder counts are cumulative, so frames lost on the line cost no distance.
    let odom = base.odometry();
    let truth = emu.track().latest();
    let (dx, dy) = (truth.x_m - start.x_m, truth.y_m - start.y_m);
    let error = ((odom.x_m - dx).powi(2) + (odom.y_m - dy).powi(2)).sqrt();
    assert!(error < 0.01 * emu_stats.true_distance_m, "{error}");
}

#[test]
fn a_base_that_stops_answering_is_reported_and_picked_up_again() {
    let _exclusive = crate::common::cpu_exclusive();
    let emu = emulator("kobuki-stall", |c| {
        c.faults = Faults {
            stall_every_s: Some(1.5),
            stall_for_s: 1.0,
            ..Faults::default()
        };
    });
    let mut base = connect(&emu, HeadingSource::Gyro);
    let start = Instant::now();
    let mut silences = 0;
    let mut readings = 0;
    while start.elapsed() < Duration::from_secs(3) {
        match base.next_odometry() {
            Ok(_) => readings += 1,
            Err(KobukiError::Silent { silent_ms, port }) => {
                assert!(silent_ms >= 500 && port.contains("kobuki-stall"));
                silences += 1;
            }
            Err(e) => panic!("{e}"),
        }
    }
    assert!(silences >= 1, "{silences}");
    assert_eq!(base.stats().silences, silences);
    // 3 s at 50 Hz less the 1 s stall, give or take the start.
    assert!(readings > 80 && readings < 115, "{readings}");
    let message = KobukiError::Silent {
        port: "/dev/kobuki".into(),
        silent_ms: 700,
    }
    .to_string();
    assert!(message.contains("stopped answering"), "{message}");
}

#[test]
fn a_base_that_goes_away_is_reconnected_and_the_odometry_carries_on() {
    let _exclusive = crate::common::cpu_exclusive();
    let emu = emulator("kobuki-hangup", |c| {
        c.faults = Faults {
            hangup_every_s: Some(1.0),
            down_for_s: 0.6,
            ..Faults::default()
        };
    });
    let start = emu.track().latest();
    let mut base = connect(&emu, HeadingSource::Gyro);
    // The emulated base stops its wheels when its host goes away, as a real one left
    // without commands would not: drive only after the hang-up.
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(2) {
        base.next_odometry().unwrap();
    }
    assert!(base.stats().reconnects >= 1, "{:?}", base.stats());
    assert!(emu.stats().hangups >= 1);
    base.set_velocity(0.3, 0.0).unwrap();
    let t1 = Instant::now();
    while t1.elapsed() < Duration::from_millis(1500) {
        base.next_odometry().unwrap();
        base.set_velocity(0.3, 0.0).unwrap();
    }
    base.set_velocity(0.0, 0.0).unwrap();
    for _ in 0..40 {
        base.next_odometry().unwrap();
    }
    let odom = base.odometry();
    let truth = emu.track().latest();
    let moved = ((truth.x_m - start.x_m).powi(2) + (truth.y_m - start.y_m).powi(2)).sqrt();
    // Hang-ups come every second and stop the wheels: the base covers less than 0.45 m.
    assert!(moved > 0.1, "{moved}");
    assert!(
        (odom.distance_m - moved).abs() < 0.02,
        "{} vs {moved}",
        odom.distance_m
    );
    assert_eq!(base.stats().odometry_restarts, 0);
}

#[test]
fn a_port_with_no_kobuki_on_it_is_refused_with_a_clear_message() {
    let _exclusive = crate::common::cpu_exclusive();
    let link = link_path("kobuki-garbage");
    let mut pty = Pty::open(&link, Duration::from_millis(5)).unwrap();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let writer = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut x = 12345u32;
            while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                let bytes: Vec<u8> = (0..64)
                    .map(|_| {
                        x ^= x << 13;
                        x ^= x >> 17;
                        x ^= x << 5;
                        // Never the header's first byte: pure garbage.
                        (x as u8) & 0x7F
                    })
                    .collect();
                let _ = pty.master.write_all(&bytes);
                std::thread::sleep(Duration::from_millis(5));
            }
        })
    };
    let err = match Kobuki::connect(KobukiConfig::new(link.to_str().unwrap())) {
        Err(e) => e,
        Ok(_) => panic!("garbage taken for a Kobuki"),
    };
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    writer.join().unwrap();
    let message = err.to_string();
    assert!(matches!(err, KobukiError::NoFeedback { skipped, .. } if skipped > 100));
    assert!(message.contains("is it a Kobuki"), "{message}");
    // A port that does not exist.
    let (ok, _, stderr) = lidarcam(&["kobuki", "info", "--port", "/nonexistent/kobuki"]);
    assert!(!ok);
    assert!(stderr.contains("/nonexistent/kobuki"), "{stderr}");
}

#[test]
fn the_cli_reads_the_emulated_base() {
    let _exclusive = crate::common::cpu_exclusive();
    let link = link_path("kobuki-cli");
    let link_s = link.to_str().unwrap().to_string();
    let mut emu = std::process::Command::new(env!("CARGO_BIN_EXE_lidarcam"))
        .args(["kobuki", "emulate", "--link", &link_s, "--duration", "8"])
        .spawn()
        .unwrap();
    let t = Instant::now();
    while !link.exists() && t.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let (ok, stdout, stderr) = lidarcam(&["kobuki", "info", "--port", &link_s, "--json"]);
    assert!(ok, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["hardware_version"], "1.0.4");
    assert_eq!(v["firmware_version"], "1.2.0");
    assert_eq!(v["udid"], "4B4F4255-454D5530-00000001");
    assert!((v["battery_v"].as_f64().unwrap() - 16.3).abs() < 1e-9);
    // Drive forward at 0.2 m/s for 1.5 s and read the poses.
    let (ok, stdout, stderr) = lidarcam(&[
        "kobuki",
        "odom",
        "--port",
        &link_s,
        "--json",
        "--duration",
        "1.5",
        "--linear",
        "0.2",
    ]);
    assert!(ok, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let poses = v["poses"].as_array().unwrap();
    assert!(poses.len() > 60, "{}", poses.len());
    let last = &poses[poses.len() - 1];
    let x = last["x_m"].as_f64().unwrap();
    // 1.5 s at 0.2 m/s, less the acceleration and the time to the first command.
    assert!(x > 0.2 && x < 0.31, "{x}");
    assert!(last["y_m"].as_f64().unwrap().abs() < 0.01);
    assert!(v["stats"]["frames"].as_u64().unwrap() > 60);
    let _ = emu.kill();
    let _ = emu.wait();
}

/// Mean forward speed of the odometry over the poses of the last `seconds` of a JSON pose
/// list (`kobuki odom --json`): distance over time, independent of the driver's own `v_m_s`.
fn mean_speed_over_last(poses: &[serde_json::Value], seconds: f64) -> f64 {
    let t = |p: &serde_json::Value| p["firmware_time_s"].as_f64().unwrap();
    let last = poses.last().unwrap();
    let first = poses.iter().find(|p| t(p) >= t(last) - seconds).unwrap();
    let d = |p: &serde_json::Value| p["distance_m"].as_f64().unwrap();
    (d(last) - d(first)) / (t(last) - t(first))
}

#[test]
fn the_cli_clamps_a_fast_command_to_the_base_limit_and_refuses_absurd_ones() {
    let _exclusive = crate::common::cpu_exclusive();
    let emu = emulator("kobuki-clamp-cli", |_| {});
    let link = emu.link().to_str().unwrap().to_string();
    // 1e300 and inf are not speeds: refused before the base is opened.
    for (option, value) in [
        ("--linear", "1e300"),
        ("--angular", "inf"),
        ("--linear", "nan"),
    ] {
        let (ok, _, stderr) = lidarcam(&["kobuki", "odom", "--port", &link, option, value]);
        assert!(!ok);
        assert!(
            stderr.contains(option) && stderr.contains(value),
            "{stderr}"
        );
        assert!(!stderr.contains("panicked at"), "{stderr}");
    }
    assert_eq!(emu.stats().base_control, 0, "nothing was sent");
    // 2 m/s: driven at the Kobuki's 0.7, with a warning and `clamped` in the JSON.
    let (ok, stdout, stderr) = lidarcam(&[
        "kobuki",
        "odom",
        "--port",
        &link,
        "--json",
        "--duration",
        "2.5",
        "--linear",
        "2",
    ]);
    assert!(ok, "{stderr}");
    assert!(
        stderr.contains("warning") && stderr.contains("0.7"),
        "{stderr}"
    );
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["clamped"], true);
    assert!((v["linear_m_s"].as_f64().unwrap() - 0.7).abs() < 1e-9);
    assert!((v["limits"]["max_linear_m_s"].as_f64().unwrap() - 0.7).abs() < 1e-9);
    let poses = v["poses"].as_array().unwrap();
    // Up to speed after 0.7 s at 1 m/s^2: the last second is at the limit.
    let speed = mean_speed_over_last(poses, 1.0);
    assert!((speed - 0.7).abs() < 0.03, "{speed} m/s");
    let stats = emu.stats();
    // (The last command is the stop `kobuki odom` sends at the end, so the speed above is
    // what shows the limit was driven.)
    // The emulator's own clamp had nothing to do: the driver sent the limit.
    assert_eq!(stats.base_control_clamped, 0);
}

#[test]
fn the_driver_and_the_emulator_hold_every_command_to_the_limits() {
    use lidarcam::kobuki::VelocityLimits;
    use lidarcam::kobuki::protocol::base_control;
    let _exclusive = crate::common::cpu_exclusive();
    let emu = emulator("kobuki-clamp-lib", |_| {});
    let mut c = KobukiConfig::new(emu.link().to_str().unwrap());
    c.limits = VelocityLimits {
        max_linear_m_s: 0.3,
        max_angular_rad_s: 1.0,
    };
    let mut base = Kobuki::connect(c).unwrap();
    assert!(!base.set_velocity(0.2, 0.5).unwrap());
    assert!(base.set_velocity(0.6, 0.0).unwrap());
    assert!(base.set_velocity(f64::NAN, 0.0).unwrap());
    assert_eq!(base.stats().velocity_clamped, 2);
    // A raw command past the driver's clamp (3 m/s): the emulated base drives at its own
    // limit, a Kobuki's 0.7 m/s, as measured by its true path.
    let raw = base_control(3.0, 0.0, 0.230);
    let start = base.odometry().firmware_time_s;
    let mut poses = Vec::new();
    while poses
        .last()
        .is_none_or(|p: &lidarcam::kobuki::OdomEstimate| p.firmware_time_s - start < 2.5)
    {
        base.command(raw).unwrap();
        for _ in 0..5 {
            poses.push(base.next_odometry().unwrap().odom);
        }
    }
    base.set_velocity(0.0, 0.0).unwrap();
    let stats = emu.stats();
    assert!(stats.base_control_clamped > 0);
    // Over the last second (up to speed after 0.7 s at 1 m/s^2): the limit, not 3 m/s.
    let last = poses.last().unwrap();
    let first = poses
        .iter()
        .find(|p| p.firmware_time_s >= last.firmware_time_s - 1.0)
        .unwrap();
    let speed =
        (last.distance_m - first.distance_m) / (last.firmware_time_s - first.firmware_time_s);
    assert!((speed - 0.7).abs() < 0.03, "{speed} m/s");
}
