//! Recording a rig's LiDARs (and its camera, from an image folder) into an MCAP log.
//!
//! One thread per LiDAR pulls revolutions from its driver (which reconnects by itself); one
//! writer thread (the caller's) writes them as they come, closing a chunk every second, so a
//! killed recorder loses at most the last second. The report carries what the recorder cost:
//! CPU time and peak memory of the whole process.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::devices::{DriverStats, Rplidar, RplidarConfig, now_s};
use crate::lidar2d::{LaserScan, LidarModel};
use crate::live::camera::folder_images;
use crate::log::convert::{nanos, rig_static_transforms, scan_to_msg};
use crate::log::mcap_log::{LogError, LogWriter};
use crate::log::msgs::{CompressedImageMsg, Header, Time};
use crate::rig::Rig;

/// Default serial speed of each model (reference section 1.1).
pub fn default_baud(model: LidarModel) -> u32 {
    match model {
        LidarModel::A1 | LidarModel::A2 => 115_200,
        LidarModel::A3 | LidarModel::S1 => 256_000,
    }
}

/// What to record.
#[derive(Debug, Clone, Default)]
pub struct RecordConfig {
    pub out: PathBuf,
    /// Stop after this long (default: until `stop` is set).
    pub duration: Option<Duration>,
    /// `(lidar name, port)` overriding the rig's ports.
    pub ports: Vec<(String, String)>,
    /// Scan mode for every LiDAR (id or name); default: the driver's choice.
    pub mode: Option<String>,
    /// Also save each LiDAR's raw bytes (both directions, in order) as `DIR/<lidar>.bin`, for
    /// `lidar decode`.
    pub capture_dir: Option<PathBuf>,
}

/// How one LiDAR did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LidarReport {
    pub name: String,
    pub port: String,
    pub topic: String,
    pub serial: String,
    pub model: String,
    pub mode: String,
    pub scans_recorded: u64,
    pub driver: DriverStats,
    /// Why the LiDAR stopped early, if it did.
    pub error: Option<String>,
}

/// What a recording did and cost.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RecordReport {
    pub out: PathBuf,
    pub seconds: f64,
    pub lidars: Vec<LidarReport>,
    pub images_recorded: u64,
    pub messages: u64,
    pub bytes: u64,
    /// User plus system CPU time of the process while recording.
    pub cpu_seconds: f64,
    /// `cpu_seconds / seconds`: the share of one core the recorder used.
    pub cpu_share: f64,
    /// Peak resident memory of the process, MiB.
    pub max_rss_mib: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("the rig has no LiDAR named `{0}` (for --lidar)")]
    UnknownLidar(String),
    #[error("LiDAR `{0}` has no port: set `port` in the rig or pass --lidar {0}=PORT")]
    NoPort(String),
    #[error("LiDAR `{name}`: {message}")]
    Device { name: String, message: String },
    #[error("camera `{name}`: {message}")]
    Camera { name: String, message: String },
    #[error(transparent)]
    Log(#[from] LogError),
}

/// CPU seconds (user + system) and peak RSS (MiB) of this process.
pub fn process_usage() -> (f64, f64) {
    // SAFETY: getrusage writes into the struct we pass and reads nothing else.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) };
    if rc != 0 {
        return (0.0, 0.0);
    }
    let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    (
        secs(usage.ru_utime) + secs(usage.ru_stime),
        usage.ru_maxrss as f64 / 1024.0,
    )
}

enum Item {
    Scan(usize, LaserScan),
    Image(usize, f64, CompressedImageMsg),
}

/// One LiDAR's thread: connect, scan, send revolutions until `stop`.
fn lidar_thread(
    index: usize,
    mut lidar: Rplidar,
    mode: crate::rplidar::ScanMode,
    tx: SyncSender<Item>,
    stop: Arc<AtomicBool>,
    stats: Arc<Mutex<(DriverStats, Option<String>)>>,
) {
    lidar.set_interrupt(stop.clone());
    let result = (|| -> Result<(), String> {
        lidar.start_scan(&mode).map_err(|e| e.to_string())?;
        while !stop.load(Ordering::SeqCst) {
            let scan = match lidar.next_scan() {
                Ok(s) => s,
                Err(crate::devices::DriverError::Interrupted { .. }) => break,
                Err(e) => return Err(e.to_string()),
            };
            if tx.send(Item::Scan(index, scan)).is_err() {
                break;
            }
            if let Ok(mut s) = stats.lock() {
                s.0 = lidar.stats();
            }
        }
        Ok(())
    })();
    let _ = lidar.stop();
    if let Ok(mut s) = stats.lock() {
        s.0 = lidar.stats();
        s.1 = result.err();
    }
}

fn camera_thread(
    index: usize,
    frame_id: String,
    files: Vec<PathBuf>,
    fps: f64,
    tx: SyncSender<Item>,
    stop: Arc<AtomicBool>,
) {
    let period = Duration::from_secs_f64(1.0 / fps.max(0.1));
    let mut next = Instant::now();
    for f in files {
        if stop.load(Ordering::SeqCst) {
            break;
        }
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        }
        next += period;
        let Ok(data) = std::fs::read(&f) else {
            ::log::warn!("camera: cannot read {}", f.display());
            continue;
        };
        let format = match f
            .extension()
            .and_then(|x| x.to_str())
            .map(|x| x.to_ascii_lowercase())
        {
            Some(x) if x == "png" => "png",
            _ => "jpeg",
        };
        let stamp = now_s();
        let msg = CompressedImageMsg {
            header: Header {
                stamp: Time::from_secs_f64(stamp),
                frame_id: frame_id.clone(),
            },
            format: format.to_string(),
            data,
        };
        if tx.send(Item::Image(index, stamp, msg)).is_err() {
            break;
        }
    }
}

/// Records until `stop` is set or the duration has passed. Every LiDAR must answer at the
/// start; one that goes away later is reconnected by its driver, and one that never comes back
/// is reported while the others go on.
pub fn record(
    rig: &Rig,
    config: &RecordConfig,
    stop: Arc<AtomicBool>,
) -> Result<RecordReport, RecordError> {
    for (name, _) in &config.ports {
        if !rig.lidars.iter().any(|l| &l.name == name) {
            return Err(RecordError::UnknownLidar(name.clone()));
        }
    }
    let (cpu0, _) = process_usage();
    let start = Instant::now();
    // Connect every LiDAR first, so a wrong port fails before anything is written. A LiDAR
    // whose rig entry names a serial number must be that device: when the ports of two
    // identical LiDARs come up swapped (USB enumeration order), each is found by its serial
    // among the rig's other ports and the system's serial ports.
    let port_of = |name: &str, fallback: &Option<String>| {
        config
            .ports
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, p)| p.clone())
            .or_else(|| fallback.clone())
    };
    let mut candidates: Vec<String> = rig
        .lidars
        .iter()
        .filter_map(|l| port_of(&l.name, &l.port))
        .collect();
    let mut claimed: Vec<String> = Vec::new();
    let mut lidars = Vec::new();
    for spec in &rig.lidars {
        let port = port_of(&spec.name, &spec.port)
            .ok_or_else(|| RecordError::NoPort(spec.name.clone()))?;
        let baud = spec.baud.unwrap_or_else(|| default_baud(spec.model));
        let device = |e: crate::devices::DriverError| RecordError::Device {
            name: spec.name.clone(),
            message: e.to_string(),
        };
        let connect = |p: &str| {
            let mut c = RplidarConfig::new(p, baud);
            c.expected_serial = spec.serial.clone();
            Rplidar::connect(c)
        };
        let (port, mut lidar) = match connect(&port) {
            Ok(l) => (port, l),
            Err(e)
                if spec.serial.is_some()
                    && matches!(
                        e,
                        crate::devices::DriverError::WrongDevice { .. }
                            | crate::devices::DriverError::Open { .. }
                    ) =>
            {
                if candidates.len() == rig.lidars.len() {
                    candidates.extend(
                        serialport::available_ports()
                            .unwrap_or_default()
                            .into_iter()
                            .map(|p| p.port_name),
                    );
                }
                let found = candidates
                    .iter()
                    .filter(|c| **c != port && !claimed.contains(c))
                    .find_map(|c| connect(c).ok().map(|l| (c.clone(), l)));
                match found {
                    Some((p, l)) => {
                        ::log::warn!(
                            "{}: serial {} found at {p}, not at {port}",
                            spec.name,
                            l.info().serial_hex()
                        );
                        (p, l)
                    }
                    None => return Err(device(e)),
                }
            }
            Err(e) => return Err(device(e)),
        };
        claimed.push(port.clone());
        if let Some(dir) = &config.capture_dir {
            let path = dir.join(format!("{}.bin", spec.name));
            let file = std::fs::File::create(&path).map_err(|e| RecordError::Device {
                name: spec.name.clone(),
                message: format!("creating the capture {}: {e}", path.display()),
            })?;
            lidar.set_capture(Box::new(std::io::BufWriter::new(file)));
        }
        let mode = lidar.choose_mode(config.mode.as_deref()).map_err(device)?;
        lidars.push(((spec.name.clone(), spec.topic()), port, lidar, mode));
    }
    let mut cameras = Vec::new();
    for cam in &rig.cameras {
        let Some(source) = &cam.source else { continue };
        let path = Path::new(source);
        if !path.is_dir() {
            return Err(RecordError::Camera {
                name: cam.name.clone(),
                message: format!(
                    "source `{source}` is not an image folder; V4L2 capture is not built into this binary"
                ),
            });
        }
        let files = folder_images(path).map_err(|e| RecordError::Camera {
            name: cam.name.clone(),
            message: format!("{source}: {e}"),
        })?;
        cameras.push((
            cam.topics().compressed,
            cam.frame_id(),
            files,
            cam.fps.unwrap_or(10.0),
        ));
    }

    let mut writer = LogWriter::create(&config.out)?;
    let (tf, skipped) = rig_static_transforms(rig, now_s());
    for s in skipped {
        ::log::warn!("tf_static: {s} left out");
    }
    writer.write("/tf_static", nanos(now_s()), &tf)?;

    let (tx, rx): (SyncSender<Item>, Receiver<Item>) = sync_channel(1024);
    let mut threads = Vec::new();
    let mut reports = Vec::new();
    for (i, ((name, topic), port, lidar, mode)) in lidars.into_iter().enumerate() {
        let stats = Arc::new(Mutex::new((DriverStats::default(), None)));
        reports.push(LidarReport {
            name: name.clone(),
            port,
            topic,
            serial: lidar.info().serial_hex(),
            model: lidar.info().model_name(),
            mode: mode.name.clone(),
            scans_recorded: 0,
            driver: DriverStats::default(),
            error: None,
        });
        let (tx, stop, s) = (tx.clone(), stop.clone(), stats.clone());
        threads.push((
            stats,
            std::thread::Builder::new()
                .name(format!("lidar {name}"))
                .spawn(move || lidar_thread(i, lidar, mode, tx, stop, s))
                .expect("spawning a thread"),
        ));
    }
    let mut camera_topics = Vec::new();
    for (i, (topic, frame_id, files, fps)) in cameras.into_iter().enumerate() {
        camera_topics.push(topic);
        let (tx, stop) = (tx.clone(), stop.clone());
        std::thread::spawn(move || camera_thread(i, frame_id, files, fps, tx, stop));
    }
    drop(tx);

    let mut images = 0u64;
    let frames: Vec<String> = rig.lidars.iter().map(|l| l.name.clone()).collect();
    let mut write_item = |item: Item| -> Result<(), LogError> {
        match item {
            Item::Scan(i, scan) => {
                let msg = scan_to_msg(&scan, &frames[i]);
                writer.write(&reports[i].topic, nanos(scan.stamp), &msg)?;
                reports[i].scans_recorded += 1;
            }
            Item::Image(i, stamp, msg) => {
                writer.write(&camera_topics[i], nanos(stamp), &msg)?;
                images += 1;
            }
        }
        Ok(())
    };
    loop {
        if config.duration.is_some_and(|d| start.elapsed() >= d) {
            stop.store(true, Ordering::SeqCst);
        }
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(item) => write_item(item)?,
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        if stop.load(Ordering::SeqCst) && threads.iter().all(|(_, t)| t.is_finished()) {
            // Drain what is queued, then stop.
            while let Ok(item) = rx.try_recv() {
                write_item(item)?;
            }
            break;
        }
    }
    stop.store(true, Ordering::SeqCst);
    for (i, (stats, t)) in threads.into_iter().enumerate() {
        let _ = t.join();
        if let Ok(s) = stats.lock() {
            reports[i].driver = s.0;
            reports[i].error = s.1.clone();
        }
    }
    let messages = writer.messages();
    writer.finish()?;
    let seconds = start.elapsed().as_secs_f64();
    let (cpu1, rss) = process_usage();
    let bytes = std::fs::metadata(&config.out).map(|m| m.len()).unwrap_or(0);
    Ok(RecordReport {
        out: config.out.clone(),
        seconds,
        lidars: reports,
        images_recorded: images,
        messages,
        bytes,
        cpu_seconds: cpu1 - cpu0,
        cpu_share: (cpu1 - cpu0) / seconds.max(1e-9),
        max_rss_mib: rss,
    })
}
