//! RPLiDAR driver over a serial port: probe, info and health, scan modes, scanning in a mode
//! this crate decodes, motor control by model, 2 s request timeouts, and automatic
//! reconnection when the device goes away and comes back.
//!
//! The protocol itself is [`crate::rplidar`] (no I/O there); this file only moves bytes and
//! keeps time. One thread owns one device; the caller pulls scans with
//! [`Rplidar::next_scan`].

use std::io::{ErrorKind, Read, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serialport::{ClearBuffer, SerialPort};

use crate::devices::{is_gone, now_s};
use crate::lidar2d::LaserScan;
use crate::rplidar::protocol::{
    ConfReply, Descriptor, MotorControl, SampleRate, ans, cmd, conf, encode_express_scan,
    encode_get_conf, encode_motor_pwm, encode_motor_rpm, encode_request, is_decodable_answer,
};
use crate::rplidar::{
    DecodeStats, DeviceInfo, Event, Health, ResponseDecoder, Sample, ScanAssembler, ScanMode,
    to_laser_scan,
};

/// Every request waits this long for its reply (the SDK's `DEFAULT_TIMEOUT`).
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(2);
/// The probe on connect (the SDK's `connect()`).
pub const PROBE_TIMEOUT: Duration = Duration::from_millis(500);
/// [`RplidarConfig::wait_limit`] unless set: as long as a reconnection may take.
pub const DEFAULT_WAIT_LIMIT: Duration = Duration::from_secs(30);
/// Read slice: how long one `read` may block.
const READ_SLICE: Duration = Duration::from_millis(20);
/// The accessory board's PWM when the device does not say (the SDK's fallback).
const DEFAULT_PWM: u16 = 600;

/// How to reach one device.
#[derive(Debug, Clone)]
pub struct RplidarConfig {
    pub port: String,
    pub baud: u32,
    /// The device's serial number (hex, as [`DeviceInfo::serial_hex`] prints it). When set, a
    /// device with another serial at the port is refused, and after a reconnection the same
    /// device is required.
    pub expected_serial: Option<String>,
    /// How long to keep trying to reconnect before giving up.
    pub reconnect_timeout: Duration,
    /// The longest wait for one thing from the device (the answers on connect, one complete
    /// revolution), counting every retry, scan restart and reconnection on the way: past it
    /// the wait ends in [`DriverError::GaveUp`], which says why. Without it a device that
    /// sends only junk, drops most bytes or hangs up every fraction of a second is retried
    /// for ever. `None`: no limit.
    pub wait_limit: Option<Duration>,
}

impl RplidarConfig {
    pub fn new(port: impl Into<String>, baud: u32) -> Self {
        RplidarConfig {
            port: port.into(),
            baud,
            expected_serial: None,
            reconnect_timeout: Duration::from_secs(30),
            wait_limit: Some(DEFAULT_WAIT_LIMIT),
        }
    }
}

/// What can go wrong talking to a device.
#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    #[error("cannot open {port}: {source}")]
    Open {
        port: String,
        source: serialport::Error,
    },
    #[error(
        "{port}: no answer to {request} within {timeout_ms} ms (is it an RPLiDAR, at {baud} baud?)"
    )]
    Timeout {
        port: String,
        request: &'static str,
        timeout_ms: u128,
        baud: u32,
    },
    #[error("{port}: the device went away ({source})")]
    Gone {
        port: String,
        source: std::io::Error,
    },
    #[error("{port}: the device did not come back within {seconds} s")]
    NotBack { port: String, seconds: u64 },
    #[error("{port}: gave up waiting for {waiting_for} after {seconds:.1} s: {why}")]
    GaveUp {
        port: String,
        waiting_for: String,
        seconds: f64,
        /// What happened meanwhile: the likely cause, then the counts.
        why: String,
    },
    #[error("{port}: interrupted while waiting for the device")]
    Interrupted { port: String },
    #[error("{port}: device serial {found}, expected {expected}")]
    WrongDevice {
        port: String,
        found: String,
        expected: String,
    },
    #[error("{port}: {message}")]
    Protocol { port: String, message: String },
    #[error("{port}: scan mode {requested} is not available; decodable modes: {available}")]
    NoSuchMode {
        port: String,
        requested: String,
        available: String,
    },
}

/// Counters a long recording reports.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct DriverStats {
    pub scans: u64,
    pub reconnects: u64,
    /// Scan restarts after 2 s without a complete revolution.
    pub restarts: u64,
    /// Decoder counts, summed over every connection.
    pub decode: DecodeStats,
}

impl std::ops::Add for DriverStats {
    type Output = DriverStats;
    /// Counts of two drivers of one device (before and after it was opened again).
    fn add(self, b: DriverStats) -> DriverStats {
        DriverStats {
            scans: self.scans + b.scans,
            reconnects: self.reconnects + b.reconnects,
            restarts: self.restarts + b.restarts,
            decode: self.decode + b.decode,
        }
    }
}

/// A connected RPLiDAR.
pub struct Rplidar {
    config: RplidarConfig,
    port: Box<dyn SerialPort>,
    decoder: ResponseDecoder,
    assembler: ScanAssembler,
    info: DeviceInfo,
    motor: MotorControl,
    pwm: u16,
    scanning: Option<ScanMode>,
    samples: Vec<Sample>,
    events: Vec<Event>,
    /// Completed revolutions and the host time their closing sample arrived.
    ready: std::collections::VecDeque<LaserScan>,
    /// Decoder counts of earlier connections.
    past_decode: DecodeStats,
    stats: DriverStats,
    /// Every byte sent and received, in order, when capturing (for `lidar decode`).
    capture: Option<Box<dyn Write + Send>>,
    /// Set by the owner to stop waiting (a reconnection in progress gives up at once).
    interrupt: Option<Arc<AtomicBool>>,
    /// Non-fatal problems (DTR on a pseudo-terminal, ...), oldest first.
    pub warnings: Vec<String>,
    /// When the wait in progress gives up ([`RplidarConfig::wait_limit`]), what it waits for,
    /// and the counters when it began (to say why it gave up).
    wait: Option<Wait>,
    /// Times the device went away (counted when noticed, whether or not it came back).
    drop_outs: u64,
    /// When bytes last came (a device that hung up may leave the port silent, not gone).
    last_bytes: Option<Instant>,
}

/// One bounded wait: for the connection's answers or for a revolution.
struct Wait {
    deadline: Instant,
    started: Instant,
    what: &'static str,
    stats: DriverStats,
    drop_outs: u64,
}

fn open_port(config: &RplidarConfig) -> Result<Box<dyn SerialPort>, DriverError> {
    serialport::new(&config.port, config.baud)
        .timeout(READ_SLICE)
        .open()
        .map_err(|source| DriverError::Open {
            port: config.port.clone(),
            source,
        })
}

impl Rplidar {
    /// Opens the port, stops any scan in progress, probes with `GET_INFO` and checks health.
    pub fn connect(config: RplidarConfig) -> Result<Rplidar, DriverError> {
        let port = open_port(&config)?;
        let mut lidar = Rplidar {
            config,
            port,
            decoder: ResponseDecoder::new(),
            assembler: ScanAssembler::new(),
            info: DeviceInfo {
                model: 0,
                firmware_major: 0,
                firmware_minor: 0,
                hardware: 0,
                serial: [0; 16],
            },
            motor: MotorControl::Dtr,
            pwm: DEFAULT_PWM,
            scanning: None,
            samples: Vec::with_capacity(4096),
            events: Vec::new(),
            ready: Default::default(),
            past_decode: DecodeStats::default(),
            stats: DriverStats::default(),
            capture: None,
            interrupt: None,
            warnings: Vec::new(),
            wait: None,
            drop_outs: 0,
            last_bytes: None,
        };
        lidar.begin_wait("the device's answers on connect");
        let result = lidar.handshake();
        lidar.wait = None;
        result?;
        Ok(lidar)
    }

    /// Stop, flush, probe, identify: the start of every connection, first or after a
    /// reconnection.
    fn handshake(&mut self) -> Result<(), DriverError> {
        // A device left scanning by an earlier session keeps streaming: stop it and drop what
        // is in flight before the probe.
        self.send(&encode_request(cmd::STOP, &[]))?;
        std::thread::sleep(Duration::from_millis(20));
        let _ = self.port.clear(ClearBuffer::Input);
        self.decoder.command_sent();
        let payload = match self.request(
            &encode_request(cmd::GET_INFO, &[]),
            ans::DEVINFO,
            PROBE_TIMEOUT,
        ) {
            Ok(p) => p,
            // One retry: the first probe may meet the tail of a stream.
            Err(DriverError::Timeout { .. }) => {
                let _ = self.port.clear(ClearBuffer::Input);
                self.request(
                    &encode_request(cmd::GET_INFO, &[]),
                    ans::DEVINFO,
                    PROBE_TIMEOUT,
                )?
            }
            Err(e) => return Err(e),
        };
        let info = DeviceInfo::decode(&payload).map_err(|e| self.protocol(e.to_string()))?;
        if let Some(expected) = &self.config.expected_serial
            && !expected.eq_ignore_ascii_case(&info.serial_hex())
        {
            return Err(DriverError::WrongDevice {
                port: self.config.port.clone(),
                found: info.serial_hex(),
                expected: expected.clone(),
            });
        }
        self.info = info;
        self.motor = self.info.motor_control();
        if self.motor == MotorControl::DtrOrPwm {
            // GET_ACC_BOARD_FLAG, sent only to majors 2-5 as the SDK does.
            let req = encode_request(cmd::GET_ACC_BOARD_FLAG, &[0, 0, 0, 0]);
            if let Ok(p) = self.request(&req, ans::ACC_BOARD_FLAG, REQUEST_TIMEOUT)
                && p.len() >= 4
                && p[0] & 1 == 1
            {
                self.pwm = self
                    .get_conf(conf::DESIRED_ROT_FREQ, None)
                    .ok()
                    .and_then(|c| c.data.get(2..4).map(|b| u16::from_le_bytes([b[0], b[1]])))
                    .unwrap_or(DEFAULT_PWM);
            } else {
                self.motor = MotorControl::Dtr;
            }
        }
        Ok(())
    }

    /// Saves every byte sent and received from now on, in order, to `sink`: a capture that
    /// [`crate::rplidar::decode_capture`] decodes offline.
    pub fn set_capture(&mut self, sink: Box<dyn Write + Send>) {
        self.capture = Some(sink);
    }

    /// A flag that, once set, makes a pending [`Rplidar::next_scan`] return
    /// [`DriverError::Interrupted`] instead of waiting for a device to come back.
    pub fn set_interrupt(&mut self, flag: Arc<AtomicBool>) {
        self.interrupt = Some(flag);
    }

    fn interrupted(&self) -> bool {
        self.interrupt
            .as_ref()
            .is_some_and(|f| f.load(Ordering::SeqCst))
    }

    /// Starts a wait bounded by [`RplidarConfig::wait_limit`].
    fn begin_wait(&mut self, what: &'static str) {
        self.wait = self.config.wait_limit.map(|limit| {
            let now = Instant::now();
            Wait {
                deadline: now + limit,
                started: now,
                what,
                stats: self.stats(),
                drop_outs: self.drop_outs,
            }
        });
    }

    /// The end of the wait in progress, if any.
    fn wait_deadline(&self) -> Option<Instant> {
        self.wait.as_ref().map(|w| w.deadline)
    }

    /// `Some(GaveUp)` once the wait in progress has run past its limit.
    fn past_wait_limit(&self) -> Option<DriverError> {
        let w = self.wait.as_ref()?;
        if Instant::now() < w.deadline {
            return None;
        }
        let now = self.stats();
        let samples = now.decode.samples - w.stats.decode.samples;
        let skipped = now.decode.skipped_bytes - w.stats.decode.skipped_bytes;
        let checksum = now.decode.checksum_errors - w.stats.decode.checksum_errors;
        let restarts = now.restarts - w.stats.restarts;
        let reconnects = now.reconnects - w.stats.reconnects;
        let drop_outs = self.drop_outs - w.drop_outs;
        // The likeliest cause first, from what the counters saw.
        let silent_s = self
            .last_bytes
            .map_or(f64::INFINITY, |t| t.elapsed().as_secs_f64());
        let cause = if drop_outs > 0 {
            "the device kept going away".to_string()
        } else if samples == 0 && skipped > 0 {
            "only undecodable bytes came (junk, or another baud rate)".to_string()
        } else if samples == 0 {
            "the device sent no samples".to_string()
        } else if silent_s > 0.5 {
            format!("the device fell silent {silent_s:.1} s ago (it hung up, or stalled)")
        } else {
            "samples came but no revolution completed (bytes lost on the line?)".to_string()
        };
        Some(DriverError::GaveUp {
            port: self.config.port.clone(),
            waiting_for: w.what.to_string(),
            seconds: w.started.elapsed().as_secs_f64(),
            why: format!(
                "{cause}; meanwhile {samples} samples, {skipped} bytes skipped, {checksum} checksum errors, {restarts} scan restarts, {drop_outs} drop-outs, {reconnects} reconnections"
            ),
        })
    }

    fn record(&mut self, bytes: &[u8]) {
        if let Some(c) = &mut self.capture
            && let Err(e) = c.write_all(bytes)
        {
            ::log::warn!("{}: capture stopped: {e}", self.config.port);
            self.capture = None;
        }
    }

    pub fn port_name(&self) -> &str {
        &self.config.port
    }

    /// What `GET_INFO` said on connect.
    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }

    pub fn stats(&self) -> DriverStats {
        let mut s = self.stats;
        s.decode = self.past_decode + self.decoder.stats;
        s
    }

    fn protocol(&self, message: String) -> DriverError {
        DriverError::Protocol {
            port: self.config.port.clone(),
            message,
        }
    }

    fn send(&mut self, bytes: &[u8]) -> Result<(), DriverError> {
        self.decoder.command_sent();
        self.record(bytes);
        self.port
            .write_all(bytes)
            .and_then(|_| self.port.flush())
            .map_err(|source| DriverError::Gone {
                port: self.config.port.clone(),
                source,
            })
    }

    /// Reads what is there (up to one read slice) into the decoder. `Ok(false)`: nothing came.
    fn pump(&mut self) -> Result<bool, DriverError> {
        let mut buf = [0u8; 4096];
        match self.port.read(&mut buf) {
            Ok(0) => Err(DriverError::Gone {
                port: self.config.port.clone(),
                source: std::io::Error::new(ErrorKind::UnexpectedEof, "read returned 0 bytes"),
            }),
            Ok(n) => {
                self.last_bytes = Some(Instant::now());
                let arrival = now_s();
                self.record(&buf[..n]);
                self.decoder
                    .push(&buf[..n], &mut self.samples, &mut self.events);
                self.assemble(arrival);
                Ok(true)
            }
            Err(e) if !is_gone(&e) => Ok(false),
            Err(source) => Err(DriverError::Gone {
                port: self.config.port.clone(),
                source,
            }),
        }
    }

    /// Moves decoded samples into revolutions, time-stamped from their arrival.
    fn assemble(&mut self, arrival: f64) {
        let Some(mode) = &self.scanning else {
            self.samples.clear();
            return;
        };
        let period = mode.us_per_sample * 1e-6;
        // Capsule samples are released one capsule late; the serial line adds the time to
        // send one record (10 bits a byte).
        let (lag_samples, record_bytes) = match mode.answer_type {
            ans::CAPSULED => (32.0, 84.0),
            ans::DENSE_CAPSULED => (40.0, 84.0),
            _ => (0.0, 5.0),
        };
        let line_delay = record_bytes * 10.0 / self.config.baud as f64;
        let total = self.samples.len();
        let (range_min, range_max) = (0.15, mode.max_distance_m.max(0.2));
        for (k, s) in self.samples.drain(..).enumerate() {
            if let Some(rev) = self.assembler.push(s) {
                // The sample that closed the revolution is the k-th of this read, whose last
                // sample arrived at `arrival`.
                let closing_time =
                    arrival - line_delay - (lag_samples + (total - 1 - k) as f64) * period;
                let last = closing_time - period;
                if let Some(scan) = to_laser_scan(&rev, last, period, range_min, range_max) {
                    self.ready.push_back(scan);
                }
            }
        }
    }

    /// Sends a request and waits for the single reply of `data_type`.
    fn request(
        &mut self,
        bytes: &[u8],
        data_type: u8,
        timeout: Duration,
    ) -> Result<Vec<u8>, DriverError> {
        self.events.clear();
        self.send(bytes)?;
        let deadline = Instant::now() + timeout;
        loop {
            if deadline > self.wait_deadline().unwrap_or(deadline)
                && let Some(e) = self.past_wait_limit()
            {
                return Err(e);
            }
            self.pump()?;
            let mut found = None;
            for e in self.events.drain(..) {
                if let Event::Reply {
                    descriptor: Descriptor { data_type: t, .. },
                    payload,
                    ..
                } = e
                    && t == data_type
                {
                    found = Some(payload);
                }
            }
            if let Some(p) = found {
                return Ok(p);
            }
            if Instant::now() >= deadline {
                return Err(DriverError::Timeout {
                    port: self.config.port.clone(),
                    request: crate::rplidar::protocol::command_name(bytes[1]),
                    timeout_ms: timeout.as_millis(),
                    baud: self.config.baud,
                });
            }
        }
    }

    fn get_conf(&mut self, conf_type: u32, mode: Option<u16>) -> Result<ConfReply, DriverError> {
        let p = self.request(
            &encode_get_conf(conf_type, mode),
            ans::GET_LIDAR_CONF,
            REQUEST_TIMEOUT,
        )?;
        let reply = ConfReply::decode(&p).map_err(|e| self.protocol(e.to_string()))?;
        if reply.conf_type != conf_type {
            return Err(self.protocol(format!(
                "conf reply for type 0x{:X}, asked for 0x{conf_type:X}",
                reply.conf_type
            )));
        }
        Ok(reply)
    }

    pub fn health(&mut self) -> Result<Health, DriverError> {
        let p = self.request(
            &encode_request(cmd::GET_HEALTH, &[]),
            ans::DEVHEALTH,
            REQUEST_TIMEOUT,
        )?;
        Health::decode(&p).map_err(|e| self.protocol(e.to_string()))
    }

    pub fn sample_rate(&mut self) -> Result<SampleRate, DriverError> {
        if !self.info.supports_sample_rate() {
            // The SDK's assumption for firmware before 1.17.
            return Ok(SampleRate {
                standard_us: 476,
                express_us: 476,
            });
        }
        let p = self.request(
            &encode_request(cmd::GET_SAMPLERATE, &[]),
            ans::SAMPLE_RATE,
            REQUEST_TIMEOUT,
        )?;
        SampleRate::decode(&p).map_err(|e| self.protocol(e.to_string()))
    }

    /// Every scan mode the device offers, and the id of its typical one. Devices without
    /// config commands get the two legacy modes, Standard and Express.
    pub fn scan_modes(&mut self) -> Result<(Vec<ScanMode>, u16), DriverError> {
        if !self.info.supports_conf() {
            let rate = self.sample_rate()?;
            let modes = vec![
                ScanMode {
                    id: 0,
                    name: "Standard".into(),
                    answer_type: ans::MEASUREMENT,
                    us_per_sample: rate.standard_us as f64,
                    max_distance_m: 12.0,
                },
                ScanMode {
                    id: 1,
                    name: "Express".into(),
                    answer_type: ans::CAPSULED,
                    us_per_sample: rate.express_us as f64,
                    max_distance_m: 12.0,
                },
            ];
            return Ok((modes, 1));
        }
        let count = self
            .get_conf(conf::SCAN_MODE_COUNT, None)?
            .u16()
            .map_err(|e| self.protocol(e.to_string()))?;
        let typical = self
            .get_conf(conf::SCAN_MODE_TYPICAL, None)?
            .u16()
            .map_err(|e| self.protocol(e.to_string()))?;
        let mut modes = Vec::with_capacity(count as usize);
        for id in 0..count.min(32) {
            let us = self
                .get_conf(conf::SCAN_MODE_US_PER_SAMPLE, Some(id))?
                .u32();
            let dist = self.get_conf(conf::SCAN_MODE_MAX_DISTANCE, Some(id))?.u32();
            let answer = self.get_conf(conf::SCAN_MODE_ANS_TYPE, Some(id))?.u8();
            let name = self.get_conf(conf::SCAN_MODE_NAME, Some(id))?.string();
            let (us, dist, answer) = match (us, dist, answer) {
                (Ok(a), Ok(b), Ok(c)) => (a, b, c),
                _ => return Err(self.protocol(format!("short conf reply for scan mode {id}"))),
            };
            modes.push(ScanMode {
                id,
                name,
                answer_type: answer,
                us_per_sample: us as f64 / 256.0,
                max_distance_m: dist as f64 / 256.0,
            });
        }
        Ok((modes, typical))
    }

    /// Spins the motor (or stops it) the way this model wants. Errors setting DTR (as on a
    /// pseudo-terminal) are logged, not fatal.
    pub fn set_motor(&mut self, on: bool) -> Result<(), DriverError> {
        match self.motor {
            MotorControl::Dtr | MotorControl::DtrOrPwm => {
                // Cleared DTR spins the motor (the SDK's code, not its README).
                if let Err(e) = self.port.write_data_terminal_ready(!on)
                    && self.warnings.is_empty()
                {
                    let msg = format!(
                        "{}: cannot set DTR ({e}); motor left as it is",
                        self.config.port
                    );
                    ::log::warn!("{msg}");
                    self.warnings.push(msg);
                }
                if self.motor == MotorControl::DtrOrPwm {
                    self.send(&encode_motor_pwm(if on { self.pwm } else { 0 }))?;
                }
            }
            MotorControl::Rpm => {
                let rpm = if on {
                    self.get_conf(conf::DESIRED_ROT_FREQ, None)
                        .ok()
                        .and_then(|c| c.u16().ok())
                        .unwrap_or(600)
                } else {
                    0
                };
                self.send(&encode_motor_rpm(rpm))?;
            }
        }
        Ok(())
    }

    /// Picks `requested` (an id or a name, case-insensitive), or the typical mode if this crate
    /// decodes it, else the decodable mode with the most samples per second.
    pub fn choose_mode(&mut self, requested: Option<&str>) -> Result<ScanMode, DriverError> {
        let (modes, typical) = self.scan_modes()?;
        let decodable: Vec<&ScanMode> = modes.iter().filter(|m| m.is_decodable()).collect();
        let list = || {
            decodable
                .iter()
                .map(|m| format!("{} ({})", m.id, m.name))
                .collect::<Vec<_>>()
                .join(", ")
        };
        if let Some(r) = requested {
            let found = modes.iter().find(|m| {
                r.parse::<u16>().is_ok_and(|id| id == m.id) || m.name.eq_ignore_ascii_case(r)
            });
            return match found {
                Some(m) if m.is_decodable() => Ok(m.clone()),
                _ => Err(DriverError::NoSuchMode {
                    port: self.config.port.clone(),
                    requested: r.to_string(),
                    available: list(),
                }),
            };
        }
        if let Some(m) = modes.iter().find(|m| m.id == typical && m.is_decodable()) {
            return Ok(m.clone());
        }
        decodable
            .iter()
            .min_by(|a, b| a.us_per_sample.total_cmp(&b.us_per_sample))
            .map(|m| (*m).clone())
            .ok_or_else(|| DriverError::NoSuchMode {
                port: self.config.port.clone(),
                requested: "any".into(),
                available: "none".into(),
            })
    }

    /// Starts scanning in `mode` and waits for the stream's descriptor.
    pub fn start_scan(&mut self, mode: &ScanMode) -> Result<(), DriverError> {
        if !is_decodable_answer(mode.answer_type) {
            return Err(self.protocol(format!("mode {} ({}) is not decodable", mode.id, mode.name)));
        }
        self.set_motor(true)?;
        self.assembler.reset();
        self.ready.clear();
        self.events.clear();
        let req = if mode.answer_type == ans::MEASUREMENT {
            encode_request(cmd::SCAN, &[])
        } else if self.info.supports_conf() {
            encode_express_scan(mode.id as u8)
        } else {
            encode_express_scan(0)
        };
        self.send(&req)?;
        let deadline = Instant::now() + REQUEST_TIMEOUT;
        loop {
            if deadline > self.wait_deadline().unwrap_or(deadline)
                && let Some(e) = self.past_wait_limit()
            {
                return Err(e);
            }
            self.pump()?;
            let started = self.events.drain(..).any(|e| {
                matches!(e, Event::LoopStarted { data_type, .. } if data_type == mode.answer_type)
            });
            if started {
                self.scanning = Some(mode.clone());
                return Ok(());
            }
            if Instant::now() >= deadline {
                return Err(DriverError::Timeout {
                    port: self.config.port.clone(),
                    request: crate::rplidar::protocol::command_name(req[1]),
                    timeout_ms: REQUEST_TIMEOUT.as_millis(),
                    baud: self.config.baud,
                });
            }
        }
    }

    /// The next complete revolution. A stall of 2 s restarts the scan; a device that went away
    /// is reconnected (the same serial number required) and the scan restarted, for up to the
    /// configured reconnect timeout. The whole wait, retries included, is bounded by
    /// [`RplidarConfig::wait_limit`].
    pub fn next_scan(&mut self) -> Result<LaserScan, DriverError> {
        let Some(mode) = self.scanning.clone() else {
            return Err(self.protocol("next_scan called before start_scan".into()));
        };
        self.begin_wait("a complete revolution");
        let result = self.wait_for_scan(&mode);
        self.wait = None;
        result
    }

    fn wait_for_scan(&mut self, mode: &ScanMode) -> Result<LaserScan, DriverError> {
        let mode = mode.clone();
        let mut last_progress = Instant::now();
        loop {
            if let Some(e) = self.past_wait_limit() {
                return Err(e);
            }
            if self.interrupted() {
                return Err(DriverError::Interrupted {
                    port: self.config.port.clone(),
                });
            }
            if let Some(scan) = self.ready.pop_front() {
                self.stats.scans += 1;
                return Ok(scan);
            }
            match self.pump() {
                Ok(true) => {
                    if self.assembler.pending() > 0 {
                        last_progress = Instant::now();
                    }
                }
                Ok(false) => {}
                Err(DriverError::Gone { .. }) => {
                    self.reconnect(&mode)?;
                    last_progress = Instant::now();
                    continue;
                }
                Err(e) => return Err(e),
            }
            if last_progress.elapsed() > REQUEST_TIMEOUT {
                ::log::warn!(
                    "{}: no samples for 2 s, restarting the scan",
                    self.config.port
                );
                self.stats.restarts += 1;
                match self.start_scan(&mode) {
                    Ok(()) => {}
                    Err(DriverError::Gone { .. } | DriverError::Timeout { .. }) => {
                        self.reconnect(&mode)?
                    }
                    Err(e) => return Err(e),
                }
                last_progress = Instant::now();
            }
        }
    }

    /// Reopens the port until the same device answers, then restarts `mode`.
    fn reconnect(&mut self, mode: &ScanMode) -> Result<(), DriverError> {
        ::log::warn!("{}: device gone, reconnecting", self.config.port);
        self.drop_outs += 1;
        let deadline = Instant::now() + self.config.reconnect_timeout;
        let serial = self.info.serial_hex();
        self.past_decode = self.past_decode + self.decoder.stats;
        loop {
            if self.interrupted() {
                return Err(DriverError::Interrupted {
                    port: self.config.port.clone(),
                });
            }
            if let Some(e) = self.past_wait_limit() {
                return Err(e);
            }
            if Instant::now() >= deadline {
                return Err(DriverError::NotBack {
                    port: self.config.port.clone(),
                    seconds: self.config.reconnect_timeout.as_secs(),
                });
            }
            std::thread::sleep(Duration::from_millis(200));
            let Ok(port) = open_port(&self.config) else {
                continue;
            };
            self.port = port;
            self.decoder = ResponseDecoder::new();
            self.scanning = None;
            let expected = self.config.expected_serial.replace(serial.clone());
            let result = self.handshake().and_then(|_| self.start_scan(mode));
            self.config.expected_serial = expected;
            match result {
                Ok(()) => {
                    self.stats.reconnects += 1;
                    ::log::info!("{}: reconnected", self.config.port);
                    return Ok(());
                }
                Err(DriverError::WrongDevice { found, .. }) => {
                    return Err(DriverError::WrongDevice {
                        port: self.config.port.clone(),
                        found,
                        expected: serial,
                    });
                }
                Err(_) => continue,
            }
        }
    }

    /// Stops scanning and the motor.
    pub fn stop(&mut self) -> Result<(), DriverError> {
        self.scanning = None;
        self.send(&encode_request(cmd::STOP, &[]))?;
        std::thread::sleep(Duration::from_millis(10));
        self.set_motor(false)
    }
}

impl Drop for Rplidar {
    fn drop(&mut self) {
        if self.scanning.is_some() {
            let _ = self.stop();
        }
        if let Some(c) = &mut self.capture {
            let _ = c.flush();
        }
    }
}

/// Finds the port whose RPLiDAR has serial number `serial`, among the system's serial ports
/// (two identical LiDARs are told apart this way, whatever order they enumerate in).
pub fn find_by_serial(serial: &str, baud: u32) -> Option<String> {
    let ports = serialport::available_ports().ok()?;
    ports.into_iter().find_map(|p| {
        let mut config = RplidarConfig::new(p.port_name.clone(), baud);
        config.expected_serial = Some(serial.to_string());
        Rplidar::connect(config).ok().map(|_| p.port_name)
    })
}
