//! The RPLiDAR driver against the emulator over pseudo-terminals: identity, modes, scans that
//! match the simulated room, junk, stalls, hang-ups, captures.

use std::io::Write;
use std::time::{Duration, Instant};

use lidarcam::devices::rplidar_emulator::{
    self, EmulatorConfig, EmulatorHandle, Faults, NoReturnAngles,
};
use lidarcam::devices::{DriverError, Rplidar, RplidarConfig};
use lidarcam::lidar2d::{LaserScan, LidarModel};
use lidarcam::rplidar::protocol::{self, Descriptor, ans, cmd, conf};
use nalgebra::{Point3, Vector3};
use serialport::SerialPort;

use crate::common::{lidarcam, link_path};

fn emulator(name: &str, model: LidarModel, faults: Faults) -> (EmulatorHandle, EmulatorConfig) {
    let mut config = EmulatorConfig::new(link_path(name), model);
    config.faults = faults;
    let handle = rplidar_emulator::spawn(config.clone()).unwrap();
    (handle, config)
}

fn connect(config: &EmulatorConfig) -> Rplidar {
    let mut c = RplidarConfig::new(config.link.to_str().unwrap(), 115_200);
    c.reconnect_timeout = Duration::from_secs(10);
    Rplidar::connect(c).unwrap()
}

/// Fraction of valid rays whose range is within 5 cm of the noiseless range in the emulator's
/// room along the ray's ROS angle, and the median absolute error (metres).
fn agreement_with_room(scan: &LaserScan, config: &EmulatorConfig) -> (f64, f64) {
    let origin: Point3<f64> = config.world_from_lidar.translation.vector.into();
    let mut errors = Vec::new();
    for i in 0..scan.ranges.len() {
        if !scan.is_valid(i) {
            continue;
        }
        let a = scan.angle(i);
        let dir = config.world_from_lidar.rotation * Vector3::new(a.cos(), a.sin(), 0.0);
        if let Some(hit) = config.scene.cast(&origin, &dir) {
            errors.push((scan.ranges[i] as f64 - hit.distance).abs());
        }
    }
    // The emulator sends 42% of its nodes with no return, as a real A1 does.
    assert!(errors.len() > scan.ranges.len() * 2 / 5, "too few returns");
    let close = errors.iter().filter(|&&e| e < 0.05).count() as f64 / errors.len() as f64;
    errors.sort_by(f64::total_cmp);
    (close, errors[errors.len() / 2])
}

/// Reads `count` scans and checks them against the room. A revolution whose first or last
/// samples were lost on the line is shorter: `min_share` of the expected rays is accepted.
fn check_scans(
    lidar: &mut Rplidar,
    config: &EmulatorConfig,
    count: usize,
    expected_rays: f64,
    min_share: f64,
) {
    for _ in 0..count {
        let scan = lidar.next_scan().unwrap();
        let n = scan.ranges.len() as f64;
        assert!(
            n > min_share * expected_rays && n < 1.1 * expected_rays,
            "{n} rays, expected about {expected_rays}"
        );
        assert!(scan.angle_increment > 0.0, "counter-clockwise");
        assert!(scan.time_increment < 0.0, "ranges[0] is the last measured");
        let (close, median) = agreement_with_room(&scan, config);
        assert!(close > 0.9, "{close:.3} of the rays agree with the room");
        assert!(median < 0.01, "median error {median:.4} m");
    }
}

#[test]
fn identity_health_and_scan_modes() {
    let _exclusive = crate::common::cpu_exclusive();
    for (model, name, motor_cmd) in [
        (LidarModel::A1, "A1M8", None),
        (LidarModel::A2, "A2M8", Some("SET_MOTOR_PWM")),
        (LidarModel::S1, "S1", Some("HQ_MOTOR_SPEED_CTRL")),
    ] {
        let (emu, config) = emulator(&format!("ident-{name}"), model, Faults::default());
        let mut lidar = connect(&config);
        assert_eq!(lidar.info().model_name(), name);
        assert_eq!(lidar.info().serial, config.serial);
        assert_eq!(lidar.health().unwrap().status, 0);
        let (modes, typical) = lidar.scan_modes().unwrap();
        assert_eq!(modes.len(), 2);
        assert_eq!(modes[0].name, "Standard");
        assert_eq!(modes[0].answer_type, ans::MEASUREMENT);
        let spec = model.spec();
        let sps = 360.0 * spec.scan_rate_hz / spec.angular_step_deg;
        assert!((modes[0].us_per_sample - 1e6 / sps).abs() < 0.01);
        assert_eq!(modes[0].max_distance_m, spec.range_max_m);
        assert_eq!(typical, 1);
        lidar.set_motor(true).unwrap();
        lidar.set_motor(false).unwrap();
        drop(lidar);
        let stats = emu.stop();
        if let Some(m) = motor_cmd {
            assert!(
                stats.request_log.iter().any(|r| r == m),
                "{:?}",
                stats.request_log
            );
        }
    }
}

#[test]
fn standard_express_and_dense_scans_see_the_simulated_room() {
    let _exclusive = crate::common::cpu_exclusive();
    for (model, mode, factor) in [
        (LidarModel::A1, "Standard", 1.0),
        (LidarModel::A1, "Express", 2.0),
        (LidarModel::S1, "DenseBoost", 1.0),
    ] {
        let (_emu, config) = emulator(&format!("scan-{mode}"), model, Faults::default());
        let mut lidar = connect(&config);
        let m = lidar.choose_mode(Some(mode)).unwrap();
        lidar.start_scan(&m).unwrap();
        let spec = model.spec();
        check_scans(
            &mut lidar,
            &config,
            3,
            factor * 360.0 / spec.angular_step_deg,
            0.9,
        );
        let stats = lidar.stats();
        assert_eq!(stats.decode.skipped_bytes, 0, "{stats:?}");
        assert_eq!(stats.decode.checksum_errors, 0);
    }
}

#[test]
fn the_typical_mode_is_chosen_when_decodable() {
    let _exclusive = crate::common::cpu_exclusive();
    let (_emu, config) = emulator("typical", LidarModel::A1, Faults::default());
    let mut lidar = connect(&config);
    assert_eq!(lidar.choose_mode(None).unwrap().name, "Express");
    match lidar.choose_mode(Some("Boost")) {
        Err(DriverError::NoSuchMode { available, .. }) => assert!(available.contains("Express")),
        other => panic!("expected NoSuchMode, got {:?}", other.map(|m| m.name)),
    }
}

#[test]
fn junk_and_dropped_bytes_are_resynchronised_and_counted() {
    let _exclusive = crate::common::cpu_exclusive();
    let faults = Faults {
        // About 10 bursts of junk a second (the emulator writes every 5 ms), and one byte in
        // 1000 lost: about 10 a second, so a second of scans is sure to see both.
        junk_rate: 0.05,
        drop_rate: 0.001,
        ..Faults::default()
    };
    for mode in ["Standard", "Express"] {
        let (emu, config) = emulator(&format!("junk-{mode}"), LidarModel::A1, faults.clone());
        let mut lidar = connect(&config);
        let m = lidar.choose_mode(Some(mode)).unwrap();
        lidar.start_scan(&m).unwrap();
        let factor = if mode == "Express" { 2.0 } else { 1.0 };
        check_scans(&mut lidar, &config, 6, factor * 360.0 / 0.99, 0.7);
        let stats = lidar.stats();
        let emu_stats = emu.stats();
        assert!(emu_stats.junk_bytes > 0 && emu_stats.dropped_bytes > 0);
        assert!(stats.decode.resyncs > 0, "{stats:?}");
        assert!(stats.decode.skipped_bytes > 0, "{stats:?}");
    }
}

#[test]
fn a_hang_up_is_followed_by_reconnection() {
    let _exclusive = crate::common::cpu_exclusive();
    let faults = Faults {
        hangup_every_s: Some(1.2),
        down_for_s: 0.7,
        ..Faults::default()
    };
    let (emu, config) = emulator("hangup", LidarModel::A1, faults);
    let mut lidar = connect(&config);
    let m = lidar.choose_mode(Some("Standard")).unwrap();
    lidar.start_scan(&m).unwrap();
    let start = Instant::now();
    let mut scans = 0;
    while start.elapsed() < Duration::from_secs(4) {
        let scan = lidar.next_scan().unwrap();
        assert!(scan.ranges.len() > 300);
        scans += 1;
    }
    let stats = lidar.stats();
    assert!(stats.reconnects >= 1, "{stats:?}");
    assert!(emu.stats().hangups >= 1);
    // 4 s at 5.5 Hz less the time down and reconnecting.
    assert!(scans >= 10, "{scans} scans");
    check_scans(&mut lidar, &config, 2, 360.0 / 0.99, 0.9);
}

#[test]
fn a_stall_restarts_the_scan() {
    let _exclusive = crate::common::cpu_exclusive();
    let faults = Faults {
        stall_every_s: Some(0.8),
        stall_for_s: 2.6,
        ..Faults::default()
    };
    let (_emu, config) = emulator("stall", LidarModel::A1, faults);
    let mut lidar = connect(&config);
    let m = lidar.choose_mode(Some("Standard")).unwrap();
    lidar.start_scan(&m).unwrap();
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(4) {
        lidar.next_scan().unwrap();
    }
    assert!(lidar.stats().restarts >= 1, "{:?}", lidar.stats());
    check_scans(&mut lidar, &config, 2, 360.0 / 0.99, 0.9);
}

#[test]
fn a_different_device_is_refused_by_serial_number() {
    let _exclusive = crate::common::cpu_exclusive();
    let (_emu, config) = emulator("serial", LidarModel::A1, Faults::default());
    let mut c = RplidarConfig::new(config.link.to_str().unwrap(), 115_200);
    c.expected_serial = Some("00112233445566778899AABBCCDDEEFF".into());
    match Rplidar::connect(c) {
        Err(DriverError::WrongDevice { found, .. }) => {
            assert_eq!(
                found,
                lidarcam::rplidar::DeviceInfo::decode(
                    &[0x18, 0x1D, 0x01, 7]
                        .iter()
                        .copied()
                        .chain(config.serial)
                        .collect::<Vec<_>>()
                )
                .unwrap()
                .serial_hex()
            );
        }
        Err(e) => panic!("expected WrongDevice, got {e}"),
        Ok(_) => panic!("expected WrongDevice, got a connection"),
    }
}

#[test]
fn a_silent_port_times_out_with_a_clear_error() {
    let _exclusive = crate::common::cpu_exclusive();
    let (_master, slave) = serialport::TTYPort::pair().unwrap();
    let path = slave.name().unwrap();
    let start = Instant::now();
    let err = Rplidar::connect(RplidarConfig::new(&path, 115_200))
        .err()
        .expect("no device");
    assert!(matches!(err, DriverError::Timeout { .. }), "{err}");
    assert!(err.to_string().contains("GET_INFO"), "{err}");
    assert!(start.elapsed() < Duration::from_secs(3));
}

/// Reads one reply: descriptor and payload.
fn read_reply(port: &mut dyn serialport::SerialPort) -> (Descriptor, Vec<u8>) {
    let mut head = [0u8; 7];
    port.read_exact(&mut head).unwrap();
    let d = Descriptor::decode(&head).unwrap();
    let mut payload = vec![0u8; d.length as usize];
    if d.mode == protocol::SendMode::Single {
        port.read_exact(&mut payload).unwrap();
    }
    (d, payload)
}

#[test]
fn the_sdk_request_sequence_is_answered_in_order() {
    let _exclusive = crate::common::cpu_exclusive();
    // Reference section 1.9: what ultra_simple sends to an A1 (fw 1.29).
    let (_emu, config) = emulator("sdk", LidarModel::A1, Faults::default());
    let mut port = serialport::new(config.link.to_str().unwrap(), 115_200)
        .timeout(Duration::from_secs(2))
        .open()
        .unwrap();
    let mut ask = |bytes: Vec<u8>, expect: Option<u8>| -> Vec<u8> {
        port.write_all(&bytes).unwrap();
        match expect {
            Some(t) => {
                let (d, p) = read_reply(port.as_mut());
                assert_eq!(d.data_type, t, "reply to {:02X?}", bytes);
                p
            }
            None => {
                std::thread::sleep(Duration::from_millis(100));
                Vec::new()
            }
        }
    };
    let info = ask(
        protocol::encode_request(cmd::GET_INFO, &[]),
        Some(ans::DEVINFO),
    );
    assert_eq!(info[0], 0x18);
    ask(
        protocol::encode_request(cmd::GET_INFO, &[]),
        Some(ans::DEVINFO),
    );
    let health = ask(
        protocol::encode_request(cmd::GET_HEALTH, &[]),
        Some(ans::DEVHEALTH),
    );
    assert_eq!(health, vec![0, 0, 0]);
    let rot = ask(
        protocol::encode_get_conf(conf::DESIRED_ROT_FREQ, None),
        Some(ans::GET_LIDAR_CONF),
    );
    assert_eq!(
        u32::from_le_bytes(rot[..4].try_into().unwrap()),
        conf::DESIRED_ROT_FREQ
    );
    ask(protocol::encode_request(cmd::STOP, &[]), None);
    let typical = ask(
        protocol::encode_get_conf(conf::SCAN_MODE_TYPICAL, None),
        Some(ans::GET_LIDAR_CONF),
    );
    let mode = u16::from_le_bytes([typical[4], typical[5]]);
    for t in [
        conf::SCAN_MODE_US_PER_SAMPLE,
        conf::SCAN_MODE_MAX_DISTANCE,
        conf::SCAN_MODE_ANS_TYPE,
        conf::SCAN_MODE_NAME,
    ] {
        let r = ask(
            protocol::encode_get_conf(t, Some(mode)),
            Some(ans::GET_LIDAR_CONF),
        );
        assert_eq!(u32::from_le_bytes(r[..4].try_into().unwrap()), t);
        if t == conf::SCAN_MODE_NAME {
            assert_eq!(&r[4..], b"Express\0");
        }
    }
    let rate = ask(
        protocol::encode_request(cmd::GET_SAMPLERATE, &[]),
        Some(ans::SAMPLE_RATE),
    );
    assert_eq!(u16::from_le_bytes([rate[0], rate[1]]), 500);
    port.write_all(&protocol::encode_express_scan(mode as u8))
        .unwrap();
    let (d, _) = read_reply(port.as_mut());
    assert_eq!(d, Descriptor::looping(ans::CAPSULED, 84));
    port.write_all(&protocol::encode_request(cmd::STOP, &[]))
        .unwrap();
}

#[test]
fn cli_info_scan_capture_and_offline_decode() {
    let _exclusive = crate::common::cpu_exclusive();
    let (_emu, config) = emulator("cli", LidarModel::A1, Faults::default());
    let port = config.link.to_str().unwrap().to_string();
    let (ok, out, err) = lidarcam(&["lidar", "info", "--port", &port, "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["model"], "A1M8");
    assert_eq!(v["firmware"], "1.29");
    assert_eq!(v["health"], "ok");
    assert_eq!(v["scan_modes"].as_array().unwrap().len(), 2);
    for key in [
        "id",
        "name",
        "answer_type",
        "us_per_sample",
        "max_distance_m",
    ] {
        assert!(v["scan_modes"][0].get(key).is_some(), "{key}");
    }
    let capture = link_path("cli-capture.bin");
    let (ok, out, err) = lidarcam(&[
        "lidar",
        "scan",
        "--port",
        &port,
        "--count",
        "3",
        "--mode",
        "Standard",
        "--json",
        "--capture",
        capture.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let scans = v["scans"].as_array().unwrap();
    assert_eq!(scans.len(), 3);
    for key in [
        "stamp",
        "angle_min",
        "angle_increment",
        "time_increment",
        "range_min",
        "range_max",
        "ranges",
        "intensities",
    ] {
        assert!(scans[0].get(key).is_some(), "{key}");
    }
    // The capture holds host commands and device bytes; offline decoding finds the same
    // revolutions, sample for sample.
    let (ok, out, err) = lidarcam(&[
        "lidar",
        "decode",
        "--input",
        capture.to_str().unwrap(),
        "--json",
    ]);
    assert!(ok, "{err}");
    let d: serde_json::Value = serde_json::from_str(&out).unwrap();
    let decoded = d["scans"].as_array().unwrap();
    assert!(decoded.len() >= 3, "{} revolutions", decoded.len());
    for (live, off) in scans.iter().zip(decoded) {
        let ranges = live["ranges"].as_array().unwrap();
        let samples = off["samples"].as_array().unwrap();
        assert_eq!(ranges.len(), samples.len(), "one ray per sample");
        // ranges[0] is the last sample measured.
        let last = &samples[samples.len() - 1];
        let mm = last[1].as_f64().unwrap();
        if mm > 0.0 {
            assert!((ranges[0].as_f64().unwrap() * 1000.0 - mm).abs() < 0.01);
        }
    }
    assert_eq!(d["resyncs"], 0);
    assert!(d.get("skipped_bytes").is_some());
    std::fs::remove_file(capture).ok();
}

#[test]
fn cli_bad_input_gets_clear_errors() {
    let _exclusive = crate::common::cpu_exclusive();
    let (ok, _, err) = lidarcam(&["lidar", "info", "--port", "/nonexistent/ttyUSB9"]);
    assert!(!ok);
    assert!(err.contains("cannot open /nonexistent/ttyUSB9"), "{err}");
    let missing = link_path("no-such-capture.bin");
    let (ok, _, err) = lidarcam(&["lidar", "decode", "--input", missing.to_str().unwrap()]);
    assert!(!ok);
    assert!(err.contains(missing.to_str().unwrap()), "{err}");
    // Random bytes decode to nothing, every byte accounted as skipped: the JSON says so, and
    // the command fails (a capture without one sample is not a capture).
    let junk = link_path("junk-capture.bin");
    let bytes: Vec<u8> = (0..5000u32)
        .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
        .collect();
    std::fs::write(&junk, &bytes).unwrap();
    let (ok, out, err) = lidarcam(&[
        "lidar",
        "decode",
        "--input",
        junk.to_str().unwrap(),
        "--json",
    ]);
    assert!(!ok, "exit 0 on junk");
    assert!(err.contains("no RPLiDAR sample"), "{err}");
    assert!(err.contains(junk.to_str().unwrap()), "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["scans"].as_array().unwrap().len(), 0);
    assert!(v["skipped_bytes"].as_u64().unwrap() > 4900, "{v}");
    std::fs::remove_file(junk).ok();
    let (_emu, config) = emulator("cli-bad-mode", LidarModel::A1, Faults::default());
    let port = config.link.to_str().unwrap().to_string();
    let (ok, _, err) = lidarcam(&["lidar", "scan", "--port", &port, "--mode", "Boost"]);
    assert!(!ok);
    assert!(err.contains("Boost") && err.contains("Express"), "{err}");
}

#[test]
fn a_truncated_capture_yields_what_it_holds() {
    let _exclusive = crate::common::cpu_exclusive();
    let (_emu, config) = emulator("truncated", LidarModel::A1, Faults::default());
    let mut lidar = connect(&config);
    let capture = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    struct Sink(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);
    impl Write for Sink {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    lidar.set_capture(Box::new(Sink(capture.clone())));
    let m = lidar.choose_mode(Some("Express")).unwrap();
    lidar.start_scan(&m).unwrap();
    let live: Vec<LaserScan> = (0..4).map(|_| lidar.next_scan().unwrap()).collect();
    drop(lidar);
    let bytes = capture.lock().unwrap().clone();
    let full = lidarcam::rplidar::decode_capture(&bytes);
    assert!(full.scans.len() >= 4);
    for (a, b) in live.iter().zip(&full.scans) {
        assert_eq!(a.ranges.len(), b.samples.len());
    }
    let mut previous = 0;
    for cut in [
        bytes.len() / 4,
        bytes.len() / 2,
        bytes.len() * 3 / 4,
        bytes.len() - 3,
    ] {
        let part = lidarcam::rplidar::decode_capture(&bytes[..cut]);
        assert!(part.scans.len() >= previous && part.scans.len() <= full.scans.len());
        for (a, b) in part.scans.iter().zip(&full.scans) {
            assert_eq!(a.samples, b.samples, "a cut changes nothing before it");
        }
        previous = part.scans.len();
    }
}

/// Slamtec's SDK framing, written from reference sections 1.10 and 1.7, not from the decoder:
/// the loop bytes are cut into 5-byte nodes; byte 0 must have bit 0 != bit 1 (else it is
/// dropped), byte 1 must have bit 0 set (else the node restarts and that byte is dropped); a
/// node with S = 1 publishes the scan in progress and starts the next, and nodes before the
/// first S are dropped. The published scans, as (angle Q6, distance Q2, quality) per node.
fn sdk_scans(body: &[u8]) -> Vec<Vec<(u16, u16, u8)>> {
    let mut rec: Vec<u8> = Vec::with_capacity(5);
    let mut scans = Vec::new();
    let mut current: Option<Vec<(u16, u16, u8)>> = None;
    for &b in body {
        match rec.len() {
            0 if (b & 1) == ((b >> 1) & 1) => continue,
            1 if b & 1 == 0 => {
                rec.clear();
                continue;
            }
            _ => rec.push(b),
        }
        if rec.len() == 5 {
            let node = (
                u16::from_le_bytes([rec[1], rec[2]]) >> 1,
                u16::from_le_bytes([rec[3], rec[4]]),
                rec[0] >> 2,
            );
            if rec[0] & 1 == 1 {
                scans.extend(current.take());
                current = Some(Vec::new());
            }
            if let Some(c) = current.as_mut() {
                c.push(node);
            }
            rec.clear();
        }
    }
    scans
}

/// The device bytes of `seconds` of a standard scan, read raw from the emulator.
fn raw_standard_scan(config: &EmulatorConfig, seconds: f64) -> Vec<u8> {
    let mut port = serialport::new(config.link.to_str().unwrap(), 115_200)
        .timeout(Duration::from_millis(50))
        .open()
        .unwrap();
    port.write_all(&protocol::encode_request(cmd::SCAN, &[]))
        .unwrap();
    let mut bytes = Vec::new();
    let mut buf = [0u8; 4096];
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        if let Ok(n) = port.read(&mut buf) {
            bytes.extend_from_slice(&buf[..n]);
        }
    }
    port.write_all(&protocol::encode_request(cmd::STOP, &[]))
        .unwrap();
    bytes
}

#[test]
fn no_return_nodes_at_out_of_sequence_angles_keep_what_the_sdk_keeps() {
    let _exclusive = crate::common::cpu_exclusive();
    let (_emu, config) = emulator("no-return", LidarModel::A1, Faults::default());
    let bytes = raw_standard_scan(&config, 2.5);
    assert_eq!(
        Descriptor::decode(&bytes).unwrap(),
        Descriptor::looping(ans::MEASUREMENT, 5)
    );
    let sdk = sdk_scans(&bytes[7..]);
    let nodes: Vec<(u16, u16, u8)> = sdk.iter().flatten().copied().collect();
    // By default, as real A1s: about 42% of the nodes have no return, and the angle fields of
    // most of those are out of sequence by more than 2 degrees.
    let zeros: Vec<usize> = (1..nodes.len() - 1).filter(|&i| nodes[i].1 == 0).collect();
    let share = zeros.len() as f64 / nodes.len() as f64;
    assert!((0.35..0.5).contains(&share), "{share} with no return");
    let off = |i: usize| {
        let d = (nodes[i].0 as f64 - nodes[i - 1].0 as f64) / 64.0;
        d.rem_euclid(360.0).min((-d).rem_euclid(360.0))
    };
    let scattered = zeros.iter().filter(|&&i| off(i) > 2.0).count();
    assert!(
        scattered as f64 > 0.5 * zeros.len() as f64,
        "{scattered} of {} out of sequence",
        zeros.len()
    );
    // lidarcam keeps every node the SDK's framing keeps, in the same revolutions.
    let ours = lidarcam::rplidar::decode_capture(&bytes);
    assert!(sdk.len() >= 8, "{} revolutions", sdk.len());
    assert_eq!(ours.scans.len(), sdk.len(), "revolutions");
    assert_eq!(ours.stats.skipped_bytes, 0, "{:?}", ours.stats);
    for (k, (got, want)) in ours.scans.iter().zip(&sdk).enumerate() {
        assert_eq!(got.samples.len(), want.len(), "revolution {k}");
        for (s, &(angle, dist, quality)) in got.samples.iter().zip(want) {
            assert_eq!(s.distance_mm, dist as f32 / 4.0);
            assert_eq!(s.quality, quality);
            if dist != 0 {
                assert_eq!(s.angle_deg, angle as f32 / 64.0);
            }
        }
        assert!(
            got.samples
                .windows(2)
                .all(|w| w[1].angle_deg >= w[0].angle_deg),
            "revolution {k} ascends"
        );
    }
    // Switched off, the angle fields of nodes with no return are in sequence.
    let mut exact = EmulatorConfig::new(link_path("no-return-exact"), LidarModel::A1);
    exact.no_returns.angles = NoReturnAngles::Exact;
    let _emu = rplidar_emulator::spawn(exact.clone()).unwrap();
    let bytes = raw_standard_scan(&exact, 0.6);
    let nodes: Vec<(u16, u16, u8)> = sdk_scans(&bytes[7..]).into_iter().flatten().collect();
    assert!(nodes.len() > 500);
    for w in nodes.windows(2) {
        let step = ((w[1].0 as f64 - w[0].0 as f64) / 64.0).rem_euclid(360.0);
        assert!(step < 1.5, "{step} degrees from {:?} to {:?}", w[0], w[1]);
    }
}
