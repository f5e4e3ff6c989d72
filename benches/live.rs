//! The live pipeline held for a long run: two emulated A1s, the emulated base at 50 Hz and a
//! 30 FPS camera (a folder of rendered frames, looped), recorded to MCAP. Reports CPU share
//! per stage, resident memory over time, and whether any message was dropped (a gap in the
//! base's 20 ms frames, in a LiDAR's revolutions, or a camera frame short of 30 a second),
//! read back from the log.
//!
//! `cargo bench --bench live` runs an hour; `-- --seconds N` another length. Without
//! `--bench` (a smoke run under `cargo test`): 10 s. Frames and the JSON report go to
//! `target/live-bench/`; the log is deleted once checked.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use lidarcam::devices::now_s;
use lidarcam::live::emulate::{EmulateOptions, EmulatedWorld};
use lidarcam::live::{CameraSource, RunConfig, run};
use lidarcam::log::reader::LogReader;
use lidarcam::rig::Rig;
use lidarcam::sim::camera::{RenderOptions, render};
use lidarcam::sim::drive::{DRIVE_START, Trajectory, drive_scene};
use rand::SeedableRng;

const CAMERA_FPS: f64 = 30.0;

struct TopicStamps {
    count: u64,
    in_window: u64,
    last: f64,
    max_gap: f64,
}

fn bench_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("target/live-bench")
}

/// 30 frames of the drive's world along its path, rendered once and cached.
fn frames(rig: &Rig) -> PathBuf {
    let dir = bench_dir().join("frames");
    if dir.join("frame-029.png").exists() {
        return dir;
    }
    std::fs::create_dir_all(&dir).unwrap();
    let trajectory = Trajectory::new(12.0, 0.25, DRIVE_START);
    let (scene, _) = drive_scene(1, &trajectory, 10.0);
    let cam = &rig.cameras[0];
    let model = cam.model().expect("the rig's camera has intrinsics");
    // Noiseless frames compress as a real camera's MJPEG does (tens of KiB); the simulator's
    // sensor noise makes PNGs of 400 KiB, which would fill a disk in an hour.
    let options = RenderOptions {
        samples_per_side: 1,
        noise_sigma: 0.0,
        ..RenderOptions::default()
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    for k in 0..30 {
        let pose = trajectory.world_from_base(k as f64 / 3.0) * cam.base_from_camera();
        let image = render(&scene, &model, &pose, &options, &mut rng);
        image.save(dir.join(format!("frame-{k:03}.png"))).unwrap();
    }
    dir
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let full = args.iter().any(|a| a == "--bench");
    let seconds = args
        .iter()
        .position(|a| a == "--seconds")
        .and_then(|i| args.get(i + 1)?.parse::<f64>().ok())
        .unwrap_or(if full { 3600.0 } else { 10.0 });
    let rig_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/kobuki-two-rplidar.toml");
    let rig = Rig::load(&rig_path).unwrap();
    let frames_dir = frames(&rig);
    let files = lidarcam::live::camera::folder_images(&frames_dir).unwrap();
    let frame_bytes: u64 = files
        .iter()
        .map(|f| std::fs::metadata(f).map(|m| m.len()).unwrap_or(0))
        .sum::<u64>()
        / files.len() as u64;

    // The robot stands in the first 20 s of the drive's world (objects along a longer path
    // would only slow the LiDAR emulators' ray casting, not the pipeline).
    let world = EmulatedWorld::start(&rig, &EmulateOptions::new(1, 20.0)).unwrap();
    let log = bench_dir().join("soak.mcap");
    let mut config = RunConfig::new(&rig_path);
    config.record = Some(log.clone());
    config.cameras = vec![Some(CameraSource::Folder {
        dir: frames_dir.clone(),
        files,
        fps: CAMERA_FPS,
        looped: true,
        latency_s: 0.0,
    })];
    config.odom_start = DRIVE_START;
    eprintln!(
        "live bench: {seconds} s, two A1s, the base at 50 Hz, a {CAMERA_FPS} FPS camera ({} KiB frames)",
        frame_bytes / 1024
    );
    // Dropped messages are counted over a window inside the run: what the emulators sent
    // between two snapshots of their counters against what the log holds stamped between the
    // same two host times. Totals would blame the pipeline for what the devices send while
    // it connects and after it stops reading (on a loaded machine the stop took 0.7 s, 35
    // base frames, which a total counts as lost).
    let stop = Arc::new(AtomicBool::new(false));
    let warmup = (seconds / 5.0).min(2.0);
    let (report, window) = std::thread::scope(|scope| {
        let watcher = scope.spawn(|| {
            std::thread::sleep(Duration::from_secs_f64(warmup));
            let first = (now_s(), world.stats());
            std::thread::sleep(Duration::from_secs_f64(seconds - warmup));
            let last = (now_s(), world.stats());
            stop.store(true, Ordering::SeqCst);
            (first, last)
        });
        let report = run(&world.rig, config, stop.clone());
        stop.store(true, Ordering::SeqCst);
        (report.unwrap(), watcher.join().unwrap())
    });
    let emulated = world.stop();
    let ((t0, at0), (t1, at1)) = window;

    // Read the log back: per topic, the count, the count inside the window and the largest
    // gap between stamps.
    let mut stamps: BTreeMap<String, TopicStamps> = BTreeMap::new();
    for m in LogReader::open(&log).unwrap() {
        let t = m.log_time_ns as f64 * 1e-9;
        let e = stamps.entry(m.topic).or_insert(TopicStamps {
            count: 0,
            in_window: 0,
            last: t,
            max_gap: 0.0,
        });
        e.max_gap = e.max_gap.max(t - e.last);
        e.last = t;
        e.count += 1;
        e.in_window += (t0..t1).contains(&t) as u64;
    }
    let log_bytes = std::fs::metadata(&log).map(|m| m.len()).unwrap_or(0);
    let _ = std::fs::remove_file(&log);
    let gap = |t: &str| stamps.get(t).map_or(f64::INFINITY, |s| s.max_gap);
    let count = |t: &str| stamps.get(t).map_or(0, |s| s.count);
    let in_window = |t: &str| stamps.get(t).map_or(0, |s| s.in_window);
    // Dropped: a message a device sent in the window that the log lacks. Slack at each end
    // of the window for what was on the wire at a snapshot (5 base frames, 0.1 s; one
    // revolution) and for a camera frame's timing. Gaps between stamps are printed too: an
    // emulator starved of CPU skips frames on its own 20 ms grid (a gap, but nothing the
    // pipeline lost, and not counted as sent).
    let base_sent = at1.base.frames_sent - at0.base.frames_sent;
    let dropped_odom = in_window("/odom") + 5 < base_sent;
    let lidar_sent = |i: usize| at1.lidars[i].1.revolutions - at0.lidars[i].1.revolutions;
    let dropped_scans = in_window("/lidar_low/scan") + 2 < lidar_sent(0)
        || in_window("/lidar_high/scan") + 2 < lidar_sent(1);
    let images_expected = ((t1 - t0) * CAMERA_FPS).floor() as u64;
    let dropped_images = in_window("/camera/image_raw/compressed") + 2 < images_expected;
    // And the writer lost nothing a driver handed it.
    let device = |name: &str| report.devices.iter().find(|d| d.name == name);
    let recorded = |name: &str| device(name).map_or(0, |d| d.messages);
    let in_log = |t: &str, name: &str| count(t) == recorded(name);
    let log_complete = in_log("/odom", "base")
        && in_log("/lidar_low/scan", "lidar_low")
        && in_log("/lidar_high/scan", "lidar_high");
    let dropped = dropped_odom || dropped_scans || dropped_images || !log_complete;

    println!("| stage | CPU (% of a core) |");
    println!("|---|---|");
    let share = |cpu: f64| 100.0 * cpu / report.seconds;
    for d in &report.devices {
        println!(
            "| {} ({}) driver thread | {:.2} |",
            d.name,
            d.kind,
            share(d.cpu_seconds)
        );
    }
    println!(
        "| writer (CDR, MCAP, zstd, disk) | {:.2} |",
        share(report.writer_cpu_seconds)
    );
    let stages: f64 =
        report.devices.iter().map(|d| d.cpu_seconds).sum::<f64>() + report.writer_cpu_seconds;
    println!(
        "| emulators and the rest of the process | {:.2} |",
        share(report.cpu_seconds - stages)
    );
    println!("| whole process | {:.2} |", share(report.cpu_seconds));
    println!();
    println!(
        "{:.0} s: {} messages, log {:.1} MiB; in the {:.1} s window: {} of {} revolutions + {} of {}, {} of {} base frames, {} images of {} expected; largest gaps: odometry {:.1} ms, scans {:.0} / {:.0} ms, images {:.1} ms; dropped: {}",
        report.seconds,
        report.messages,
        log_bytes as f64 / (1024.0 * 1024.0),
        t1 - t0,
        in_window("/lidar_low/scan"),
        lidar_sent(0),
        in_window("/lidar_high/scan"),
        lidar_sent(1),
        in_window("/odom"),
        base_sent,
        in_window("/camera/image_raw/compressed"),
        images_expected,
        1e3 * gap("/odom"),
        1e3 * gap("/lidar_low/scan"),
        1e3 * gap("/lidar_high/scan"),
        1e3 * gap("/camera/image_raw/compressed"),
        if dropped { "YES" } else { "none" }
    );
    println!(
        "memory: {:.1} MiB at the start, {:.1} at the end, peak {:.1}; deepest queue {} messages",
        report.rss_mib_start, report.rss_mib_end, report.rss_mib_max, report.max_queue
    );
    let json = serde_json::json!({
        "seconds": report.seconds,
        "report": report,
        "emulated": emulated,
        "topics": stamps.iter().map(|(t, s)| (t.clone(), serde_json::json!({"count": s.count, "in_window": s.in_window, "max_gap_s": s.max_gap}))).collect::<serde_json::Map<_, _>>(),
        "window_s": [t0, t1],
        "dropped": dropped,
        "log_bytes": log_bytes,
    });
    let out = bench_dir().join(if full { "soak.json" } else { "soak-quick.json" });
    std::fs::write(&out, serde_json::to_string_pretty(&json).unwrap()).unwrap();
    eprintln!("report: {}", out.display());
    if !full {
        assert!(!dropped, "messages dropped in the smoke run");
    }
}
