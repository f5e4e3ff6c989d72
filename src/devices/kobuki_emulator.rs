//! A Kobuki base on a pseudo-terminal: streams feedback at 50 Hz (basic sensor data, docking
//! IR, inertial, cliff, current, raw gyro, general-purpose input), answers request-extra with
//! its versions and unique id and get-gain with its gains, and follows base-control commands
//! with simulated wheels: acceleration-limited, with speed noise, and slip (wheel travel the
//! ground does not take). Its true path goes to a [`RobotTrack`] that LiDAR and camera
//! emulators of the same world read. Faults as the LiDAR emulator's: junk, dropped bytes,
//! stalls, hang-ups.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::devices::pty::{Faults, Pty, write_all};
use crate::kobuki::limits::VelocityLimits;
use crate::kobuki::protocol::{
    BasicSensorData, Command, ControllerGains, Feedback, FrameDecoder, FrameStats, InertialData,
    Version, decode_commands, encode_feedback, request, wheel_speeds,
};
use crate::sim::live::{RobotTrack, TrackPoint};

/// Physics step of the simulated wheels.
const PHYSICS_STEP_S: f64 = 0.002;

/// How the simulated base moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WheelModel {
    pub wheel_base_m: f64,
    pub ticks_per_metre: f64,
    /// Each wheel's speed changes by at most this much per second.
    pub max_accel_m_s2: f64,
    /// Relative standard deviation of each wheel's speed, per physics step (white).
    pub speed_noise: f64,
    /// Fraction of each wheel's travel that the ground does not take (0: no slip).
    pub slip: f64,
    /// Standard deviation of the gyro's heading, degrees (white, on top of the truth).
    pub gyro_noise_deg: f64,
}

impl Default for WheelModel {
    fn default() -> Self {
        WheelModel {
            wheel_base_m: 0.230,
            ticks_per_metre: 11724.41658,
            max_accel_m_s2: 1.0,
            speed_noise: 0.01,
            slip: 0.0,
            gyro_noise_deg: 0.02,
        }
    }
}

/// What the emulator is.
#[derive(Debug, Clone)]
pub struct KobukiEmulatorConfig {
    pub link: PathBuf,
    pub hardware: Version,
    pub firmware: Version,
    pub udid: [u32; 3],
    pub wheels: WheelModel,
    /// Battery voltage, tenths of a volt.
    pub battery_dv: u8,
    pub feedback_hz: f64,
    pub seed: u64,
    pub faults: Faults,
    /// The world's robot track; a new one at the origin when `None`.
    pub track: Option<RobotTrack>,
    /// The fastest the wheels follow a base-control command: a faster one is driven at the
    /// limits, as a base's firmware would hold it (the rig's `[base]` limits).
    pub limits: VelocityLimits,
    /// Simulated time runs this many times faster than the wall clock (frames, wheels and the
    /// firmware clock alike), for tests of long paths. Only for a base alone: the track's
    /// readers keep the wall clock.
    pub time_scale: f64,
}

impl KobukiEmulatorConfig {
    pub fn new(link: impl Into<PathBuf>) -> Self {
        KobukiEmulatorConfig {
            link: link.into(),
            hardware: Version {
                major: 1,
                minor: 0,
                patch: 4,
            },
            firmware: Version {
                major: 1,
                minor: 2,
                patch: 0,
            },
            udid: [0x4B4F_4255, 0x454D_5530, 0x0000_0001],
            wheels: WheelModel::default(),
            battery_dv: 163,
            feedback_hz: 50.0,
            seed: 1,
            faults: Faults::default(),
            track: None,
            limits: VelocityLimits::default(),
            time_scale: 1.0,
        }
    }
}

/// Counts of what the emulator did, shared with its handle.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct KobukiEmulatorStats {
    pub frames_sent: u64,
    /// Command sub-payloads received, by kind.
    pub base_control: u64,
    /// Base-control commands beyond the limits, driven at the limits instead.
    pub base_control_clamped: u64,
    pub request_extra: u64,
    pub sounds: u64,
    pub other_commands: u64,
    /// The host's frames decoded, and what could not be.
    pub host_frames: FrameStats,
    pub junk_bytes: u64,
    pub dropped_bytes: u64,
    pub stalls: u64,
    pub hangups: u64,
    /// The last base-control command: speed mm/s, radius mm.
    pub last_command: (i16, i16),
    /// True path length (the ground's travel of the base's centre), metres.
    pub true_distance_m: f64,
}

/// A running emulator. Dropping it stops the thread and removes the link.
pub struct KobukiEmulatorHandle {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    stats: Arc<Mutex<KobukiEmulatorStats>>,
    track: RobotTrack,
    link: PathBuf,
}

impl KobukiEmulatorHandle {
    pub fn link(&self) -> &Path {
        &self.link
    }

    pub fn stats(&self) -> KobukiEmulatorStats {
        self.stats.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// The true path the emulator drives.
    pub fn track(&self) -> &RobotTrack {
        &self.track
    }

    /// Stops the emulator and waits for its thread.
    pub fn stop(mut self) -> KobukiEmulatorStats {
        self.shutdown();
        self.stats()
    }

    /// Whether the emulator's thread has ended (it runs until stopped, unless it failed).
    pub fn is_finished(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Stops the emulator; its counts, or the message of the panic that ended its thread.
    pub fn finish(mut self) -> Result<KobukiEmulatorStats, String> {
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

impl Drop for KobukiEmulatorHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Starts an emulator; returns once the link points at its pseudo-terminal.
pub fn spawn(config: KobukiEmulatorConfig) -> std::io::Result<KobukiEmulatorHandle> {
    let stop = Arc::new(AtomicBool::new(false));
    let stats = Arc::new(Mutex::new(KobukiEmulatorStats::default()));
    config.faults.check()?;
    let pty = Pty::open(&config.link, Duration::from_millis(1))?;
    let link = config.link.clone();
    let track = config
        .track
        .clone()
        .unwrap_or_else(|| RobotTrack::new((0.0, 0.0, 0.0)));
    let thread = {
        let stop = stop.clone();
        let stats = stats.clone();
        let track = track.clone();
        std::thread::Builder::new()
            .name(format!("kobuki-emulator {}", link.display()))
            .spawn(move || Base::new(config, track, stats).run(pty, &stop))?
    };
    Ok(KobukiEmulatorHandle {
        stop,
        thread: Some(thread),
        stats,
        track,
        link,
    })
}

/// The simulated base.
struct Base {
    config: KobukiEmulatorConfig,
    track: RobotTrack,
    stats: Arc<Mutex<KobukiEmulatorStats>>,
    rng: ChaCha8Rng,
    decoder: FrameDecoder,
    /// Wheel speeds the last command asks for, and the current ones (m/s).
    target: (f64, f64),
    speed: (f64, f64),
    /// Each wheel's travel as the encoder counts it (metres), and the true pose.
    wheel_travel: (f64, f64),
    pose: (f64, f64, f64),
    yaw_rate: f64,
    /// Simulated time (seconds since the track's epoch).
    sim_t: f64,
    /// Extra sub-payloads owed to the host (answers to requests), sent with the next frame.
    owed: Vec<Feedback>,
    gains: ControllerGains,
    gyro_frame: u8,
    /// The true heading the gyro reads as zero (where the base was powered on).
    gyro_zero: f64,
}

impl Base {
    fn new(
        config: KobukiEmulatorConfig,
        track: RobotTrack,
        stats: Arc<Mutex<KobukiEmulatorStats>>,
    ) -> Self {
        let start = track.latest();
        let sim_t = track.now_s() * config.time_scale;
        Base {
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            config,
            stats,
            decoder: FrameDecoder::new(),
            target: (0.0, 0.0),
            speed: (0.0, 0.0),
            // Counters start away from zero, as a base that has driven before.
            wheel_travel: (1.3, 4.7),
            pose: (start.x_m, start.y_m, start.yaw_rad),
            yaw_rate: 0.0,
            sim_t,
            track,
            owed: Vec::new(),
            gains: ControllerGains {
                kind: 0,
                p: 100_000,
                i: 100,
                d: 2_000,
            },
            gyro_frame: 0,
            gyro_zero: start.yaw_rad,
        }
    }

    fn with_stats(&self, f: impl FnOnce(&mut KobukiEmulatorStats)) {
        if let Ok(mut s) = self.stats.lock() {
            f(&mut s);
        }
    }

    fn run(&mut self, first: Pty, stop: &AtomicBool) {
        let mut pty = Some(first);
        let started = self.sim_t;
        let faults = self.config.faults.clone();
        let mut next_hangup = faults.hangup_every_s;
        let mut next_stall = faults.stall_every_s;
        let mut stall_until = f64::NEG_INFINITY;
        let mut down_until = f64::NEG_INFINITY;
        let period = 1.0 / self.config.feedback_hz;
        let mut next_frame = self.sim_t;
        // Faults are timed in simulated seconds too.
        let clock = |base: &Base| base.track.now_s() * base.config.time_scale;
        let mut buf = [0u8; 256];
        while !stop.load(Ordering::SeqCst) {
            let now = self.track.now_s() * self.config.time_scale;
            // The wheels up to the next frame's time first, so that the frame's counters and
            // its timestamp agree (the firmware samples its counters on its 20 ms tick).
            self.advance(now.min(next_frame));
            let elapsed = clock(self) - started;
            if let Some(at) = next_hangup
                && elapsed >= at
            {
                // The base vanishes (its link too); the wheels stop as a base whose host went
                // away does, and it comes back after `down_for_s`.
                drop(pty.take());
                self.target = (0.0, 0.0);
                self.decoder = FrameDecoder::new();
                self.with_stats(|s| s.hangups += 1);
                down_until = elapsed + faults.down_for_s;
                next_hangup = Some(at + faults.hangup_every_s.unwrap_or(f64::MAX));
            }
            if pty.is_none() {
                if elapsed < down_until {
                    std::thread::sleep(Duration::from_millis(2));
                    continue;
                }
                match Pty::open(&self.config.link, Duration::from_millis(1)) {
                    Ok(p) => pty = Some(p),
                    Err(e) => {
                        ::log::error!(
                            "kobuki emulator: cannot reopen {}: {e}",
                            self.config.link.display()
                        );
                        return;
                    }
                }
            }
            let Some(p) = pty.as_mut() else { return };
            // Commands from the host (the read waits up to 1 ms: the loop's pace).
            if let Ok(n) = p.master.read(&mut buf)
                && n > 0
            {
                let mut payloads = Vec::new();
                self.decoder.push(&buf[..n], &mut payloads);
                for payload in payloads {
                    let mut sub = FrameStats::default();
                    for c in decode_commands(&payload, &mut sub) {
                        self.obey(c);
                    }
                    let host = self.decoder.stats;
                    self.with_stats(|s| {
                        s.host_frames = host;
                        s.host_frames.skipped_subpayloads += sub.skipped_subpayloads;
                        s.host_frames.truncated_payloads += sub.truncated_payloads;
                    });
                }
            }
            if now < next_frame {
                continue;
            }
            let frame_time = next_frame;
            next_frame += period;
            while next_frame < now {
                // Starved of CPU: skip the frames missed rather than bursting them, on the
                // firmware's 20 ms grid.
                next_frame += period;
            }
            if let Some(every) = next_stall
                && elapsed >= every
            {
                next_stall = Some(every + faults.stall_every_s.unwrap_or(f64::MAX));
                stall_until = elapsed + faults.stall_for_s;
                self.with_stats(|s| s.stalls += 1);
            }
            let frame = self.feedback_frame(frame_time);
            self.advance(now);
            if elapsed < stall_until {
                continue; // a base that stopped answering: the frame is never sent
            }
            let (bytes, counts) = faults.corrupt(frame, &mut self.rng);
            self.with_stats(|s| {
                s.frames_sent += 1;
                s.junk_bytes += counts.junk_bytes;
                s.dropped_bytes += counts.dropped_bytes;
            });
            let _ = write_all(&mut p.master, &bytes);
        }
    }

    fn obey(&mut self, c: Command) {
        match c {
            Command::BaseControl {
                speed_mm_s,
                radius_mm,
            } => {
                let b = self.config.wheels.wheel_base_m;
                let (target, clamped) = self
                    .config
                    .limits
                    .clamp_wheels(wheel_speeds(speed_mm_s, radius_mm, b), b);
                self.target = target;
                self.with_stats(|s| {
                    s.base_control += 1;
                    s.base_control_clamped += clamped as u64;
                    s.last_command = (speed_mm_s, radius_mm);
                });
            }
            Command::RequestExtra(flags) => {
                if flags & request::HARDWARE_VERSION != 0 {
                    self.owed
                        .push(Feedback::HardwareVersion(self.config.hardware));
                }
                if flags & request::FIRMWARE_VERSION != 0 {
                    self.owed
                        .push(Feedback::FirmwareVersion(self.config.firmware));
                }
                if flags & request::UDID != 0 {
                    self.owed.push(Feedback::Udid(self.config.udid));
                }
                self.with_stats(|s| s.request_extra += 1);
            }
            Command::GetControllerGain => {
                self.owed.push(Feedback::ControllerInfo(self.gains));
                self.with_stats(|s| s.other_commands += 1);
            }
            Command::SetControllerGain(g) => {
                self.gains = g;
                self.with_stats(|s| s.other_commands += 1);
            }
            Command::Sound { .. } | Command::SoundSequence(_) => self.with_stats(|s| s.sounds += 1),
            Command::GpOutput(_) => self.with_stats(|s| s.other_commands += 1),
        }
    }

    /// Runs the wheels up to time `t`, writing the true path to the track.
    fn advance(&mut self, t: f64) {
        let m = self.config.wheels;
        let normal = Normal::new(0.0, 1.0).expect("unit normal");
        let mut moved = 0.0;
        while self.sim_t + PHYSICS_STEP_S <= t {
            let dt = PHYSICS_STEP_S;
            let max_dv = m.max_accel_m_s2 * dt;
            let approach = |cur: f64, target: f64| cur + (target - cur).clamp(-max_dv, max_dv);
            self.speed = (
                approach(self.speed.0, self.target.0),
                approach(self.speed.1, self.target.1),
            );
            let noisy =
                |v: f64, rng: &mut ChaCha8Rng| v * (1.0 + m.speed_noise * normal.sample(rng));
            let (vl, vr) = (
                noisy(self.speed.0, &mut self.rng),
                noisy(self.speed.1, &mut self.rng),
            );
            // The encoders count the wheels' turning; the ground takes (1 - slip) of it.
            self.wheel_travel.0 += vl * dt;
            self.wheel_travel.1 += vr * dt;
            let (gl, gr) = (vl * dt * (1.0 - m.slip), vr * dt * (1.0 - m.slip));
            let ds = 0.5 * (gl + gr);
            let dyaw = (gr - gl) / m.wheel_base_m;
            // Exact for a constant-curvature step.
            let (x, y, yaw) = self.pose;
            let (dx, dy) = if dyaw.abs() < 1e-9 {
                (ds * yaw.cos(), ds * yaw.sin())
            } else {
                let r = ds / dyaw;
                (
                    r * ((yaw + dyaw).sin() - yaw.sin()),
                    -r * ((yaw + dyaw).cos() - yaw.cos()),
                )
            };
            self.pose = (x + dx, y + dy, yaw + dyaw);
            self.yaw_rate = dyaw / dt;
            moved += ds.abs();
            self.sim_t += dt;
            self.track.push(TrackPoint {
                t_s: self.sim_t,
                x_m: self.pose.0,
                y_m: self.pose.1,
                yaw_rad: self.pose.2,
                v_m_s: ds / dt,
                w_rad_s: self.yaw_rate,
            });
        }
        if moved > 0.0 {
            self.with_stats(|s| s.true_distance_m += moved);
        }
    }

    fn feedback_frame(&mut self, t: f64) -> Vec<u8> {
        let m = self.config.wheels;
        let ticks =
            |travel: f64| ((travel * m.ticks_per_metre).floor() as i64).rem_euclid(65536) as u16;
        let normal = Normal::new(0.0, 1.0).expect("unit normal");
        let pwm = |v: f64| (v * 100.0 / 0.7).round().clamp(-100.0, 100.0) as i8;
        let basic = BasicSensorData {
            timestamp_ms: ((t * 1000.0).round() as i64).rem_euclid(65536) as u16,
            left_encoder: ticks(self.wheel_travel.0),
            right_encoder: ticks(self.wheel_travel.1),
            left_pwm: pwm(self.speed.0),
            right_pwm: pwm(self.speed.1),
            battery_dv: self.config.battery_dv,
            ..Default::default()
        };
        // The gyro's heading, in [-180, 180) hundredths of a degree, zero where the base was
        // powered on.
        let heading_deg = (self.pose.2 - self.gyro_zero).to_degrees()
            + m.gyro_noise_deg * normal.sample(&mut self.rng);
        let cdeg = ((heading_deg * 100.0).round() as i64 + 18000).rem_euclid(36000) - 18000;
        let rate_cdeg = (self.yaw_rate.to_degrees() * 100.0)
            .round()
            .clamp(i16::MIN as f64, i16::MAX as f64) as i16;
        // Raw gyro at 0.00875 deg/s per digit, axes rotated: z is the yaw rate.
        let raw_z = (self.yaw_rate.to_degrees() / 0.00875)
            .round()
            .clamp(i16::MIN as f64, i16::MAX as f64) as i16;
        self.gyro_frame = self.gyro_frame.wrapping_add(1);
        let current = |v: f64| (v.abs() * 40.0).round().min(255.0) as u8;
        let mut items = vec![
            Feedback::BasicSensor(basic),
            Feedback::DockingIr([0, 0, 0]),
            Feedback::Inertial(InertialData {
                angle_cdeg: cdeg as i16,
                angle_rate_cdeg_s: rate_cdeg,
            }),
            Feedback::Cliff([2100, 2080, 2120]),
            Feedback::Current([current(self.speed.0), current(self.speed.1)]),
            Feedback::RawGyro {
                frame_id: self.gyro_frame,
                samples: vec![[0, 0, raw_z], [0, 0, raw_z]],
            },
            Feedback::GpInput {
                digital: 0,
                analog: [0; 4],
            },
        ];
        items.append(&mut self.owed);
        encode_feedback(&items)
    }
}
