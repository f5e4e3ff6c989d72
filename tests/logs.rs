//! Logs: MCAP written and read back scan by scan, cut and corrupted files, a killed recorder,
//! ROS 1 bags, the CLI, and `sim drive` checked against its own truth.

use std::path::{Path, PathBuf};
use std::time::Duration;

use lidarcam::devices::rplidar_emulator::{self, EmulatorConfig};
use lidarcam::lidar2d::{LaserScan, LidarModel};
use lidarcam::log::convert::{nanos, scan_to_msg};
use lidarcam::log::msgs::{LaserScanMsg, OdometryMsg, RosMessage, TfMessage};
use lidarcam::log::reader::{decode, decode_scan};
use lidarcam::log::rosbag1::BagWriter;
use lidarcam::log::{LogReader, LogWriter};
use lidarcam::rig::default_rig;
use lidarcam::sim::Scene;
use lidarcam::sim::drive::{DRIVE_START, DriveConfig, Trajectory, drive_scene, simulate_drive};
use lidarcam::sim::lidar::{Spin, simulate_revolution};
use nalgebra::{Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::common::{lidarcam, link_path};
use crate::end_to_end::tempdir;

/// Simulated clockwise scans of the room, `n` of them, 0.18 s apart from t = 1.8e9 s.
fn scans(n: usize, seed: u64) -> Vec<LaserScan> {
    let scene = Scene::room();
    let spec = LidarModel::A1.spec();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pose = lidarcam::geometry::Pose3::translation(0.0, 0.0, 0.2);
    (0..n)
        .map(|i| {
            simulate_revolution(
                &scene,
                &spec,
                &spec.typical_noise,
                &|_| pose,
                1.8e9 + 0.18 * i as f64,
                Spin::Clockwise,
                &mut rng,
            )
        })
        .collect()
}

/// Writes `scans` to an MCAP log, one chunk per `per_chunk` scans; returns the file length
/// after each chunk and the messages written by then.
fn write_log(path: &Path, scans: &[LaserScan], per_chunk: usize) -> Vec<(u64, usize)> {
    let mut w = LogWriter::create(path).unwrap();
    w.flush_interval = Duration::from_secs(3600);
    let mut ends = Vec::new();
    for (i, s) in scans.iter().enumerate() {
        w.write(
            "/lidar_low/scan",
            nanos(s.stamp),
            &scan_to_msg(s, "lidar_low"),
        )
        .unwrap();
        if (i + 1) % per_chunk == 0 {
            w.flush().unwrap();
            ends.push((std::fs::metadata(path).unwrap().len(), i + 1));
        }
    }
    w.finish().unwrap();
    ends
}

fn read_scans(path: &Path) -> (Vec<LaserScan>, LogReader) {
    let mut r = LogReader::open(path).unwrap();
    let mut out = Vec::new();
    while let Some(m) = r.next_message() {
        if let Some(s) = decode_scan(&m) {
            out.push(s.unwrap());
        }
    }
    (out, r)
}

#[test]
fn mcap_round_trip_scan_by_scan() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("log-roundtrip");
    let path = dir.join("scans.mcap");
    let original = scans(30, 1);
    write_log(&path, &original, 7);
    let (back, reader) = read_scans(&path);
    assert!(reader.damage().is_empty(), "{:?}", reader.damage());
    assert_eq!(back.len(), original.len());
    for (a, b) in original.iter().zip(&back) {
        assert_eq!(a.ranges, b.ranges);
        assert_eq!(a.intensities, b.intensities);
        assert!((a.stamp - b.stamp).abs() < 1e-6);
        assert!((a.angle_min - b.angle_min).abs() < 1e-6);
        assert!((a.angle_increment - b.angle_increment).abs() < 1e-9);
        assert!((a.time_increment - b.time_increment).abs() < 1e-9);
    }
    // The file follows the ROS 2 MCAP conventions (profile, schema encoding, channel QoS).
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a finished log has a summary");
    let channel = summary.channels.values().next().unwrap();
    assert_eq!(channel.message_encoding, "cdr");
    assert!(channel.metadata.contains_key("offered_qos_profiles"));
    let schema = channel.schema.as_ref().unwrap();
    assert_eq!(schema.name, "sensor_msgs/msg/LaserScan");
    assert_eq!(schema.encoding, "ros2msg");
    assert!(
        std::str::from_utf8(&schema.data)
            .unwrap()
            .contains("MSG: std_msgs/Header")
    );
    let header = mcap::read::LinearReader::new(&bytes)
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    assert!(matches!(header, mcap::records::Record::Header(h) if h.profile == "ros2"));
}

#[test]
fn a_log_cut_at_any_byte_keeps_every_complete_chunk() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("log-cut");
    let path = dir.join("full.mcap");
    let original = scans(40, 2);
    let ends = write_log(&path, &original, 4);
    let bytes = std::fs::read(&path).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let cut_path = dir.join("cut.mcap");
    for _ in 0..40 {
        let cut = rand::Rng::random_range(&mut rng, 8..bytes.len());
        std::fs::write(&cut_path, &bytes[..cut]).unwrap();
        let (back, reader) = read_scans(&cut_path);
        let complete = ends
            .iter()
            .filter(|(end, _)| *end as usize <= cut)
            .map(|e| e.1)
            .max()
            .unwrap_or(0);
        assert!(
            back.len() >= complete,
            "cut at {cut}: {} scans, {complete} in complete chunks",
            back.len()
        );
        for (a, b) in original.iter().zip(&back) {
            assert_eq!(a.ranges, b.ranges, "cut at {cut}");
        }
        if cut < ends.last().unwrap().0 as usize {
            assert!(
                !reader.damage().is_empty(),
                "a cut inside the data is reported"
            );
        }
    }
}

#[test]
fn damage_in_the_middle_is_skipped_and_reading_resumes() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("log-corrupt");
    let path = dir.join("full.mcap");
    let original = scans(40, 3);
    let ends = write_log(&path, &original, 4);
    let mut bytes = std::fs::read(&path).unwrap();
    // Scribble over the middle of the 5th chunk.
    let (start, end) = (ends[3].0 as usize, ends[4].0 as usize);
    let mid = (start + end) / 2;
    for b in &mut bytes[mid..mid + 40] {
        *b ^= 0xA5;
    }
    let bad = dir.join("bad.mcap");
    std::fs::write(&bad, &bytes).unwrap();
    let (back, reader) = read_scans(&bad);
    let damage = reader.damage();
    assert_eq!(damage.len(), 1, "{damage:?}");
    assert!(
        damage[0].offset as usize >= start && (damage[0].offset as usize) < end,
        "{damage:?}"
    );
    // Every scan but the damaged chunk's 4, in order.
    assert_eq!(back.len(), original.len() - 4);
    let expected: Vec<&LaserScan> = original
        .iter()
        .enumerate()
        .filter(|(i, _)| !(16..20).contains(i))
        .map(|x| x.1)
        .collect();
    for (a, b) in expected.iter().zip(&back) {
        assert_eq!(a.ranges, b.ranges);
    }
    // The CLI says where the damage is.
    let (ok, out, err) = lidarcam(&["log", "info", bad.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["topics"][0]["count"], 36);
    assert_eq!(v["damage"][0]["offset"], damage[0].offset);
}

#[test]
fn random_bytes_and_wrong_files_give_clear_errors() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("log-bad");
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"not a log at all").unwrap();
    let (ok, _, err) = lidarcam(&["log", "info", junk.to_str().unwrap()]);
    assert!(!ok);
    assert!(err.contains("not an MCAP file, ROS 1 bag"), "{err}");
    // An MCAP magic followed by random bytes: no panic, damage reported.
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut bytes = mcap::MAGIC.to_vec();
    bytes.extend((0..20_000).map(|_| rand::Rng::random::<u8>(&mut rng)));
    std::fs::write(&junk, &bytes).unwrap();
    let (ok, out, err) = lidarcam(&["log", "info", junk.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["messages"], 0);
    assert!(!v["damage"].as_array().unwrap().is_empty());
}

#[test]
fn ros1_bags_read_like_mcap_logs() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("log-bag");
    let path = dir.join("scans.bag");
    let original = scans(12, 4);
    let mut bag = BagWriter::create(&path).unwrap();
    for s in &original {
        bag.write_message(
            "/lidar_low/scan",
            nanos(s.stamp),
            &scan_to_msg(s, "lidar_low"),
        )
        .unwrap();
    }
    let (tf, _) = lidarcam::log::convert::rig_static_transforms(&default_rig(), 1.8e9);
    bag.write_message("/tf_static", nanos(1.8e9), &tf).unwrap();
    bag.finish().unwrap();
    let (back, reader) = read_scans(&path);
    assert_eq!(reader.format(), "ros1bag");
    assert_eq!(back.len(), original.len());
    for (a, b) in original.iter().zip(&back) {
        assert_eq!(a.ranges, b.ranges);
    }
    let (ok, out, err) = lidarcam(&["log", "info", path.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let topics = v["topics"].as_array().unwrap();
    let scan_topic = topics
        .iter()
        .find(|t| t["name"] == "/lidar_low/scan")
        .unwrap();
    assert_eq!(scan_topic["type"], LaserScanMsg::ROS2_TYPE);
    assert_eq!(scan_topic["count"], 12);
    assert!(
        topics
            .iter()
            .any(|t| t["name"] == "/tf_static" && t["type"] == TfMessage::ROS2_TYPE)
    );
    // The earliest message is the /tf_static at 1.8e9 s, the latest the last scan.
    assert!((v["start"].as_f64().unwrap() - 1.8e9).abs() < 1e-3);
    assert!((v["end"].as_f64().unwrap() - original.last().unwrap().stamp).abs() < 1e-3);
    // Export the bag's scans as CSV: one row per ray.
    let csv = dir.join("scans.csv");
    let (ok, _, err) = lidarcam(&[
        "log",
        "export-scans",
        path.to_str().unwrap(),
        "--topic",
        "/lidar_low/scan",
        "--csv",
        csv.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let rows = text.lines().count() - 1;
    assert_eq!(rows, original.iter().map(|s| s.ranges.len()).sum::<usize>());
    assert!(text.starts_with("scan,stamp,ray,angle_rad,range_m,intensity,ray_time"));
}

fn emulators(name: &str) -> (Vec<rplidar_emulator::EmulatorHandle>, Vec<PathBuf>) {
    let mut handles = Vec::new();
    let mut links = Vec::new();
    for (i, lidar) in default_rig().lidars.iter().enumerate() {
        let mut c =
            EmulatorConfig::new(link_path(&format!("{name}-{}", lidar.name)), LidarModel::A1);
        c.serial = [0x10 + i as u8; 16];
        c.seed = i as u64 + 1;
        c.world_from_lidar = lidar.base_from_lidar.to_pose().unwrap();
        links.push(c.link.clone());
        handles.push(rplidar_emulator::spawn(c).unwrap());
    }
    (handles, links)
}

fn record_args(rig: &Path, out: &Path, links: &[PathBuf]) -> Vec<String> {
    let mut args = vec![
        "record".to_string(),
        "--rig".into(),
        rig.display().to_string(),
        "--out".into(),
        out.display().to_string(),
    ];
    for (lidar, link) in default_rig().lidars.iter().zip(links) {
        args.push("--lidar".into());
        args.push(format!("{}={}", lidar.name, link.display()));
    }
    args
}

#[test]
fn record_two_emulated_lidars_and_read_back_scan_by_scan() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("log-record");
    let (_emus, links) = emulators("record");
    let out = dir.join("rec.mcap");
    let captures = dir.join("captures");
    let rig = Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/kobuki-two-rplidar.toml");
    let mut args = record_args(&rig, &out, &links);
    args.extend(
        [
            "--duration",
            "2.5",
            "--json",
            "--capture-dir",
            captures.to_str().unwrap(),
        ]
        .map(String::from),
    );
    let args: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
    let (ok, stdout, err) = lidarcam(&args);
    assert!(ok, "{err}");
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let (ok, info, err) = lidarcam(&["log", "info", out.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let info: serde_json::Value = serde_json::from_str(&info).unwrap();
    for l in report["lidars"].as_array().unwrap() {
        let recorded = l["scans_recorded"].as_u64().unwrap();
        assert!(recorded >= 10, "{l}");
        let t = info["topics"]
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["name"] == l["topic"])
            .unwrap();
        assert_eq!(
            t["count"].as_u64().unwrap(),
            recorded,
            "every scan recorded is in the log"
        );
        assert_eq!(t["type"], "sensor_msgs/msg/LaserScan");
    }
    assert!(report["cpu_share"].as_f64().is_some());
    // Scan by scan: the log holds exactly the revolutions in the raw bytes the recorder read
    // (decoded offline from its captures), and each sees the room from its LiDAR's mounting.
    let scene = Scene::room();
    for lidar in default_rig().lidars {
        let raw = std::fs::read(captures.join(format!("{}.bin", lidar.name))).unwrap();
        let offline = lidarcam::rplidar::decode_capture(&raw);
        let mut r = LogReader::open(&out).unwrap();
        let pose = lidar.base_from_lidar.to_pose().unwrap();
        let mut k = 0;
        while let Some(m) = r.next_message() {
            if m.topic != format!("/{}/scan", lidar.name) {
                continue;
            }
            let scan = decode_scan(&m).unwrap().unwrap();
            let samples = &offline.scans[k].samples;
            assert_eq!(scan.ranges.len(), samples.len(), "{} scan {k}", lidar.name);
            for (j, s) in samples.iter().rev().enumerate() {
                let mm = if scan.ranges[j].is_finite() {
                    scan.ranges[j] * 1000.0
                } else {
                    0.0
                };
                assert!(
                    (mm - s.distance_mm).abs() < 0.01,
                    "{} scan {k} ray {j}",
                    lidar.name
                );
            }
            let (close, _) = agreement(&scene, &scan, &|_| pose);
            assert!(close > 0.9, "{close}");
            k += 1;
        }
        assert!(
            k >= 10 && offline.scans.len() >= k,
            "{k} logged, {} captured",
            offline.scans.len()
        );
    }
}

#[test]
fn a_killed_recorder_leaves_a_readable_log() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("log-kill");
    let (_emus, links) = emulators("kill");
    let out = dir.join("killed.mcap");
    let rig = Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/kobuki-two-rplidar.toml");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_lidarcam"))
        .args(record_args(&rig, &out, &links))
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(3500));
    child.kill().unwrap(); // SIGKILL: no chance to finish the file
    child.wait().unwrap();
    let (back, reader) = read_scans(&out);
    // About 3 s of two LiDARs at 5.5 Hz, less the last unfinished chunk (at most 1 s).
    assert!(back.len() >= 15, "{} scans survived", back.len());
    assert!(reader.damage().len() <= 1, "{:?}", reader.damage());
}

/// Share of valid rays within 5 cm of the noiseless range when ray `i` is cast from
/// `world_from_lidar_at(stamp + i * time_increment)`.
fn agreement(
    scene: &Scene,
    scan: &LaserScan,
    world_from_lidar_at: &dyn Fn(f64) -> lidarcam::geometry::Pose3,
) -> (f64, usize) {
    let (mut close, mut total) = (0usize, 0usize);
    for i in 0..scan.ranges.len() {
        if !scan.is_valid(i) {
            continue;
        }
        let pose = world_from_lidar_at(scan.stamp + scan.time_increment * i as f64);
        let a = scan.angle(i);
        let origin: Point3<f64> = pose.translation.vector.into();
        let dir = pose.rotation * Vector3::new(a.cos(), a.sin(), 0.0);
        if let Some(hit) = scene.cast(&origin, &dir) {
            total += 1;
            if (scan.ranges[i] as f64 - hit.distance).abs() < 0.05 {
                close += 1;
            }
        }
    }
    (close as f64 / total.max(1) as f64, total)
}

#[test]
fn sim_drive_logs_agree_with_their_truth() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("sim-drive");
    let out = dir.join("drive.mcap");
    let rig = default_rig();
    let mut cfg = DriveConfig::new(4.0, 3);
    cfg.camera_fps = 2.0;
    let report = simulate_drive(&rig, &cfg, &out).unwrap();
    assert!(report.objects.len() >= 3);
    let trajectory = Trajectory::new(cfg.seconds + 1.0, cfg.speed_mps, DRIVE_START);
    let (scene, objects) = drive_scene(cfg.seed, &trajectory, cfg.seconds);
    assert_eq!(objects, report.objects);
    let mut r = LogReader::open(&out).unwrap();
    let (mut scans, mut images, mut odom, mut truth_json) = (0, 0, Vec::new(), None);
    while let Some(m) = r.next_message() {
        if let Some(scan) = decode_scan(&m) {
            let scan = scan.unwrap();
            assert!(
                scan.time_increment < 0.0,
                "clockwise, as the driver writes them"
            );
            let lidar = rig
                .lidars
                .iter()
                .find(|l| m.topic == format!("/{}/scan", l.name))
                .unwrap();
            let base_from_lidar = lidar.base_from_lidar.to_pose().unwrap();
            // Each ray from the true pose at its own time: motion is in the rays.
            let (close, n) = agreement(&scene, &scan, &|t| {
                trajectory.world_from_base(t - cfg.start_time_s) * base_from_lidar
            });
            assert!(n > 100 && close > 0.9, "{} : {close:.3} of {n}", m.topic);
            scans += 1;
        } else if m.topic == "/odom" {
            odom.push(decode::<OdometryMsg>(&m).unwrap());
        } else if m.topic == "/camera/image_raw/compressed" {
            images += 1;
        } else if m.topic == "/sim/truth" {
            truth_json = Some(serde_json::from_slice::<serde_json::Value>(&m.data).unwrap());
        }
    }
    assert_eq!(
        scans,
        report.scans.iter().map(|s| s.1).sum::<u64>() as usize
    );
    assert_eq!(images, report.images as usize);
    assert_eq!(odom.len(), 201);
    // Odometry drifts a little from the truth, not a lot.
    let last = odom.last().unwrap();
    let (x, y, _) = trajectory.at(cfg.seconds);
    let p = last.pose.pose.position;
    let drift = ((p[0] - x).powi(2) + (p[1] - y).powi(2)).sqrt();
    assert!(
        drift < 0.05 * cfg.seconds * cfg.speed_mps + 0.01,
        "drift {drift}"
    );
    let truth = truth_json.expect("truth in the log");
    assert_eq!(truth["objects"].as_array().unwrap().len(), objects.len());
}

/// Saves `rig` in `dir`, records `seconds` from it with `--json`, and returns the report.
fn record_rig(
    rig: &lidarcam::rig::Rig,
    dir: &Path,
    name: &str,
    seconds: &str,
) -> (serde_json::Value, PathBuf) {
    let rig_path = dir.join(format!("{name}.toml"));
    rig.save(&rig_path, "# test rig").unwrap();
    let out = dir.join(format!("{name}.mcap"));
    let (ok, stdout, err) = lidarcam(&[
        "record",
        "--rig",
        rig_path.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--duration",
        seconds,
        "--json",
    ]);
    assert!(ok, "{err}");
    (serde_json::from_str(&stdout).unwrap(), out)
}

#[test]
fn identical_lidars_are_told_apart_by_serial_number() {
    let _exclusive = crate::common::cpu_exclusive();
    // Two A1s whose ports came up swapped: the rig's serials put each back in its place.
    let dir = tempdir("log-serial");
    let mut rig = default_rig();
    let (_emus, links) = emulators("serial");
    // lidar_low's rig entry points at lidar_high's device and the other way round.
    let serials = ["10".repeat(16), "11".repeat(16)];
    for (i, lidar) in rig.lidars.iter_mut().enumerate() {
        lidar.port = Some(links[1 - i].display().to_string());
        lidar.serial = Some(serials[i].clone());
    }
    let (report, out) = record_rig(&rig, &dir, "swapped", "1.5");
    for (i, l) in report["lidars"].as_array().unwrap().iter().enumerate() {
        assert_eq!(l["serial"], serials[i].as_str());
        assert_eq!(l["port"], links[i].display().to_string(), "{l}");
    }
    // And the scans on each topic see the room from that LiDAR's mounting.
    let scene = Scene::room();
    let mut r = LogReader::open(&out).unwrap();
    let mut seen = 0;
    while let Some(m) = r.next_message() {
        let Some(Ok(scan)) = decode_scan(&m) else {
            continue;
        };
        let lidar = rig
            .lidars
            .iter()
            .find(|l| m.topic == format!("/{}/scan", l.name))
            .unwrap();
        let pose = lidar.base_from_lidar.to_pose().unwrap();
        let (close, _) = agreement(&scene, &scan, &|_| pose);
        assert!(close > 0.9, "{}: {close}", m.topic);
        seen += 1;
    }
    assert!(seen >= 10);
}

#[test]
fn record_takes_the_camera_from_an_image_folder() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("log-camera");
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let mut files = Vec::new();
    for i in 0..3u8 {
        let img = image::RgbImage::from_pixel(8, 6, image::Rgb([i * 40, 100, 200]));
        let p = frames.join(format!("{i:04}.png"));
        img.save(&p).unwrap();
        files.push(std::fs::read(&p).unwrap());
    }
    let (_emus, links) = emulators("camera");
    let mut rig = default_rig();
    for (lidar, link) in rig.lidars.iter_mut().zip(&links) {
        lidar.port = Some(link.display().to_string());
    }
    rig.cameras[0].source = Some(frames.display().to_string());
    rig.cameras[0].fps = Some(20.0);
    let (report, out) = record_rig(&rig, &dir, "camera", "1");
    assert_eq!(report["images_recorded"], 3);
    let mut r = LogReader::open(&out).unwrap();
    let mut images = Vec::new();
    while let Some(m) = r.next_message() {
        if m.topic == "/camera/image_raw/compressed" {
            let msg: lidarcam::log::msgs::CompressedImageMsg = decode(&m).unwrap();
            assert_eq!(msg.format, "png");
            assert_eq!(msg.header.frame_id, "camera_optical_frame");
            images.push(msg.data);
        }
    }
    assert_eq!(images, files, "the files' bytes, in name order");
}

#[test]
fn record_refuses_unknown_lidars_and_dead_ports() {
    let _exclusive = crate::common::cpu_exclusive();
    let rig = Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/kobuki-two-rplidar.toml");
    let out = tempdir("log-record-bad").join("x.mcap");
    let (rig, out_arg) = (rig.to_str().unwrap(), out.to_str().unwrap());
    let base = [
        "record",
        "--rig",
        rig,
        "--out",
        out_arg,
        "--duration",
        "1",
        "--lidar",
    ];
    let run = |lidar: &str| lidarcam(&[&base[..], &[lidar]].concat());
    let (ok, _, err) = run("lidar_middle=/dev/null");
    assert!(!ok);
    assert!(err.contains("no LiDAR named `lidar_middle`"), "{err}");
    let (ok, _, err) = run("lidar_low=/nonexistent/ttyUSB7");
    assert!(!ok);
    assert!(
        err.contains("lidar_low") && err.contains("/nonexistent/ttyUSB7"),
        "{err}"
    );
    assert!(
        !out.exists(),
        "nothing written when a LiDAR cannot be opened"
    );
}

#[test]
fn a_lidar_that_stays_away_does_not_hold_up_the_end_of_a_recording() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("log-away");
    let (_emus, mut links) = emulators("away");
    // lidar_high's device hangs up after 0.5 s and stays away for 30 s.
    let mut c = EmulatorConfig::new(link_path("away-gone"), LidarModel::A1);
    c.faults.hangup_every_s = Some(0.5);
    c.faults.down_for_s = 30.0;
    links[1] = c.link.clone();
    let _gone = rplidar_emulator::spawn(c).unwrap();
    let mut rig = default_rig();
    for (lidar, link) in rig.lidars.iter_mut().zip(&links) {
        lidar.port = Some(link.display().to_string());
    }
    let start = std::time::Instant::now();
    let (report, _) = record_rig(&rig, &dir, "away", "2");
    assert!(
        start.elapsed() < Duration::from_secs(6),
        "{:?}",
        start.elapsed()
    );
    // The other LiDAR recorded throughout.
    assert!(
        report["lidars"][0]["scans_recorded"].as_u64().unwrap() >= 8,
        "{report}"
    );
    assert!(
        report["lidars"][1]["scans_recorded"].as_u64().unwrap() <= 5,
        "{report}"
    );
}

/// An MCAP chunk record with the given header fields and payload.
fn chunk_record(uncompressed_size: u64, compression: &str, payload: &[u8]) -> Vec<u8> {
    let mut body = Vec::new();
    body.extend(0u64.to_le_bytes()); // message start time
    body.extend(0u64.to_le_bytes()); // message end time
    body.extend(uncompressed_size.to_le_bytes());
    body.extend(0u32.to_le_bytes()); // no CRC
    body.extend((compression.len() as u32).to_le_bytes());
    body.extend(compression.as_bytes());
    body.extend((payload.len() as u64).to_le_bytes());
    body.extend(payload);
    let mut rec = vec![0x06];
    rec.extend((body.len() as u64).to_le_bytes());
    rec.extend(body);
    rec
}

#[test]
fn chunks_that_lie_about_their_size_or_nest_are_damage_not_crashes() {
    let _exclusive = crate::common::cpu_exclusive();
    // Found by fuzzing: a chunk header claiming exabytes made the reader allocate them.
    let dir = tempdir("log-liars");
    let good = dir.join("good.mcap");
    let original = scans(6, 7);
    write_log(&good, &original, 3);
    let bytes = std::fs::read(&good).unwrap();
    for (bad_chunk, damaged) in [
        (
            chunk_record(
                7_161_677_110_969_594_951,
                "zstd",
                &[0x28, 0xB5, 0x2F, 0xFD, 0, 0],
            ),
            1,
        ),
        (chunk_record(40, "", &chunk_record(10, "", &[0; 10])), 1), // a chunk in a chunk
        (chunk_record(1000, "lz4", &[1, 2, 3, 4]), 1),
        // Found by fuzzing: a truncated attachment record made `mcap`'s parser panic. Logs
        // need no attachments: it is skipped whole.
        (
            [vec![0x09], 12u64.to_le_bytes().to_vec(), vec![0u8; 12]].concat(),
            0,
        ),
    ] {
        // The bad chunk goes right after the header record; the good chunks follow.
        let header_len = 8 + 9 + u64::from_le_bytes(bytes[9..17].try_into().unwrap()) as usize;
        let mut spliced = bytes[..header_len].to_vec();
        spliced.extend(&bad_chunk);
        spliced.extend(&bytes[header_len..]);
        let path = dir.join("spliced.mcap");
        std::fs::write(&path, &spliced).unwrap();
        let (back, reader) = read_scans(&path);
        assert_eq!(back.len(), original.len(), "every good chunk still read");
        // Splicing bytes in moves the summary section away from where the footer says it
        // starts, so its CRC no longer holds: the reader rightly says so, as its own kind
        // of damage that costs no message (the chunks hold every schema and channel).
        let damage = reader.damage().to_vec();
        let (summary, chunks): (Vec<_>, Vec<_>) = damage.iter().partition(|d| d.kind == "summary");
        assert_eq!(chunks.len(), damaged, "{:?}", reader.damage());
        assert!(
            summary.iter().all(|d| d.messages_lost == Some(0)),
            "{summary:?}"
        );
        if damaged > 0 {
            assert_eq!(chunks[0].offset as usize, header_len);
        }
    }
}
