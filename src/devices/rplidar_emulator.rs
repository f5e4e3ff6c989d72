//! An RPLiDAR on a pseudo-terminal: answers every request the driver and Slamtec's SDK send
//! (reference section 1.9), and streams standard, express or dense scans of a simulated room at
//! the model's rate. Faults for tests: junk bytes, dropped bytes, stalls, and hang-ups after
//! which the device comes back at the same path.
//!
//! The emulator runs on its own thread; [`spawn`] returns once the link exists.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use crate::devices::pty::Faults;
use crate::devices::pty::{Pty, write_all};
use crate::geometry::Pose3;
use crate::lidar2d::{LidarModel, ModelSpec};
use crate::rplidar::encode::{encode_dense_capsule, encode_express_capsule, encode_node};
use crate::rplidar::protocol::{
    ConfReply, Descriptor, DeviceInfo, Health, Request, RequestDecoder, SampleRate, ans, cmd, conf,
};
use crate::sim::Scene;
use crate::sim::lidar::{RevolutionPlan, measure_ray, simulate_scan};
use crate::sim::live::RobotTrack;

/// One scan mode the emulator offers.
#[derive(Debug, Clone)]
struct EmulatedMode {
    name: &'static str,
    answer_type: u8,
    samples_per_s: f64,
}

/// What the emulator is.
#[derive(Debug, Clone)]
pub struct EmulatorConfig {
    pub link: PathBuf,
    pub model: LidarModel,
    pub serial: [u8; 16],
    /// The room it sees and where it stands in it.
    pub scene: Scene,
    pub world_from_lidar: Pose3,
    pub seed: u64,
    pub faults: Faults,
    /// On a moving robot: each ray is cast at the time it is sent, from the track's pose of
    /// the base at that time, and `world_from_lidar` is ignored.
    pub mount: Option<Mount>,
    /// How many nodes come back with no return, and what angles standard nodes give them.
    pub no_returns: NoReturns,
}

/// Nodes with no return as a real A1 sends them.
///
/// The model: in real A1 captures of a living room 42% of all nodes had distance 0 (rays into
/// open space, dark and far surfaces), and their angle fields were out of sequence, often by
/// several to tens of degrees. The simulated room gives fewer (grazing and dark surfaces, range
/// limits), so each revolution loses more returns until `share` of its nodes have none, far
/// ones more likely (a ray's chance grows in proportion to its range: weak far returns). In
/// standard mode the angle field of a node with no return is then displaced: for three in
/// four by 2 to 40 degrees either way (uniform), for the rest by up to a degree; its quality
/// is 0, or 1 to 3 for one in eight. Capsules carry no angle per sample, so only the share
/// applies to them. These draws come from a random stream of their own, so the room's
/// simulation (and its order of draws) is the same whatever the model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoReturns {
    /// Share of all nodes with no return the emulator makes up to (0 leaves the room's own).
    pub share: f64,
    pub angles: NoReturnAngles,
}

/// The angle field of a standard node with no return.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoReturnAngles {
    /// Out of sequence, as real A1 firmware sends them (the default).
    Scattered,
    /// The ray's own angle.
    Exact,
}

impl Default for NoReturns {
    fn default() -> Self {
        NoReturns {
            share: 0.42,
            angles: NoReturnAngles::Scattered,
        }
    }
}

/// A LiDAR on a robot whose true path another emulator drives.
#[derive(Debug, Clone)]
pub struct Mount {
    pub track: RobotTrack,
    pub base_from_lidar: Pose3,
}

impl EmulatorConfig {
    /// A device of `model` in the simulator's room, 0.2 m above the floor at the origin.
    pub fn new(link: impl Into<PathBuf>, model: LidarModel) -> Self {
        let mut serial = [0u8; 16];
        serial[..4].copy_from_slice(b"EMU0");
        serial[4] = model as u8;
        EmulatorConfig {
            link: link.into(),
            model,
            serial,
            scene: Scene::room(),
            world_from_lidar: Pose3::translation(0.0, 0.0, 0.2),
            seed: 1,
            faults: Faults::default(),
            mount: None,
            no_returns: NoReturns::default(),
        }
    }
}

/// Counts of what the emulator did, shared with its handle.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct EmulatorStats {
    pub requests: u64,
    /// Request names in the order received (the first 256).
    pub request_log: Vec<String>,
    pub samples_sent: u64,
    /// Revolutions begun while streaming.
    pub revolutions: u64,
    pub junk_bytes: u64,
    pub dropped_bytes: u64,
    pub hangups: u64,
    pub stalls: u64,
    /// Whether the motor is spinning (as the last motor command left it).
    pub motor_on: bool,
}

/// A running emulator. Dropping it stops the thread and removes the link.
pub struct EmulatorHandle {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    stats: Arc<Mutex<EmulatorStats>>,
    link: PathBuf,
}

impl EmulatorHandle {
    pub fn link(&self) -> &Path {
        &self.link
    }

    pub fn stats(&self) -> EmulatorStats {
        self.stats.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Stops the emulator and waits for its thread.
    pub fn stop(mut self) -> EmulatorStats {
        self.shutdown();
        self.stats()
    }

    /// Whether the emulator's thread has ended (it runs until stopped, unless it failed).
    pub fn is_finished(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Stops the emulator; its counts, or the message of the panic that ended its thread.
    pub fn finish(mut self) -> Result<EmulatorStats, String> {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            t.join().map_err(crate::devices::pty::panic_message)?;
        }
        Ok(self.stats())
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for EmulatorHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Model identity: GET_INFO model byte, firmware, hardware, modes, typical mode.
fn identity(model: LidarModel, spec: &ModelSpec) -> (u8, (u8, u8), u8, Vec<EmulatedMode>, u16) {
    let sps = 360.0 * spec.scan_rate_hz / spec.angular_step_deg;
    let standard = EmulatedMode {
        name: "Standard",
        answer_type: ans::MEASUREMENT,
        samples_per_s: sps,
    };
    match model {
        LidarModel::S1 => (
            0x61,
            (1, 2),
            18,
            vec![
                standard,
                EmulatedMode {
                    name: "DenseBoost",
                    answer_type: ans::DENSE_CAPSULED,
                    samples_per_s: sps,
                },
            ],
            1,
        ),
        _ => {
            let (byte, fw, hw) = match model {
                LidarModel::A1 => (0x18, (1, 29), 7),
                LidarModel::A2 => (0x28, (1, 27), 5),
                _ => (0x31, (1, 29), 6),
            };
            let express = EmulatedMode {
                name: "Express",
                answer_type: ans::CAPSULED,
                samples_per_s: 2.0 * sps,
            };
            (byte, fw, hw, vec![standard, express], 1)
        }
    }
}

/// Starts an emulator; returns once the link points at its pseudo-terminal.
pub fn spawn(config: EmulatorConfig) -> std::io::Result<EmulatorHandle> {
    let stop = Arc::new(AtomicBool::new(false));
    let stats = Arc::new(Mutex::new(EmulatorStats::default()));
    config.faults.check()?;
    let pty = Pty::open(&config.link, Duration::from_millis(5))?;
    let link = config.link.clone();
    let thread = {
        let stop = stop.clone();
        let stats = stats.clone();
        std::thread::Builder::new()
            .name(format!("rplidar-emulator {}", link.display()))
            .spawn(move || {
                let mut emu = Emulator::new(config, stats);
                emu.run(pty, &stop);
            })?
    };
    Ok(EmulatorHandle {
        stop,
        thread: Some(thread),
        stats,
        link,
    })
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Streaming {
    Idle,
    Standard,
    Express { new_scan: bool },
    Dense { new_scan: bool },
}

struct Emulator {
    config: EmulatorConfig,
    spec: ModelSpec,
    info: DeviceInfo,
    modes: Vec<EmulatedMode>,
    typical: u16,
    rng: ChaCha8Rng,
    /// Draws of the no-return model (its own stream, see [`NoReturns`]).
    no_return_rng: ChaCha8Rng,
    /// The simulated no-return share and mean range (mm) of the last revolution (a mounted
    /// revolution is measured as it is sent), and the running sums of the current one.
    weak: WeakReturns,
    requests: RequestDecoder,
    stats: Arc<Mutex<EmulatorStats>>,
    streaming: Streaming,
    samples_per_s: f64,
    stream_start: Instant,
    emitted: u64,
    /// Samples of the revolution being sent: (clockwise Q6 angle, distance mm, quality).
    revolution: Vec<(u16, u16, u8)>,
    rev_pos: usize,
    /// Samples waiting to fill a capsule.
    capsule_queue: Vec<(u16, u16, u8)>,
    sim_time: f64,
    /// On a mount: the reported angle (ROS) of each sample of the revolution, and the track
    /// time of the stream's start.
    rev_angles: Vec<f64>,
    track_t0: f64,
}

impl Emulator {
    fn new(config: EmulatorConfig, stats: Arc<Mutex<EmulatorStats>>) -> Self {
        let spec = config.model.spec();
        let (model, fw, hardware, modes, typical) = identity(config.model, &spec);
        let info = DeviceInfo {
            model,
            firmware_major: fw.0,
            firmware_minor: fw.1,
            hardware,
            serial: config.serial,
        };
        let rng = ChaCha8Rng::seed_from_u64(config.seed);
        let no_return_rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x6e6f_2d72_6574_7572);
        Emulator {
            config,
            spec,
            info,
            modes,
            typical,
            rng,
            no_return_rng,
            weak: WeakReturns::default(),
            requests: RequestDecoder::new(),
            stats,
            streaming: Streaming::Idle,
            samples_per_s: 0.0,
            stream_start: Instant::now(),
            emitted: 0,
            revolution: Vec::new(),
            rev_pos: 0,
            capsule_queue: Vec::new(),
            sim_time: 0.0,
            rev_angles: Vec::new(),
            track_t0: 0.0,
        }
    }

    fn with_stats(&self, f: impl FnOnce(&mut EmulatorStats)) {
        if let Ok(mut s) = self.stats.lock() {
            f(&mut s);
        }
    }

    fn run(&mut self, first: Pty, stop: &AtomicBool) {
        let mut pty = Some(first);
        let started = Instant::now();
        let mut next_hangup = self
            .config
            .faults
            .hangup_every_s
            .map(Duration::from_secs_f64);
        let mut next_stall = self.config.faults.stall_every_s;
        let mut stall_until: Option<Instant> = None;
        let mut buf = [0u8; 512];
        while !stop.load(Ordering::SeqCst) {
            if let Some(at) = next_hangup
                && started.elapsed() >= at
            {
                // Hang up: the device vanishes (its path too) and comes back later.
                drop(pty.take());
                self.streaming = Streaming::Idle;
                self.with_stats(|s| s.hangups += 1);
                let down = Duration::from_secs_f64(self.config.faults.down_for_s);
                let back = Instant::now() + down;
                while Instant::now() < back && !stop.load(Ordering::SeqCst) {
                    std::thread::sleep(Duration::from_millis(10));
                }
                match Pty::open(&self.config.link, Duration::from_millis(5)) {
                    Ok(p) => pty = Some(p),
                    Err(e) => {
                        ::log::error!(
                            "emulator: cannot reopen {}: {e}",
                            self.config.link.display()
                        );
                        return;
                    }
                }
                self.requests = RequestDecoder::new();
                next_hangup = self
                    .config
                    .faults
                    .hangup_every_s
                    .map(|every| started.elapsed() + Duration::from_secs_f64(every));
                continue;
            }
            let Some(p) = pty.as_mut() else { return };
            match p.master.read(&mut buf) {
                Ok(n) if n > 0 => {
                    for req in self.requests.push(&buf[..n]) {
                        let reply = self.answer(&req);
                        if !reply.is_empty() {
                            let _ = write_all(&mut p.master, &reply);
                        }
                    }
                }
                _ => {}
            }
            if self.streaming == Streaming::Idle {
                continue;
            }
            let scan_elapsed = self.stream_start.elapsed().as_secs_f64();
            if let Some(every) = next_stall
                && scan_elapsed >= every
            {
                next_stall = Some(every + self.config.faults.stall_every_s.unwrap_or(f64::MAX));
                stall_until =
                    Some(Instant::now() + Duration::from_secs_f64(self.config.faults.stall_for_s));
                self.with_stats(|s| s.stalls += 1);
            }
            let due = (scan_elapsed * self.samples_per_s) as u64;
            let count = due.saturating_sub(self.emitted).min(20_000) as usize;
            if count == 0 {
                continue;
            }
            let bytes = self.stream_bytes(count);
            self.emitted += count as u64;
            if let Some(until) = stall_until {
                if Instant::now() < until {
                    continue; // a stalled device: these samples are never sent
                }
                stall_until = None;
            }
            let bytes = self.apply_faults(bytes);
            let _ = write_all(&mut p.master, &bytes);
        }
    }

    /// Replies to one request (empty for requests without a reply).
    fn answer(&mut self, req: &Request) -> Vec<u8> {
        self.with_stats(|s| {
            s.requests += 1;
            if s.request_log.len() < 256 {
                s.request_log.push(req.name().to_string());
            }
        });
        let single = |t: u8, payload: &[u8]| {
            let mut out = Descriptor::single(t, payload.len() as u32)
                .encode()
                .to_vec();
            out.extend_from_slice(payload);
            out
        };
        match req.command {
            cmd::GET_INFO => single(ans::DEVINFO, &self.info.encode()),
            cmd::GET_HEALTH => single(
                ans::DEVHEALTH,
                &Health {
                    status: 0,
                    error_code: 0,
                }
                .encode(),
            ),
            cmd::GET_SAMPLERATE => {
                let us = |sps: f64| (1e6 / sps).round() as u16;
                let rate = SampleRate {
                    standard_us: us(self.modes[0].samples_per_s),
                    express_us: us(self.modes[1].samples_per_s),
                };
                single(ans::SAMPLE_RATE, &rate.encode())
            }
            cmd::GET_LIDAR_CONF => {
                let Some(t) = req.payload_u32(0) else {
                    return Vec::new();
                };
                let data = self.conf_data(t, req.payload_u16(4));
                single(ans::GET_LIDAR_CONF, &ConfReply::encode(t, &data))
            }
            cmd::GET_ACC_BOARD_FLAG => {
                let flag: u32 = if matches!(self.config.model, LidarModel::A2 | LidarModel::A3) {
                    1
                } else {
                    0
                };
                single(ans::ACC_BOARD_FLAG, &flag.to_le_bytes())
            }
            cmd::SET_MOTOR_PWM | cmd::HQ_MOTOR_SPEED_CTRL => {
                let on = req.payload_u16(0).is_some_and(|v| v > 0);
                self.with_stats(|s| s.motor_on = on);
                Vec::new()
            }
            cmd::STOP => {
                self.streaming = Streaming::Idle;
                Vec::new()
            }
            cmd::RESET => {
                self.streaming = Streaming::Idle;
                // A-series print a banner as they reboot: junk the host must survive.
                format!(
                    "RP LIDAR System.\r\nFirmware Ver {}.{:02} - rc0, HW Ver {}\r\nModel: {:02X}\r\n",
                    self.info.firmware_major, self.info.firmware_minor, self.info.hardware, self.info.model
                )
                .into_bytes()
            }
            cmd::SCAN | cmd::FORCE_SCAN => self.start(Streaming::Standard, 0),
            cmd::EXPRESS_SCAN => {
                let id = req.payload.first().copied().unwrap_or(0) as usize;
                // Mode 0 in an EXPRESS_SCAN is the legacy express request.
                let mode = if id == 0 { 1 } else { id };
                match self.modes.get(mode).map(|m| m.answer_type) {
                    Some(ans::CAPSULED) => self.start(Streaming::Express { new_scan: true }, mode),
                    Some(ans::DENSE_CAPSULED) => {
                        self.start(Streaming::Dense { new_scan: true }, mode)
                    }
                    Some(_) => self.start(Streaming::Standard, 0),
                    None => Vec::new(),
                }
            }
            _ => Vec::new(),
        }
    }

    fn conf_data(&self, t: u32, mode: Option<u16>) -> Vec<u8> {
        let m = mode.and_then(|m| self.modes.get(m as usize));
        let q8 = |v: f64| ((v * 256.0).round() as u32).to_le_bytes().to_vec();
        match (t, m) {
            (conf::SCAN_MODE_COUNT, _) => (self.modes.len() as u16).to_le_bytes().to_vec(),
            (conf::SCAN_MODE_TYPICAL, _) => self.typical.to_le_bytes().to_vec(),
            (conf::SCAN_MODE_US_PER_SAMPLE, Some(m)) => q8(1e6 / m.samples_per_s),
            (conf::SCAN_MODE_MAX_DISTANCE, Some(_)) => q8(self.spec.range_max_m),
            (conf::SCAN_MODE_ANS_TYPE, Some(m)) => vec![m.answer_type],
            (conf::SCAN_MODE_NAME, Some(m)) => {
                let mut v = m.name.as_bytes().to_vec();
                v.push(0);
                v
            }
            (conf::DESIRED_ROT_FREQ, _) => {
                let rpm = (self.spec.scan_rate_hz * 60.0).round() as u16;
                let mut v = rpm.to_le_bytes().to_vec();
                v.extend_from_slice(&660u16.to_le_bytes());
                v
            }
            (conf::MIN_ROT_FREQ, _) => 300u16.to_le_bytes().to_vec(),
            (conf::MAX_ROT_FREQ, _) => 900u16.to_le_bytes().to_vec(),
            _ => Vec::new(),
        }
    }

    fn start(&mut self, streaming: Streaming, mode: usize) -> Vec<u8> {
        self.streaming = streaming;
        self.samples_per_s = self.modes[mode].samples_per_s;
        self.stream_start = Instant::now();
        if let Some(m) = &self.config.mount {
            self.track_t0 = m.track.now_s();
        }
        self.emitted = 0;
        self.revolution.clear();
        self.rev_pos = 0;
        self.capsule_queue.clear();
        let d = match streaming {
            Streaming::Standard => Descriptor::looping(ans::MEASUREMENT, 5),
            Streaming::Express { .. } => Descriptor::looping(ans::CAPSULED, 84),
            Streaming::Dense { .. } => Descriptor::looping(ans::DENSE_CAPSULED, 84),
            Streaming::Idle => return Vec::new(),
        };
        d.encode().to_vec()
    }

    /// Simulates the next revolution at the current sample rate, in device order: clockwise
    /// from just past 0 degrees.
    fn next_revolution(&mut self) {
        if self.config.mount.is_some() {
            self.plan_revolution();
            return;
        }
        let mut spec = self.spec;
        spec.angular_step_deg = 360.0 * spec.scan_rate_hz / self.samples_per_s;
        let noise = spec.typical_noise;
        let scan = simulate_scan(
            &self.config.scene,
            &spec,
            &noise,
            &self.config.world_from_lidar,
            self.sim_time,
            &mut self.rng,
        );
        self.sim_time += scan.time_increment * scan.ranges.len() as f64;
        let quality_scale = self.quality_scale();
        self.revolution = (0..scan.ranges.len())
            .rev()
            .map(|i| {
                let q6 = clockwise_q6(scan.angle(i));
                let mm = (scan.ranges[i] as f64 * 1000.0).round().clamp(0.0, 16000.0) as u16;
                let q = (scan.intensities[i] as f64 * quality_scale)
                    .round()
                    .clamp(0.0, 63.0) as u8;
                (q6, mm, q)
            })
            .collect();
        self.revolution.sort_by_key(|s| s.0);
        for s in &self.revolution {
            self.weak.observe(s.1);
        }
        self.weak.end_revolution();
        for s in &mut self.revolution {
            if self
                .weak
                .lost(s.1, self.config.no_returns.share, &mut self.no_return_rng)
            {
                *s = (s.0, 0, 0);
            }
        }
        self.rev_pos = 0;
        self.with_stats(|s| s.revolutions += 1);
    }

    /// A revolution on a mount: angles now, ranges as each sample is sent.
    fn plan_revolution(&mut self) {
        let mut spec = self.spec;
        spec.angular_step_deg = 360.0 * spec.scan_rate_hz / self.samples_per_s;
        let plan = RevolutionPlan::new(&spec, &mut self.rng);
        let n = plan.count;
        // Device order: clockwise, the last ROS ray first.
        self.rev_angles = (0..n).map(|k| plan.angle(n - 1 - k)).collect();
        self.weak.end_revolution();
        self.revolution = self
            .rev_angles
            .iter()
            .map(|&a| (clockwise_q6(a), 0, 0))
            .collect();
        self.rev_pos = 0;
        self.with_stats(|s| s.revolutions += 1);
    }

    /// The range and quality of a mounted revolution's sample, cast at track time `t`.
    fn measure_mounted(&mut self, index: usize, t: f64) -> (u16, u8) {
        let Some(mount) = &self.config.mount else {
            return (0, 0);
        };
        let world_from_lidar = mount.track.world_from_base(t) * mount.base_from_lidar;
        let noise = self.spec.typical_noise;
        let (r, intensity) = measure_ray(
            &self.config.scene,
            &self.spec,
            &noise,
            &world_from_lidar,
            self.rev_angles[index],
            &mut self.rng,
        );
        let mm = (r as f64 * 1000.0).round().clamp(0.0, 16000.0) as u16;
        let q = (intensity as f64 * self.quality_scale())
            .round()
            .clamp(0.0, 63.0) as u8;
        self.weak.observe(mm);
        if self
            .weak
            .lost(mm, self.config.no_returns.share, &mut self.no_return_rng)
        {
            return (0, 0);
        }
        (mm, q)
    }

    fn quality_scale(&self) -> f64 {
        // A-series standard nodes report qualities up to 15 (reference section 1.5).
        if matches!(self.config.model, LidarModel::S1) {
            1.0
        } else {
            15.0 / 47.0
        }
    }

    /// The next sample to send; `index` counts samples since the stream started.
    fn next_sample(&mut self, index: u64) -> ((u16, u16, u8), bool) {
        if self.rev_pos >= self.revolution.len() {
            self.next_revolution();
        }
        if self.config.mount.is_some() {
            let t = self.track_t0 + index as f64 / self.samples_per_s;
            let (mm, q) = self.measure_mounted(self.rev_pos, t);
            self.revolution[self.rev_pos].1 = mm;
            self.revolution[self.rev_pos].2 = q;
        }
        let s = self.revolution[self.rev_pos];
        let first = self.rev_pos == 0;
        self.rev_pos += 1;
        (s, first)
    }

    fn stream_bytes(&mut self, count: usize) -> Vec<u8> {
        let mut out = Vec::with_capacity(count * 5);
        let per_capsule = match self.streaming {
            Streaming::Express { .. } => 32,
            Streaming::Dense { .. } => 40,
            _ => 0,
        };
        for i in 0..count {
            let (s, first) = self.next_sample(self.emitted + i as u64);
            if per_capsule == 0 {
                let (angle, quality) = if s.1 == 0 {
                    self.no_return_field(s.0)
                } else {
                    (s.0, s.2)
                };
                out.extend(encode_node(angle, s.1 * 4, quality, first));
                continue;
            }
            self.capsule_queue.push(s);
            if self.capsule_queue.len() == per_capsule {
                let start = self.capsule_queue[0].0;
                match &mut self.streaming {
                    Streaming::Express { new_scan } => {
                        let samples: [(u16, u8); 32] =
                            std::array::from_fn(|i| (self.capsule_queue[i].1, 0));
                        out.extend(encode_express_capsule(start, *new_scan, &samples));
                        *new_scan = false;
                    }
                    Streaming::Dense { new_scan } => {
                        let d: [u16; 40] = std::array::from_fn(|i| self.capsule_queue[i].1);
                        out.extend(encode_dense_capsule(start, *new_scan, &d));
                        *new_scan = false;
                    }
                    _ => {}
                }
                self.capsule_queue.clear();
            }
        }
        self.with_stats(|st| st.samples_sent += count as u64);
        out
    }

    /// The angle field (Q6) and quality a standard node with no return at `angle_q6` carries.
    fn no_return_field(&mut self, angle_q6: u16) -> (u16, u8) {
        if self.config.no_returns.angles == NoReturnAngles::Exact {
            return (angle_q6, 0);
        }
        let rng = &mut self.no_return_rng;
        let magnitude = if rng.random_range(0..4) < 3 {
            rng.random_range(2.0..40.0)
        } else {
            rng.random_range(0.0..1.0)
        };
        let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
        let field = (angle_q6 as f64 + sign * magnitude * 64.0).rem_euclid(360.0 * 64.0);
        let quality = if rng.random_range(0..8) == 0 {
            rng.random_range(1..=3)
        } else {
            0
        };
        ((field.round() as u32 % (360 * 64)) as u16, quality)
    }

    fn apply_faults(&mut self, bytes: Vec<u8>) -> Vec<u8> {
        let (out, counts) = self.config.faults.corrupt(bytes, &mut self.rng);
        if counts.junk_bytes + counts.dropped_bytes > 0 {
            self.with_stats(|s| {
                s.junk_bytes += counts.junk_bytes;
                s.dropped_bytes += counts.dropped_bytes;
            });
        }
        out
    }
}

/// What the room gave the last revolution, to make up the no-return share (see [`NoReturns`]).
#[derive(Debug, Clone, Default)]
struct WeakReturns {
    /// Of the last revolution: share of rays with no return, mean range of the others (mm).
    last_share: f64,
    last_mean_mm: f64,
    /// Of the current one: rays, rays with no return, sum of ranges.
    rays: u64,
    zeros: u64,
    sum_mm: f64,
}

impl WeakReturns {
    fn observe(&mut self, mm: u16) {
        self.rays += 1;
        if mm == 0 {
            self.zeros += 1;
        } else {
            self.sum_mm += mm as f64;
        }
    }

    fn end_revolution(&mut self) {
        if self.rays > self.zeros {
            self.last_share = self.zeros as f64 / self.rays as f64;
            self.last_mean_mm = self.sum_mm / (self.rays - self.zeros) as f64;
        }
        (self.rays, self.zeros, self.sum_mm) = (0, 0, 0.0);
    }

    /// Whether a return at `mm` is lost so that `share` of all rays have none: the share of
    /// returns to lose, each in proportion to its range (a first revolution, with nothing
    /// measured yet, loses them evenly).
    fn lost(&self, mm: u16, share: f64, rng: &mut ChaCha8Rng) -> bool {
        if mm == 0 || share <= self.last_share {
            return false;
        }
        let lose = (share - self.last_share) / (1.0 - self.last_share);
        let weight = if self.last_mean_mm > 0.0 {
            mm as f64 / self.last_mean_mm
        } else {
            1.0
        };
        rng.random::<f64>() < (lose * weight).min(1.0)
    }
}

/// The device's clockwise angle (Q6 degrees) of a ROS angle.
fn clockwise_q6(ros_angle: f64) -> u16 {
    let clockwise = (std::f64::consts::PI - ros_angle).rem_euclid(std::f64::consts::TAU);
    ((clockwise.to_degrees() * 64.0).round() as u32 % (360 * 64)) as u16
}
