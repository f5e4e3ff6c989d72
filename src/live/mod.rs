//! The live robot: every device of a rig at once (two or more LiDARs, the base, the camera),
//! each message time-stamped on arrival with the device's latency taken into account, recorded
//! into an MCAP log and, with a map directory, mapped as the robot drives.
//!
//! One thread per device pulls from its driver and reconnects it when it drops out, without
//! stopping the others; the caller's thread writes the log; a mapping thread consumes exactly
//! the messages written, in the order written, so a log recorded here maps with `lidarcam map`
//! to the same result as the live map. Ctrl-C (the `stop` flag) finishes cleanly: the devices
//! stop, everything queued is written, the log is closed, the map is finished and written.
//!
//! [`emulate`] builds a world of emulators (LiDARs and base on pseudo-terminals, the camera
//! rendered by the simulator) for trying it all without hardware.

pub mod camera;
pub mod emulate;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::contour::ContourDetector;
use crate::devices::kobuki::{Kobuki, KobukiConfig, KobukiError, KobukiStats, OdomReading};
use crate::devices::{DriverError, DriverStats, Rplidar, RplidarConfig, now_s};
use crate::geometry::Pose3;
use crate::kobuki::OdometryConfig;
use crate::lidar2d::LaserScan;
use crate::log::convert::{
    BASE_FRAME, nanos, odometry_msg, rig_static_transforms, scan_to_msg, transform_of,
};
use crate::log::mcap_log::{Damage, LogError, LogMessage, LogWriter};
use crate::log::msgs::{
    CompressedImageMsg, Header, OdometryMsg, RosMessage, TfMessage, Time, TransformStampedMsg,
};
use crate::log::reader::MessageSource;
use crate::log::record::{default_baud, process_usage};
use crate::map::build::{ContourSource, MapConfig, MapResult, build_map_from};
use crate::rig::Rig;

pub use camera::CameraSource;

/// Velocities (v m/s, w rad/s) to drive at, by seconds since the start.
pub type DrivePlan = Box<dyn Fn(f64) -> (f64, f64) + Send>;

/// What to run.
pub struct RunConfig {
    /// Record into this MCAP log.
    pub record: Option<PathBuf>,
    /// Build the map as the robot drives and write it here at the end.
    pub map_dir: Option<PathBuf>,
    /// Stop after this long (default: until `stop` is set).
    pub duration: Option<Duration>,
    /// The rig file's path (for messages and the map's report).
    pub rig_path: PathBuf,
    /// Where each camera's frames come from (by index in the rig); `None`: the rig's `source`.
    pub cameras: Vec<Option<CameraSource>>,
    /// Drive the base along this plan (seconds since the start to v, w), re-sent every 100 ms.
    pub drive: Option<DrivePlan>,
    /// The map's contour detector (with `map_dir`).
    pub detector: Option<Arc<ContourDetector>>,
    pub map: MapConfig,
    /// Records beside the devices' (simulator truth): written first.
    pub extra_json: Vec<(String, serde_json::Value)>,
    /// The world's true robot path (an emulated run): written as `/sim/ground_truth/odom` at
    /// each odometry reading, for the map's evaluation. Maps host time to the track's clock
    /// with `unix_at_epoch`.
    pub truth: Option<(crate::sim::live::RobotTrack, f64)>,
    /// The odometry's starting pose in the odom frame (x, y, yaw).
    pub odom_start: (f64, f64, f64),
}

impl RunConfig {
    pub fn new(rig_path: impl Into<PathBuf>) -> Self {
        RunConfig {
            record: None,
            map_dir: None,
            duration: None,
            rig_path: rig_path.into(),
            cameras: Vec::new(),
            drive: None,
            detector: None,
            map: MapConfig::default(),
            extra_json: Vec::new(),
            truth: None,
            odom_start: (0.0, 0.0, 0.0),
        }
    }
}

/// A device dropping out, or coming back.
#[derive(Debug, Clone, Serialize)]
pub struct DeviceEvent {
    /// Seconds since the run started.
    pub at_s: f64,
    pub message: String,
}

/// How one device did.
#[derive(Debug, Clone, Serialize, Default)]
pub struct DeviceReport {
    pub name: String,
    /// `lidar`, `base` or `camera`.
    pub kind: String,
    /// Port, folder or `simulator`.
    pub source: String,
    pub topic: String,
    pub messages: u64,
    /// Drop-outs, silences and reconnections, in order.
    pub events: Vec<DeviceEvent>,
    /// CPU seconds of the device's thread (driver, decoding, conversion).
    pub cpu_seconds: f64,
    /// Why the device stopped for good, if it did.
    pub error: Option<String>,
    /// The driver's counters.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lidar: Option<DriverStats>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub base: Option<KobukiStats>,
}

/// The log.
#[derive(Debug, Clone, Serialize)]
pub struct RecordingReport {
    pub path: PathBuf,
    pub messages: u64,
    pub bytes: u64,
    /// Why recording stopped before the end (a full disk), with what was kept.
    pub stopped: Option<String>,
}

/// The live map.
#[derive(Debug, Clone, Serialize)]
pub struct LiveMapReport {
    pub dir: PathBuf,
    pub frames: u64,
    pub objects: usize,
    pub files: Vec<PathBuf>,
    /// CPU seconds of the mapping thread.
    pub cpu_seconds: f64,
    /// Messages waiting for the mapper at most (it lags the devices when it is slower).
    pub max_backlog: usize,
    pub error: Option<String>,
    /// Against the simulator's truth, when the run was emulated.
    pub truth: Option<crate::map::truth::TruthEvaluation>,
    /// The map's objects as `lidarcam map` reports them.
    pub map_objects: Vec<crate::map::MapObject>,
}

/// What a run did and cost.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub seconds: f64,
    pub devices: Vec<DeviceReport>,
    pub recording: Option<RecordingReport>,
    pub map: Option<LiveMapReport>,
    /// Messages the devices handed over, and those the writer could not take (none: the
    /// queue is unbounded and its depth is reported instead).
    pub messages: u64,
    pub messages_dropped: u64,
    pub max_queue: usize,
    /// CPU seconds of the writer (the caller's thread): conversion, encoding, compression.
    pub writer_cpu_seconds: f64,
    /// CPU of the whole process, and its share of one core.
    pub cpu_seconds: f64,
    pub cpu_share: f64,
    /// Resident memory (MiB) sampled every 10 s: the first and the last samples and the peak.
    pub rss_mib_start: f64,
    pub rss_mib_end: f64,
    pub rss_mib_max: f64,
    /// (seconds, MiB) once a minute, for a long run's memory curve.
    pub rss_mib_per_minute: Vec<(f64, f64)>,
}

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{rig}: {what} `{name}` has no port: set `port` in the rig")]
    NoPort {
        rig: String,
        what: &'static str,
        name: String,
    },
    #[error("LiDAR `{name}`: {message}")]
    Lidar { name: String, message: String },
    #[error("base: {0}")]
    Base(String),
    #[error("camera `{name}`: {message}")]
    Camera { name: String, message: String },
    #[error("--map: {0}")]
    Map(String),
    #[error(transparent)]
    Log(#[from] LogError),
}

/// CPU seconds of the calling thread.
pub fn thread_cpu_seconds() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the struct we pass.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0.0;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Current resident memory of the process, MiB (Linux; 0 elsewhere).
pub fn rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1)?.parse::<f64>().ok())
        .map_or(0.0, |pages| pages * 4096.0 / (1024.0 * 1024.0))
}

/// What device threads hand to the writer.
enum Item {
    Scan(usize, LaserScan),
    Odom(usize, OdomReading),
    Image(usize, f64, CompressedImageMsg),
    Event(usize, DeviceEvent),
}

/// An unbounded queue whose depth is watched.
struct Queue<T> {
    tx: Sender<T>,
    depth: Arc<AtomicUsize>,
}

impl<T> Clone for Queue<T> {
    fn clone(&self) -> Self {
        Queue {
            tx: self.tx.clone(),
            depth: self.depth.clone(),
        }
    }
}

impl<T> Queue<T> {
    fn send(&self, item: T) -> bool {
        self.depth.fetch_add(1, Ordering::SeqCst);
        self.tx.send(item).is_ok()
    }
}

/// The device threads' shared end state.
type Shared = Arc<Mutex<DeviceReport>>;

fn event(start: Instant, message: String) -> DeviceEvent {
    DeviceEvent {
        at_s: start.elapsed().as_secs_f64(),
        message,
    }
}

/// One LiDAR's thread: scan, hand over revolutions, and when the driver gives up (the device
/// stayed away past its reconnect timeout), keep trying to reconnect until `stop`.
#[allow(clippy::too_many_arguments)]
fn lidar_thread(
    index: usize,
    mut lidar: Rplidar,
    config: RplidarConfig,
    mode: crate::rplidar::ScanMode,
    queue: Queue<Item>,
    stop: Arc<AtomicBool>,
    report: Shared,
    start: Instant,
) {
    let mut lidar_opt: Option<Rplidar> = None;
    let mut past = DriverStats::default();
    let note = |m: String| {
        ::log::warn!("{m}");
        queue.send(Item::Event(index, event(start, m)));
    };
    lidar.set_interrupt(stop.clone());
    if let Err(e) = lidar.start_scan(&mode) {
        note(format!("cannot start scanning: {e}"));
    } else {
        lidar_opt = Some(lidar);
    }
    while !stop.load(Ordering::SeqCst) {
        let Some(l) = lidar_opt.as_mut() else {
            std::thread::sleep(Duration::from_millis(500));
            match Rplidar::connect(config.clone()).and_then(|mut l| {
                l.set_interrupt(stop.clone());
                l.start_scan(&mode).map(|_| l)
            }) {
                Ok(l) => {
                    note("back: reconnected and scanning".into());
                    lidar_opt = Some(l);
                }
                Err(_) => continue,
            }
            continue;
        };
        let reconnects = l.stats().reconnects;
        match l.next_scan() {
            Ok(scan) => {
                if l.stats().reconnects > reconnects {
                    note("dropped out and came back: reconnected and scanning again".into());
                }
                if !queue.send(Item::Scan(index, scan)) {
                    break;
                }
                if let Ok(mut r) = report.lock() {
                    r.lidar = Some(past + l.stats());
                }
            }
            Err(DriverError::Interrupted { .. }) => break,
            Err(e) => {
                note(format!("dropped out: {e}; reconnecting"));
                past = past + l.stats();
                lidar_opt = None;
            }
        }
    }
    if let Some(mut l) = lidar_opt {
        let _ = l.stop();
        past = past + l.stats();
    }
    if let Ok(mut r) = report.lock() {
        r.lidar = Some(past);
        r.cpu_seconds = thread_cpu_seconds();
    }
}

/// The base's thread: odometry at 50 Hz, the drive plan's commands every 100 ms, silences and
/// drop-outs reported and waited out.
#[allow(clippy::too_many_arguments)]
fn base_thread(
    index: usize,
    mut base: Kobuki,
    config: KobukiConfig,
    drive: Option<DrivePlan>,
    queue: Queue<Item>,
    stop: Arc<AtomicBool>,
    report: Shared,
    start: Instant,
) {
    let note = |m: String| {
        ::log::warn!("base: {m}");
        queue.send(Item::Event(index, event(start, m)));
    };
    base.set_interrupt(stop.clone());
    let mut base_opt = Some(base);
    let mut past = KobukiStats::default();
    let mut last_command: Option<Instant> = None;
    let mut silent = false;
    // The odometry carries on from the last pose when a base that went away for good comes
    // back: a new driver starts from there.
    let mut last_pose = config.odometry.start;
    while !stop.load(Ordering::SeqCst) {
        let Some(b) = base_opt.as_mut() else {
            std::thread::sleep(Duration::from_millis(500));
            let mut c = config.clone();
            c.odometry.start = last_pose;
            if let Ok(mut b) = Kobuki::connect(c) {
                b.set_interrupt(stop.clone());
                note("back: reconnected".into());
                base_opt = Some(b);
            }
            continue;
        };
        if let Some(plan) = &drive
            && last_command.is_none_or(|t| t.elapsed() >= Duration::from_millis(100))
        {
            let (v, w) = plan(start.elapsed().as_secs_f64());
            let _ = b.set_velocity(v, w);
            last_command = Some(Instant::now());
        }
        let reconnects = b.stats().reconnects;
        match b.next_odometry() {
            Ok(r) => {
                if b.stats().reconnects > reconnects {
                    note("dropped out and came back: reconnected".into());
                }
                if silent {
                    note("answering again".into());
                    silent = false;
                }
                last_pose = (r.odom.x_m, r.odom.y_m, r.odom.yaw_rad);
                if !queue.send(Item::Odom(index, r)) {
                    break;
                }
                if let Ok(mut rep) = report.lock() {
                    rep.base = Some(past + b.stats());
                }
            }
            Err(KobukiError::Interrupted { .. }) => break,
            Err(e @ KobukiError::Silent { .. }) => {
                if !silent {
                    note(format!("{e}"));
                    silent = true;
                }
            }
            Err(e) => {
                note(format!("dropped out: {e}; reconnecting"));
                past = past + b.stats();
                base_opt = None;
            }
        }
    }
    if let Some(mut b) = base_opt {
        let _ = b.set_velocity(0.0, 0.0);
        past = past + b.stats();
    }
    if let Ok(mut r) = report.lock() {
        r.base = Some(past);
        r.cpu_seconds = thread_cpu_seconds();
    }
}

/// The messages a live map reads: what the writer hands over, in order.
struct ChannelSource {
    rx: Receiver<LogMessage>,
    depth: Arc<AtomicUsize>,
    max_depth: Arc<AtomicUsize>,
}

impl MessageSource for ChannelSource {
    fn next_message(&mut self) -> Option<LogMessage> {
        let m = self.rx.recv().ok()?;
        let d = self.depth.fetch_sub(1, Ordering::SeqCst);
        self.max_depth.fetch_max(d, Ordering::SeqCst);
        Some(m)
    }
    fn progress(&self) -> (u64, u64) {
        (0, 0)
    }
    fn format(&self) -> &'static str {
        "live"
    }
    fn damage(&self) -> Vec<Damage> {
        Vec::new()
    }
}

/// The writer's side: the log (until it fails) and the mapper's queue.
struct Sink {
    log: Option<LogWriter>,
    log_path: Option<PathBuf>,
    stopped: Option<String>,
    /// Messages handed to the log before it failed.
    handed: u64,
    map: Option<Queue<LogMessage>>,
    start: Instant,
}

impl Sink {
    fn put<M: RosMessage>(&mut self, topic: &str, stamp_s: f64, msg: &M) {
        let cdr = msg.to_cdr();
        let t = nanos(stamp_s);
        if let Some(log) = &mut self.log
            && let Err(e) = log.write_cdr::<M>(topic, t, &cdr)
        {
            self.fail(e);
        }
        if let Some(q) = &self.map {
            q.send(LogMessage {
                topic: topic.to_string(),
                type_name: M::ROS2_TYPE.to_string(),
                encoding: "cdr".to_string(),
                log_time_ns: t,
                data: cdr,
            });
        }
    }

    fn put_json(&mut self, topic: &str, stamp_s: f64, value: &serde_json::Value) {
        if let Some(log) = &mut self.log
            && let Err(e) = log.write_json(topic, nanos(stamp_s), value)
        {
            self.fail(e);
        }
        if let Some(q) = &self.map {
            q.send(LogMessage {
                topic: topic.to_string(),
                type_name: String::new(),
                encoding: "json".to_string(),
                log_time_ns: nanos(stamp_s),
                data: serde_json::to_vec(value).expect("JSON values serialise"),
            });
        }
    }

    /// Recording stops at the first write that fails (a full disk): every chunk closed before
    /// it stays readable; the rest of the run goes on.
    fn fail(&mut self, e: LogError) {
        let Some(log) = self.log.take() else { return };
        let kept = log.messages();
        self.handed = kept;
        // The footer cannot be written either; the chunks already on disk read without it.
        drop(log);
        let path = self.log_path.clone().unwrap_or_default();
        let message = format!(
            "recording stopped after {:.1} s ({kept} messages handed to the log): {e}; every chunk already on disk in {} is kept and reads back (`lidarcam log info {}`), the rest of the run went on",
            self.start.elapsed().as_secs_f64(),
            path.display(),
            path.display()
        );
        ::log::error!("{message}");
        self.stopped = Some(message);
    }
}

/// Runs the rig until `stop` is set or the duration has passed.
pub fn run(rig: &Rig, mut config: RunConfig, stop: Arc<AtomicBool>) -> Result<RunReport, RunError> {
    let rig_name = config.rig_path.display().to_string();
    let (cpu0, _) = process_usage();
    let start = Instant::now();
    if config.map_dir.is_some() {
        // Fail before anything starts if the rig cannot be mapped with.
        crate::map::frame::MapRig::from_rig(rig, &rig_name)
            .map_err(|e| RunError::Map(e.to_string()))?;
        if config.detector.is_none() {
            return Err(RunError::Map("no contour detector loaded".into()));
        }
    }
    // Connect everything first, so a wrong port fails before anything is written.
    let mut lidars = Vec::new();
    for spec in &rig.lidars {
        let port = spec.port.clone().ok_or_else(|| RunError::NoPort {
            rig: rig_name.clone(),
            what: "LiDAR",
            name: spec.name.clone(),
        })?;
        let baud = spec.baud.unwrap_or_else(|| default_baud(spec.model));
        let mut c = RplidarConfig::new(&port, baud);
        c.expected_serial = spec.serial.clone();
        let err = |e: DriverError| RunError::Lidar {
            name: spec.name.clone(),
            message: e.to_string(),
        };
        let mut lidar = Rplidar::connect(c.clone()).map_err(err)?;
        let mode = lidar.choose_mode(None).map_err(err)?;
        lidars.push(((spec.name.clone(), spec.topic()), port, c, lidar, mode));
    }
    let base = match &rig.base {
        Some(b) => {
            let port = b.port.clone().ok_or_else(|| RunError::NoPort {
                rig: rig_name.clone(),
                what: "base",
                name: "base".into(),
            })?;
            let mut c = KobukiConfig::new(&port);
            c.odometry = OdometryConfig::from_base(b);
            c.limits = crate::kobuki::VelocityLimits::from_base(b);
            if let Some(l) = b.latency_s {
                c.latency_s = l;
            }
            c.odometry.start = config.odom_start;
            let k = Kobuki::connect(c.clone()).map_err(|e| RunError::Base(e.to_string()))?;
            Some((port, c, k))
        }
        None => None,
    };
    let mut cameras = Vec::new();
    for (i, cam) in rig.cameras.iter().enumerate() {
        let source = match config.cameras.get_mut(i).and_then(|c| c.take()) {
            Some(s) => s,
            None => match &cam.source {
                Some(s) => CameraSource::from_rig_source(s, cam.fps.unwrap_or(10.0), cam.latency_s)
                    .map_err(|message| RunError::Camera {
                        name: cam.name.clone(),
                        message,
                    })?,
                None => continue,
            },
        };
        cameras.push((
            (cam.name.clone(), cam.topics().compressed),
            cam.frame_id(),
            source,
        ));
    }

    let log = match &config.record {
        Some(p) => Some(LogWriter::create(p)?),
        None => None,
    };
    let map_depth = Arc::new(AtomicUsize::new(0));
    let map_max = Arc::new(AtomicUsize::new(0));
    let (map_queue, mapper) = match (&config.map_dir, &config.detector) {
        (Some(_), Some(detector)) => {
            let (tx, rx) = channel();
            let source = ChannelSource {
                rx,
                depth: map_depth.clone(),
                max_depth: map_max.clone(),
            };
            let (rig, rig_path, map_config, detector) = (
                rig.clone(),
                config.rig_path.clone(),
                config.map.clone(),
                detector.clone(),
            );
            let handle: JoinHandle<(Result<MapResult, String>, f64)> = std::thread::Builder::new()
                .name("live map".into())
                .spawn(move || {
                    let mut source = source;
                    let r = build_map_from(
                        &rig,
                        &rig_path,
                        Path::new("(live)"),
                        &mut source,
                        &ContourSource::Cnn(&detector),
                        &map_config,
                        &mut |_| {},
                    )
                    .map_err(|e| e.to_string());
                    (r, thread_cpu_seconds())
                })
                .expect("spawning a thread");
            (
                Some(Queue {
                    tx,
                    depth: map_depth.clone(),
                }),
                Some(handle),
            )
        }
        _ => (None, None),
    };
    let mut sink = Sink {
        log,
        log_path: config.record.clone(),
        stopped: None,
        handed: 0,
        map: map_queue,
        start,
    };
    let t0 = now_s();
    let (tf, skipped) = rig_static_transforms(rig, t0);
    for s in skipped {
        ::log::warn!("tf_static: {s} left out");
    }
    sink.put("/tf_static", t0, &tf);
    for (topic, value) in &config.extra_json {
        sink.put_json(topic, t0, value);
    }

    let (tx, rx) = channel();
    let depth = Arc::new(AtomicUsize::new(0));
    let queue = Queue {
        tx,
        depth: depth.clone(),
    };
    let mut reports: Vec<Shared> = Vec::new();
    let mut threads = Vec::new();
    let mut lidar_index = Vec::new();
    let odom_topic = rig.odom_topic();
    for ((name, topic), port, c, lidar, mode) in lidars {
        let i = reports.len();
        let report = Arc::new(Mutex::new(DeviceReport {
            name: name.clone(),
            kind: "lidar".into(),
            source: port,
            topic,
            ..Default::default()
        }));
        reports.push(report.clone());
        lidar_index.push((i, name.clone()));
        let (q, s) = (queue.clone(), stop.clone());
        threads.push(
            std::thread::Builder::new()
                .name(format!("lidar {name}"))
                .spawn(move || lidar_thread(i, lidar, c, mode, q, s, report, start))
                .expect("spawning a thread"),
        );
    }
    if let Some((port, c, k)) = base {
        let i = reports.len();
        let report = Arc::new(Mutex::new(DeviceReport {
            name: "base".into(),
            kind: "base".into(),
            source: port,
            topic: odom_topic.clone(),
            ..Default::default()
        }));
        reports.push(report.clone());
        let (q, s, drive) = (queue.clone(), stop.clone(), config.drive.take());
        threads.push(
            std::thread::Builder::new()
                .name("base".into())
                .spawn(move || base_thread(i, k, c, drive, q, s, report, start))
                .expect("spawning a thread"),
        );
    }
    for ((name, topic), frame_id, source) in cameras {
        let i = reports.len();
        let report = Arc::new(Mutex::new(DeviceReport {
            name: name.clone(),
            kind: "camera".into(),
            source: source.describe(),
            topic,
            ..Default::default()
        }));
        reports.push(report.clone());
        let (q, s) = (queue.clone(), stop.clone());
        threads.push(
            std::thread::Builder::new()
                .name(format!("camera {name}"))
                .spawn(move || {
                    let send =
                        |stamp: f64, msg: CompressedImageMsg| q.send(Item::Image(i, stamp, msg));
                    let note = |m: String| {
                        q.send(Item::Event(i, event(start, m)));
                    };
                    source.run(&frame_id, &s, &send, &note);
                    if let Ok(mut r) = report.lock() {
                        r.cpu_seconds = thread_cpu_seconds();
                    }
                })
                .expect("spawning a thread"),
        );
    }
    drop(queue);

    let names: Vec<(String, String)> = reports
        .iter()
        .map(|r| {
            let r = r.lock().expect("report lock");
            (r.name.clone(), r.topic.clone())
        })
        .collect();
    let mut counts = vec![0u64; reports.len()];
    let mut events: Vec<Vec<DeviceEvent>> = vec![Vec::new(); reports.len()];
    let mut messages = 0u64;
    let mut max_queue = 0usize;
    let mut rss = (rss_mib(), rss_mib(), rss_mib());
    let mut last_rss = Instant::now();
    let mut rss_series: Vec<(f64, f64)> = Vec::new();
    let truth = config.truth.clone();
    let mut handle = |item: Item, sink: &mut Sink| {
        let d = depth.fetch_sub(1, Ordering::SeqCst);
        max_queue = max_queue.max(d);
        messages += 1;
        match item {
            Item::Scan(i, scan) => {
                let frame = &names[i].0;
                sink.put(&names[i].1, scan.stamp, &scan_to_msg(&scan, frame));
                counts[i] += 1;
            }
            Item::Odom(i, r) => {
                let o = r.odom;
                let pose = planar_pose(o.x_m, o.y_m, o.yaw_rad);
                let mut msg =
                    odometry_msg(r.stamp_s, &pose, o.v_m_s, o.w_rad_s, [0.0; 6], [0.0; 6]);
                msg.pose.covariance = o.ros_pose_covariance();
                msg.twist.covariance = o.ros_twist_covariance();
                sink.put(&odom_topic, r.stamp_s, &msg);
                sink.put("/tf", r.stamp_s, &odom_tf(r.stamp_s, &pose));
                if let Some((track, unix_at_epoch)) = &truth {
                    let (x, y, yaw) = track.at(r.stamp_s - unix_at_epoch);
                    let truth_msg: OdometryMsg = odometry_msg(
                        r.stamp_s,
                        &planar_pose(x, y, yaw),
                        0.0,
                        0.0,
                        [0.0; 6],
                        [0.0; 6],
                    );
                    sink.put("/sim/ground_truth/odom", r.stamp_s, &truth_msg);
                }
                counts[i] += 1;
            }
            Item::Image(i, stamp, msg) => {
                sink.put(&names[i].1, stamp, &msg);
                counts[i] += 1;
            }
            Item::Event(i, e) => events[i].push(e),
        }
    };
    loop {
        if config.duration.is_some_and(|d| start.elapsed() >= d) {
            stop.store(true, Ordering::SeqCst);
        }
        if last_rss.elapsed() >= Duration::from_secs(10) {
            let now = rss_mib();
            rss.1 = now;
            rss.2 = rss.2.max(now);
            last_rss = Instant::now();
            let at = start.elapsed().as_secs_f64();
            if rss_series.last().is_none_or(|&(t, _)| at - t >= 59.5) {
                rss_series.push((at, now));
            }
        }
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(item) => handle(item, &mut sink),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        if stop.load(Ordering::SeqCst) && threads.iter().all(|t| t.is_finished()) {
            while let Ok(item) = rx.try_recv() {
                handle(item, &mut sink);
            }
            break;
        }
    }
    for t in threads {
        let _ = t.join();
    }
    let writer_cpu = thread_cpu_seconds();
    // Close the log, then let the mapper finish what it was handed.
    let recording = config.record.as_ref().map(|path| {
        let messages = sink.log.as_ref().map_or(sink.handed, |l| l.messages());
        let mut stopped = sink.stopped.clone();
        if let Some(log) = sink.log.take()
            && let Err(e) = log.finish()
        {
            stopped = Some(format!(
                "closing the log failed: {e}; the chunks already written are kept"
            ));
        }
        RecordingReport {
            path: path.clone(),
            messages,
            bytes: std::fs::metadata(path).map(|m| m.len()).unwrap_or(0),
            stopped,
        }
    });
    sink.map = None;
    let map = match (mapper, &config.map_dir) {
        (Some(h), Some(dir)) => {
            let (result, cpu) = h
                .join()
                .unwrap_or((Err("the mapping thread panicked".into()), 0.0));
            Some(match result {
                Ok(result) => {
                    let files = crate::map::write::write_map_outputs(dir, &result);
                    LiveMapReport {
                        dir: dir.clone(),
                        frames: result.report.frames,
                        objects: result.report.objects.len(),
                        files: files.as_ref().cloned().unwrap_or_default(),
                        cpu_seconds: cpu,
                        max_backlog: map_max.load(Ordering::SeqCst),
                        error: files.err().map(|e| e.to_string()),
                        truth: result.report.truth.clone(),
                        map_objects: result.report.objects.clone(),
                    }
                }
                Err(e) => LiveMapReport {
                    dir: dir.clone(),
                    frames: 0,
                    objects: 0,
                    files: Vec::new(),
                    cpu_seconds: cpu,
                    max_backlog: map_max.load(Ordering::SeqCst),
                    error: Some(e),
                    truth: None,
                    map_objects: Vec::new(),
                },
            })
        }
        _ => None,
    };
    let devices = reports
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let mut r = r.lock().expect("report lock").clone();
            r.messages = counts[i];
            r.events = std::mem::take(&mut events[i]);
            r
        })
        .collect();
    let seconds = start.elapsed().as_secs_f64();
    let (cpu1, _) = process_usage();
    rss.1 = rss_mib();
    rss.2 = rss.2.max(rss.1);
    Ok(RunReport {
        seconds,
        devices,
        recording,
        map,
        messages,
        messages_dropped: 0,
        max_queue,
        writer_cpu_seconds: writer_cpu,
        cpu_seconds: cpu1 - cpu0,
        cpu_share: (cpu1 - cpu0) / seconds.max(1e-9),
        rss_mib_start: rss.0,
        rss_mib_end: rss.1,
        rss_mib_max: rss.2,
        rss_mib_per_minute: rss_series,
    })
}

fn planar_pose(x: f64, y: f64, yaw: f64) -> Pose3 {
    Pose3::from_parts(
        nalgebra::Translation3::new(x, y, 0.0),
        nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), yaw),
    )
}

fn odom_tf(stamp_s: f64, pose: &Pose3) -> TfMessage {
    TfMessage {
        transforms: vec![TransformStampedMsg {
            header: Header {
                stamp: Time::from_secs_f64(stamp_s),
                frame_id: "odom".into(),
            },
            child_frame_id: BASE_FRAME.into(),
            transform: transform_of(pose),
        }],
    }
}
