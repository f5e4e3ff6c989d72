//! Kobuki base driver over a serial port: feedback frames time-stamped on arrival, odometry,
//! velocity commands, versions and unique id, and reconnection when the base goes away and
//! comes back.
//!
//! The protocol is [`crate::kobuki`] (no I/O there); this file moves bytes and keeps time.
//! One thread owns the base; the caller pulls odometry with [`Kobuki::next_odometry`] and
//! sends velocities with [`Kobuki::set_velocity`].

use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serialport::SerialPort;

use crate::devices::{is_gone, now_s};
use crate::kobuki::limits::VelocityLimits;
use crate::kobuki::odometry::{OdomEstimate, Odometry, OdometryConfig};
use crate::kobuki::protocol::{
    BasicSensorData, Command, ControllerGains, Feedback, FrameDecoder, FrameStats, InertialData,
    Version, base_control, decode_feedback, encode_commands, request,
};

/// Read slice: how long one `read` may block.
const READ_SLICE: Duration = Duration::from_millis(10);
/// The base streams at 50 Hz: this long without a frame means it stopped answering.
pub const FEEDBACK_TIMEOUT: Duration = Duration::from_millis(500);
/// Requests (versions, gains) wait this long for their answer, re-sent every 200 ms.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(1);

/// How to reach the base.
#[derive(Debug, Clone)]
pub struct KobukiConfig {
    pub port: String,
    pub baud: u32,
    pub odometry: OdometryConfig,
    /// Time from a frame leaving the base to its bytes being readable here, besides the line
    /// itself: the FTDI chip's latency timer (1 ms with the Kobuki's udev rule).
    pub latency_s: f64,
    /// How long to keep trying to reconnect before giving up.
    pub reconnect_timeout: Duration,
    /// The longest wait for one feedback frame, every reconnection on the way counted in:
    /// past it [`KobukiError::GaveUp`]. Without it a base that hangs up every fraction of a
    /// second is reconnected for ever. `None`: no limit.
    pub wait_limit: Option<Duration>,
    /// The fastest [`Kobuki::set_velocity`] drives (the rig's `[base]` limits).
    pub limits: VelocityLimits,
}

impl KobukiConfig {
    pub fn new(port: impl Into<String>) -> Self {
        KobukiConfig {
            port: port.into(),
            baud: 115_200,
            odometry: OdometryConfig::kobuki(),
            latency_s: 0.001,
            reconnect_timeout: Duration::from_secs(30),
            wait_limit: Some(Duration::from_secs(30)),
            limits: VelocityLimits::default(),
        }
    }
}

/// What can go wrong talking to the base.
#[derive(Debug, thiserror::Error)]
pub enum KobukiError {
    #[error("cannot open {port}: {source}")]
    Open {
        port: String,
        source: serialport::Error,
    },
    #[error(
        "{port}: no feedback within {timeout_ms} ms (is it a Kobuki, powered on, at {baud} baud? {skipped} bytes came that were not Kobuki frames)"
    )]
    NoFeedback {
        port: String,
        timeout_ms: u128,
        baud: u32,
        skipped: u64,
    },
    #[error("{port}: the base stopped answering ({silent_ms} ms without a frame)")]
    Silent { port: String, silent_ms: u128 },
    #[error("{port}: no answer to {request} within {timeout_ms} ms")]
    NoAnswer {
        port: String,
        request: &'static str,
        timeout_ms: u128,
    },
    #[error("{port}: the base went away ({source})")]
    Gone {
        port: String,
        source: std::io::Error,
    },
    #[error("{port}: the base did not come back within {seconds} s")]
    NotBack { port: String, seconds: u64 },
    #[error(
        "{port}: gave up waiting for a feedback frame after {seconds:.1} s: the base went away {drop_outs} times and came back {reconnects} times meanwhile"
    )]
    GaveUp {
        port: String,
        seconds: f64,
        drop_outs: u64,
        reconnects: u64,
    },
    #[error("{port}: interrupted while waiting for the base")]
    Interrupted { port: String },
}

/// The base's identity (answers to request-extra).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct BaseInfo {
    pub hardware: Version,
    pub firmware: Version,
    pub udid: [u32; 3],
}

impl BaseInfo {
    /// The unique id as kobuki_driver prints it: three words in hex, dash-separated.
    pub fn udid_hex(&self) -> String {
        format!(
            "{:08X}-{:08X}-{:08X}",
            self.udid[0], self.udid[1], self.udid[2]
        )
    }
}

/// One feedback frame, decoded, with its host time.
#[derive(Debug, Clone)]
pub struct FeedbackFrame {
    /// Host time (seconds since the Unix epoch) the base sent the frame: its arrival less the
    /// line and the latency, smoothed with the firmware clock.
    pub stamp_s: f64,
    pub items: Vec<Feedback>,
}

impl FeedbackFrame {
    pub fn basic(&self) -> Option<&BasicSensorData> {
        self.items.iter().find_map(|f| match f {
            Feedback::BasicSensor(b) => Some(b),
            _ => None,
        })
    }

    pub fn inertial(&self) -> Option<&InertialData> {
        self.items.iter().find_map(|f| match f {
            Feedback::Inertial(i) => Some(i),
            _ => None,
        })
    }
}

/// The odometry after one frame.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct OdomReading {
    /// Host time the frame was sent (seconds since the Unix epoch).
    pub stamp_s: f64,
    pub odom: OdomEstimate,
    pub basic: BasicSensorData,
    pub inertial: Option<InertialData>,
}

/// Counters a long run reports.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct KobukiStats {
    pub frames: u64,
    /// Frame decoder counts, summed over every connection.
    pub decode: FrameStats,
    pub reconnects: u64,
    /// Times the base fell silent for longer than [`FEEDBACK_TIMEOUT`].
    pub silences: u64,
    /// Reconnections after which the odometry started over from the last pose (the base's
    /// counters had restarted).
    pub odometry_restarts: u64,
    pub commands_sent: u64,
    /// Velocity commands brought within the base's limits.
    pub velocity_clamped: u64,
}

/// Maps the firmware's millisecond clock to host time. Every frame's arrival is its send time
/// plus a delay that is never negative (the line, the USB chip, the scheduler); the smallest
/// `arrival - firmware_time` over the last few seconds is the offset with the least delay, so
/// stamps keep the firmware's regular 20 ms spacing instead of the host's read jitter.
#[derive(Debug, Clone, Default)]
struct ClockSync {
    last_ms: Option<u16>,
    firmware_s: f64,
    /// Recent (firmware time, offset) pairs.
    offsets: VecDeque<(f64, f64)>,
}

/// How long an offset is trusted: the two clocks drift apart by tens of parts per million.
const CLOCK_WINDOW_S: f64 = 5.0;

impl ClockSync {
    fn stamp(&mut self, timestamp_ms: u16, sent_s: f64) -> f64 {
        if let Some(last) = self.last_ms {
            self.firmware_s += timestamp_ms.wrapping_sub(last) as f64 / 1000.0;
        }
        self.last_ms = Some(timestamp_ms);
        let f = self.firmware_s;
        let offset = sent_s - f;
        // Keep a monotone deque of minima (a sliding-window minimum).
        while self.offsets.back().is_some_and(|&(_, o)| o >= offset) {
            self.offsets.pop_back();
        }
        self.offsets.push_back((f, offset));
        while self
            .offsets
            .front()
            .is_some_and(|&(t, _)| t < f - CLOCK_WINDOW_S)
        {
            self.offsets.pop_front();
        }
        f + self.offsets.front().map_or(offset, |&(_, o)| o)
    }
}

impl std::ops::Add for KobukiStats {
    type Output = KobukiStats;
    /// Counts of two drivers of one base (before and after it was opened again).
    fn add(self, b: KobukiStats) -> KobukiStats {
        KobukiStats {
            frames: self.frames + b.frames,
            decode: self.decode + b.decode,
            reconnects: self.reconnects + b.reconnects,
            silences: self.silences + b.silences,
            odometry_restarts: self.odometry_restarts + b.odometry_restarts,
            commands_sent: self.commands_sent + b.commands_sent,
            velocity_clamped: self.velocity_clamped + b.velocity_clamped,
        }
    }
}

/// A connected Kobuki.
pub struct Kobuki {
    config: KobukiConfig,
    port: Box<dyn SerialPort>,
    decoder: FrameDecoder,
    past_decode: FrameStats,
    frames: VecDeque<FeedbackFrame>,
    odometry: Odometry,
    clock: ClockSync,
    stats: KobukiStats,
    last_frame: Instant,
    /// Host time of the last frame, and its firmware timestamp (to tell a base that kept
    /// running from one that restarted, after a reconnection).
    last_seen: Option<(f64, u16)>,
    interrupt: Option<Arc<AtomicBool>>,
    /// The last frame's items that are not odometry (versions, gains), for requests.
    extras: Vec<Feedback>,
    /// The wait for a frame in progress: its start, its end ([`KobukiConfig::wait_limit`]),
    /// and the drop-out and reconnection counts when it began.
    wait: Option<(Instant, Instant, u64, u64)>,
    /// Times the base went away (counted when noticed, whether or not it came back).
    drop_outs: u64,
    /// The last velocity request warned about as clamped (bits of v and w).
    last_clamp_warned: Option<(u64, u64)>,
}

fn open_port(config: &KobukiConfig) -> Result<Box<dyn SerialPort>, KobukiError> {
    serialport::new(&config.port, config.baud)
        .timeout(READ_SLICE)
        .open()
        .map_err(|source| KobukiError::Open {
            port: config.port.clone(),
            source,
        })
}

impl Kobuki {
    /// Opens the port and waits for the first feedback frame.
    pub fn connect(config: KobukiConfig) -> Result<Kobuki, KobukiError> {
        let port = open_port(&config)?;
        let odometry = Odometry::new(config.odometry);
        let mut base = Kobuki {
            config,
            port,
            decoder: FrameDecoder::new(),
            past_decode: FrameStats::default(),
            frames: VecDeque::new(),
            odometry,
            clock: ClockSync::default(),
            stats: KobukiStats::default(),
            last_frame: Instant::now(),
            last_seen: None,
            interrupt: None,
            extras: Vec::new(),
            wait: None,
            drop_outs: 0,
            last_clamp_warned: None,
        };
        base.await_feedback()?;
        Ok(base)
    }

    fn await_feedback(&mut self) -> Result<(), KobukiError> {
        let start = Instant::now();
        let timeout = FEEDBACK_TIMEOUT * 2;
        while self.frames.is_empty() {
            if start.elapsed() > timeout {
                return Err(KobukiError::NoFeedback {
                    port: self.config.port.clone(),
                    timeout_ms: timeout.as_millis(),
                    baud: self.config.baud,
                    skipped: self.decoder.stats.skipped_bytes,
                });
            }
            self.pump()?;
        }
        Ok(())
    }

    /// Set by the owner to stop waiting (a reconnection in progress gives up at once).
    pub fn set_interrupt(&mut self, flag: Arc<AtomicBool>) {
        self.interrupt = Some(flag);
    }

    fn interrupted(&self) -> bool {
        self.interrupt
            .as_ref()
            .is_some_and(|f| f.load(Ordering::SeqCst))
    }

    pub fn port_name(&self) -> &str {
        &self.config.port
    }

    pub fn config(&self) -> &KobukiConfig {
        &self.config
    }

    pub fn stats(&self) -> KobukiStats {
        let mut s = self.stats;
        s.decode = self.past_decode + self.decoder.stats;
        s
    }

    /// The odometry as it stands.
    pub fn odometry(&self) -> OdomEstimate {
        self.odometry.estimate()
    }

    /// Reads what is there (up to one read slice) and decodes it. `Ok(false)`: nothing came.
    fn pump(&mut self) -> Result<bool, KobukiError> {
        let mut buf = [0u8; 1024];
        match self.port.read(&mut buf) {
            Ok(0) => Err(KobukiError::Gone {
                port: self.config.port.clone(),
                source: std::io::Error::new(ErrorKind::UnexpectedEof, "read returned 0 bytes"),
            }),
            Ok(n) => {
                let arrival = now_s();
                let mut payloads = Vec::new();
                let mut ends = Vec::new();
                // Push byte runs frame by frame to know where each frame ended in the read.
                for (i, b) in buf[..n].iter().enumerate() {
                    let before = payloads.len();
                    self.decoder.push(std::slice::from_ref(b), &mut payloads);
                    if payloads.len() > before {
                        ends.push(i);
                    }
                }
                let byte_s = 10.0 / self.config.baud as f64;
                for (payload, end) in payloads.into_iter().zip(ends) {
                    let mut sub = FrameStats::default();
                    let items = decode_feedback(&payload, &mut sub);
                    self.decoder.stats.skipped_subpayloads += sub.skipped_subpayloads;
                    self.decoder.stats.truncated_payloads += sub.truncated_payloads;
                    // The frame's last byte arrived `n - 1 - end` bytes before the read's last;
                    // it began leaving the base a whole frame earlier.
                    let frame_bytes = payload.len() as f64 + 4.0;
                    let sent = arrival
                        - self.config.latency_s
                        - ((n - 1 - end) as f64 + frame_bytes) * byte_s;
                    let stamp_s = match items.iter().find_map(|f| match f {
                        Feedback::BasicSensor(b) => Some(b.timestamp_ms),
                        _ => None,
                    }) {
                        Some(ms) => self.clock.stamp(ms, sent),
                        None => sent,
                    };
                    self.stats.frames += 1;
                    self.last_frame = Instant::now();
                    self.frames.push_back(FeedbackFrame { stamp_s, items });
                }
                Ok(true)
            }
            Err(e) if !is_gone(&e) => Ok(false),
            Err(source) => Err(KobukiError::Gone {
                port: self.config.port.clone(),
                source,
            }),
        }
    }

    /// The next feedback frame. A base that went away is reconnected (for up to the configured
    /// timeout); one that stays silent for [`FEEDBACK_TIMEOUT`] gives [`KobukiError::Silent`]
    /// (call again to keep waiting).
    pub fn next_frame(&mut self) -> Result<FeedbackFrame, KobukiError> {
        let wait_start = Instant::now();
        self.wait = self.config.wait_limit.map(|l| {
            (
                wait_start,
                wait_start + l,
                self.drop_outs,
                self.stats.reconnects,
            )
        });
        let result = self.wait_for_frame(wait_start);
        self.wait = None;
        result
    }

    /// `Some(GaveUp)` once the wait for a frame has run past its limit.
    fn past_wait_limit(&self) -> Option<KobukiError> {
        let (started, deadline, drop_outs, reconnects) = self.wait?;
        (Instant::now() >= deadline).then(|| KobukiError::GaveUp {
            port: self.config.port.clone(),
            seconds: started.elapsed().as_secs_f64(),
            drop_outs: self.drop_outs - drop_outs,
            reconnects: self.stats.reconnects - reconnects,
        })
    }

    fn wait_for_frame(&mut self, wait_start: Instant) -> Result<FeedbackFrame, KobukiError> {
        loop {
            if let Some(e) = self.past_wait_limit() {
                return Err(e);
            }
            if self.interrupted() {
                return Err(KobukiError::Interrupted {
                    port: self.config.port.clone(),
                });
            }
            if let Some(f) = self.frames.pop_front() {
                return Ok(f);
            }
            match self.pump() {
                Ok(_) => {}
                Err(KobukiError::Gone { .. }) => {
                    self.reconnect()?;
                    continue;
                }
                Err(e) => return Err(e),
            }
            let silent = self.last_frame.elapsed().min(wait_start.elapsed());
            if silent > FEEDBACK_TIMEOUT && self.frames.is_empty() {
                self.stats.silences += 1;
                return Err(KobukiError::Silent {
                    port: self.config.port.clone(),
                    silent_ms: self.last_frame.elapsed().as_millis(),
                });
            }
        }
    }

    /// The next frame with basic sensor data, integrated into the odometry. Other sub-payloads
    /// of the frames read on the way are kept for [`Kobuki::info`] and [`Kobuki::gains`].
    pub fn next_odometry(&mut self) -> Result<OdomReading, KobukiError> {
        loop {
            let frame = self.next_frame()?;
            self.keep_extras(&frame);
            let Some(basic) = frame.basic().copied() else {
                continue;
            };
            let inertial = frame.inertial().copied();
            if let Some((host_s, last_ms)) = self.last_seen.take()
                && self.odometry_gap_is_suspect(host_s, last_ms, &frame, &basic)
            {
                self.odometry.resume();
                self.stats.odometry_restarts += 1;
            }
            self.last_seen = Some((frame.stamp_s, basic.timestamp_ms));
            let odom = self.odometry.update(&basic, inertial.as_ref());
            return Ok(OdomReading {
                stamp_s: frame.stamp_s,
                odom,
                basic,
                inertial,
            });
        }
    }

    /// Whether the firmware clock moved differently from the host's across a gap: the base
    /// restarted (its counters with it), so the encoder deltas across the gap mean nothing.
    fn odometry_gap_is_suspect(
        &self,
        host_s: f64,
        last_ms: u16,
        frame: &FeedbackFrame,
        basic: &BasicSensorData,
    ) -> bool {
        let host_gap = frame.stamp_s - host_s;
        if host_gap < 0.5 {
            return false;
        }
        // The firmware clock wraps every 65.536 s: beyond that the gap cannot be checked.
        let firmware_gap = basic.timestamp_ms.wrapping_sub(last_ms) as f64 / 1000.0;
        host_gap > 60.0 || (host_gap - firmware_gap).abs() > 0.25
    }

    fn keep_extras(&mut self, frame: &FeedbackFrame) {
        for f in &frame.items {
            if matches!(
                f,
                Feedback::HardwareVersion(_)
                    | Feedback::FirmwareVersion(_)
                    | Feedback::Udid(_)
                    | Feedback::ControllerInfo(_)
            ) {
                self.extras.retain(|e| e.id() != f.id());
                self.extras.push(f.clone());
            }
        }
    }

    fn send(&mut self, commands: &[Command]) -> Result<(), KobukiError> {
        let bytes = encode_commands(commands);
        self.stats.commands_sent += commands.len() as u64;
        self.port
            .write_all(&bytes)
            .and_then(|_| self.port.flush())
            .map_err(|source| KobukiError::Gone {
                port: self.config.port.clone(),
                source,
            })
    }

    /// Drives at `v` m/s and `w` rad/s (the reference's speed and radius mapping), clamped to
    /// the configured limits ([`VelocityLimits::clamp`]): returns whether it was. A clamped
    /// request is warned about once (not at every resend). The base keeps the last command:
    /// send it again at least every 0.6 s, as kobuki_node's timeout expects, and stop with
    /// `set_velocity(0, 0)`.
    pub fn set_velocity(&mut self, v: f64, w: f64) -> Result<bool, KobukiError> {
        let c = self.config.limits.clamp(v, w);
        if c.clamped {
            self.stats.velocity_clamped += 1;
            // Bitwise, so that a NaN request compares equal to itself.
            let request = (v.to_bits(), w.to_bits());
            if self.last_clamp_warned != Some(request) {
                self.last_clamp_warned = Some(request);
                ::log::warn!(
                    "{}: velocity {v} m/s, {w} rad/s is beyond the base's limits ({} m/s, {} rad/s): driving at {:.3} m/s, {:.3} rad/s",
                    self.config.port,
                    self.config.limits.max_linear_m_s,
                    self.config.limits.max_angular_rad_s,
                    c.linear_m_s,
                    c.angular_rad_s
                );
            }
        }
        let command = base_control(
            c.linear_m_s,
            c.angular_rad_s,
            self.config.odometry.wheel_base_m,
        );
        self.send(&[command])?;
        Ok(c.clamped)
    }

    /// Sends any command (sound, outputs, gains).
    pub fn command(&mut self, c: Command) -> Result<(), KobukiError> {
        self.send(&[c])
    }

    /// Asks until every wanted sub-payload has come, reading (and integrating) feedback
    /// meanwhile.
    fn ask(
        &mut self,
        request: Command,
        name: &'static str,
        wanted: &[u8],
    ) -> Result<Vec<Feedback>, KobukiError> {
        self.extras.retain(|e| !wanted.contains(&e.id()));
        let start = Instant::now();
        let mut last_sent: Option<Instant> = None;
        loop {
            if wanted
                .iter()
                .all(|id| self.extras.iter().any(|e| e.id() == *id))
            {
                return Ok(self
                    .extras
                    .iter()
                    .filter(|e| wanted.contains(&e.id()))
                    .cloned()
                    .collect());
            }
            if start.elapsed() > REQUEST_TIMEOUT {
                return Err(KobukiError::NoAnswer {
                    port: self.config.port.clone(),
                    request: name,
                    timeout_ms: REQUEST_TIMEOUT.as_millis(),
                });
            }
            if last_sent.is_none_or(|t| t.elapsed() > Duration::from_millis(200)) {
                self.send(&[request])?;
                last_sent = Some(Instant::now());
            }
            match self.next_frame() {
                Ok(f) => {
                    self.keep_extras(&f);
                    self.integrate_quietly(&f);
                }
                Err(KobukiError::Silent { .. }) => {}
                Err(e) => return Err(e),
            }
        }
    }

    /// Integrates a frame read while waiting for an answer, so no motion is lost.
    fn integrate_quietly(&mut self, frame: &FeedbackFrame) {
        if let Some(basic) = frame.basic().copied() {
            let inertial = frame.inertial().copied();
            self.last_seen = Some((frame.stamp_s, basic.timestamp_ms));
            self.odometry.update(&basic, inertial.as_ref());
        }
    }

    /// Hardware and firmware versions and the unique id.
    pub fn info(&mut self) -> Result<BaseInfo, KobukiError> {
        use crate::kobuki::protocol::feedback as id;
        let got = self.ask(
            Command::RequestExtra(
                request::HARDWARE_VERSION | request::FIRMWARE_VERSION | request::UDID,
            ),
            "request-extra (versions, unique id)",
            &[id::HARDWARE_VERSION, id::FIRMWARE_VERSION, id::UDID],
        )?;
        let mut info = BaseInfo {
            hardware: Version::default(),
            firmware: Version::default(),
            udid: [0; 3],
        };
        for f in got {
            match f {
                Feedback::HardwareVersion(v) => info.hardware = v,
                Feedback::FirmwareVersion(v) => info.firmware = v,
                Feedback::Udid(u) => info.udid = u,
                _ => {}
            }
        }
        Ok(info)
    }

    /// The wheel controller's gains.
    pub fn gains(&mut self) -> Result<ControllerGains, KobukiError> {
        use crate::kobuki::protocol::feedback as id;
        let got = self.ask(
            Command::GetControllerGain,
            "get-controller-gain",
            &[id::CONTROLLER_INFO],
        )?;
        match got.first() {
            Some(Feedback::ControllerInfo(g)) => Ok(*g),
            _ => unreachable!("ask returns what was wanted"),
        }
    }

    /// Reopens the port until the base streams again. The odometry carries on from its last
    /// pose; the check in [`Kobuki::next_odometry`] decides whether the counters carried on
    /// too.
    fn reconnect(&mut self) -> Result<(), KobukiError> {
        ::log::warn!("{}: base gone, reconnecting", self.config.port);
        self.drop_outs += 1;
        let deadline = Instant::now() + self.config.reconnect_timeout;
        self.past_decode = self.past_decode + self.decoder.stats;
        loop {
            if self.interrupted() {
                return Err(KobukiError::Interrupted {
                    port: self.config.port.clone(),
                });
            }
            if let Some(e) = self.past_wait_limit() {
                return Err(e);
            }
            if Instant::now() >= deadline {
                return Err(KobukiError::NotBack {
                    port: self.config.port.clone(),
                    seconds: self.config.reconnect_timeout.as_secs(),
                });
            }
            std::thread::sleep(Duration::from_millis(100));
            let Ok(port) = open_port(&self.config) else {
                continue;
            };
            self.port = port;
            self.decoder = FrameDecoder::new();
            if self.await_feedback().is_ok() {
                self.stats.reconnects += 1;
                ::log::info!("{}: base back", self.config.port);
                return Ok(());
            }
        }
    }
}

impl Drop for Kobuki {
    fn drop(&mut self) {
        // A base left driving keeps driving: stop it.
        let _ = self.set_velocity(0.0, 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clock_sync_keeps_the_firmware_spacing_under_read_jitter() {
        let mut clock = ClockSync::default();
        let mut stamps = Vec::new();
        // Frames every 20 ms from host time 100 s; each read late by 0.5-8 ms.
        for k in 0..500u32 {
            let true_s = 100.0 + 0.02 * k as f64;
            let jitter = 0.0005 + 0.0075 * (((k * 7919) % 97) as f64 / 96.0);
            let ms = ((k * 20 + 65_000) % 65_536) as u16;
            stamps.push((true_s, clock.stamp(ms, true_s + jitter)));
        }
        // After the first frames, every stamp is within the smallest delay seen of the truth.
        for &(t, s) in &stamps[100..] {
            assert!(s - t >= 0.0 && s - t < 0.0006, "{}", s - t);
        }
    }
}
