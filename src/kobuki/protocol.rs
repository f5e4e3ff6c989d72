//! Kobuki frames, feedback sub-payloads and commands (reference: `kobuki-protocol.md`).
//!
//! A frame is `AA 55 <len> <payload> <cs>`: `len` counts the payload bytes and `cs` is the XOR
//! of `len` and every payload byte. A payload is a run of sub-payloads `<id> <len> <data>`, all
//! little-endian. The base streams feedback frames at 50 Hz; the host sends command frames.

use serde::Serialize;

/// The two header bytes of every frame.
pub const HEADER: [u8; 2] = [0xAA, 0x55];
/// The firmware's frame buffer: no payload is longer (`packet_finder.cpp`).
pub const MAX_PAYLOAD: usize = 256;

/// Feedback sub-payload ids.
pub mod feedback {
    pub const BASIC_SENSOR: u8 = 1;
    pub const DOCKING_IR: u8 = 3;
    pub const INERTIAL: u8 = 4;
    pub const CLIFF: u8 = 5;
    pub const CURRENT: u8 = 6;
    pub const HARDWARE_VERSION: u8 = 10;
    pub const FIRMWARE_VERSION: u8 = 11;
    pub const RAW_GYRO: u8 = 13;
    pub const GP_INPUT: u8 = 16;
    pub const UDID: u8 = 19;
    pub const CONTROLLER_INFO: u8 = 21;
}

/// Command sub-payload ids.
pub mod command {
    pub const BASE_CONTROL: u8 = 1;
    pub const SOUND: u8 = 3;
    pub const SOUND_SEQUENCE: u8 = 4;
    pub const REQUEST_EXTRA: u8 = 9;
    pub const GP_OUTPUT: u8 = 12;
    pub const SET_CONTROLLER_GAIN: u8 = 13;
    pub const GET_CONTROLLER_GAIN: u8 = 14;
}

/// Flags of the request-extra command.
pub mod request {
    pub const HARDWARE_VERSION: u16 = 0x01;
    pub const FIRMWARE_VERSION: u16 = 0x02;
    pub const UDID: u16 = 0x08;
}

/// XOR of `len` and the payload: what the last byte of a frame must be.
pub fn checksum(len_and_payload: &[u8]) -> u8 {
    len_and_payload.iter().fold(0, |acc, b| acc ^ b)
}

/// Wraps a payload in a frame. Payloads longer than [`MAX_PAYLOAD`] bytes are the caller's bug.
pub fn encode_frame(payload: &[u8]) -> Vec<u8> {
    debug_assert!(
        payload.len() <= 255,
        "a Kobuki payload fits one length byte"
    );
    let mut out = Vec::with_capacity(payload.len() + 4);
    out.extend_from_slice(&HEADER);
    out.push(payload.len() as u8);
    out.extend_from_slice(payload);
    out.push(checksum(&out[2..]));
    out
}

/// Counts of what the frame decoder could not use.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct FrameStats {
    /// Frames whose checksum matched.
    pub frames: u64,
    /// Frames dropped for a checksum that did not match.
    pub checksum_errors: u64,
    /// Bytes that belonged to no good frame (junk, and the bytes of bad frames).
    pub skipped_bytes: u64,
    /// Times the decoder lost and then found the frame boundaries again.
    pub resyncs: u64,
    /// Sub-payloads skipped by their length: unknown ids, or lengths that do not match the id.
    pub skipped_subpayloads: u64,
    /// Payloads whose last sub-payload ran past the end of the frame.
    pub truncated_payloads: u64,
}

impl std::ops::Add for FrameStats {
    type Output = FrameStats;
    /// Counts over two spans (connections) together.
    fn add(self, b: FrameStats) -> FrameStats {
        FrameStats {
            frames: self.frames + b.frames,
            checksum_errors: self.checksum_errors + b.checksum_errors,
            skipped_bytes: self.skipped_bytes + b.skipped_bytes,
            resyncs: self.resyncs + b.resyncs,
            skipped_subpayloads: self.skipped_subpayloads + b.skipped_subpayloads,
            truncated_payloads: self.truncated_payloads + b.truncated_payloads,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
enum FrameState {
    /// Looking for `AA`.
    #[default]
    Header0,
    /// Saw `AA`, want `55`.
    Header1,
    /// Want the length byte.
    Length,
    /// Collecting `len` payload bytes and the checksum.
    Body(usize),
}

/// Streaming frame decoder: the firmware's `PacketFinder` state machine. A frame with a bad
/// checksum is dropped whole and the hunt for `AA 55` resumes at the byte after it, as the
/// reference driver does (it does not rescan inside a bad frame: a frame that starts inside
/// one would be found only if its header happened to follow, so both are counted as lost).
#[derive(Debug, Default)]
pub struct FrameDecoder {
    state: FrameState,
    body: Vec<u8>,
    /// Bytes skipped since the last good frame.
    hunting: u64,
    pub stats: FrameStats,
}

impl FrameDecoder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Feeds bytes; appends the payload of every good frame they complete.
    pub fn push(&mut self, bytes: &[u8], payloads: &mut Vec<Vec<u8>>) {
        for &b in bytes {
            match self.state {
                FrameState::Header0 => {
                    if b == HEADER[0] {
                        self.state = FrameState::Header1;
                    } else {
                        self.skip(1);
                    }
                }
                FrameState::Header1 => {
                    if b == HEADER[1] {
                        self.state = FrameState::Length;
                    } else if b == HEADER[0] {
                        // `AA AA 55`: the second AA may start the frame.
                        self.skip(1);
                    } else {
                        self.skip(2);
                        self.state = FrameState::Header0;
                    }
                }
                FrameState::Length => {
                    self.body.clear();
                    self.body.push(b);
                    self.state = FrameState::Body(b as usize + 1);
                }
                FrameState::Body(remaining) => {
                    self.body.push(b);
                    if remaining > 1 {
                        self.state = FrameState::Body(remaining - 1);
                        continue;
                    }
                    self.state = FrameState::Header0;
                    if checksum(&self.body) == 0 {
                        self.stats.frames += 1;
                        if self.hunting > 0 {
                            self.stats.resyncs += 1;
                            self.hunting = 0;
                        }
                        payloads.push(self.body[1..self.body.len() - 1].to_vec());
                    } else {
                        self.stats.checksum_errors += 1;
                        // The header, the length and the body.
                        let n = self.body.len() as u64 + 2;
                        self.skip(n);
                    }
                }
            }
        }
    }

    /// Bytes held in a frame not yet complete.
    pub fn pending(&self) -> usize {
        match self.state {
            FrameState::Header0 => 0,
            FrameState::Header1 => 1,
            FrameState::Length => 2,
            FrameState::Body(_) => 2 + self.body.len(),
        }
    }

    fn skip(&mut self, n: u64) {
        self.stats.skipped_bytes += n;
        self.hunting += n;
    }
}

/// Basic sensor data (sub-payload 1), as the firmware packs it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct BasicSensorData {
    /// Firmware clock, milliseconds; wraps at 65536.
    pub timestamp_ms: u16,
    /// 0x01 right, 0x02 centre, 0x04 left.
    pub bumper: u8,
    /// 0x01 right, 0x02 left.
    pub wheel_drop: u8,
    /// 0x01 right, 0x02 centre, 0x04 left.
    pub cliff: u8,
    /// Encoder ticks; wrap at 65536, forward counts up.
    pub left_encoder: u16,
    pub right_encoder: u16,
    pub left_pwm: i8,
    pub right_pwm: i8,
    /// 0x01, 0x02, 0x04: buttons B0, B1, B2.
    pub buttons: u8,
    /// 0 discharging, 2 docking charged, 6 docking charging, 18 adapter charged, 22 adapter
    /// charging.
    pub charger: u8,
    /// Battery voltage, tenths of a volt.
    pub battery_dv: u8,
    /// 0x01 left, 0x02 right.
    pub over_current: u8,
}

/// What the charger byte says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ChargerState {
    Discharging,
    Charged,
    Charging,
    Unknown,
}

impl BasicSensorData {
    pub const LEN: usize = 15;

    pub fn battery_v(&self) -> f64 {
        self.battery_dv as f64 / 10.0
    }

    /// Whether the charger byte says the adapter (not the dock) is plugged in.
    pub fn on_adapter(&self) -> bool {
        self.charger & 0x10 != 0
    }

    pub fn charger_state(&self) -> ChargerState {
        match self.charger & 0x0F {
            0 => ChargerState::Discharging,
            2 => ChargerState::Charged,
            6 => ChargerState::Charging,
            _ => ChargerState::Unknown,
        }
    }

    fn decode(d: &[u8]) -> Self {
        BasicSensorData {
            timestamp_ms: u16::from_le_bytes([d[0], d[1]]),
            bumper: d[2],
            wheel_drop: d[3],
            cliff: d[4],
            left_encoder: u16::from_le_bytes([d[5], d[6]]),
            right_encoder: u16::from_le_bytes([d[7], d[8]]),
            left_pwm: d[9] as i8,
            right_pwm: d[10] as i8,
            buttons: d[11],
            charger: d[12],
            battery_dv: d[13],
            over_current: d[14],
        }
    }

    fn encode(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.timestamp_ms.to_le_bytes());
        out.extend_from_slice(&[self.bumper, self.wheel_drop, self.cliff]);
        out.extend_from_slice(&self.left_encoder.to_le_bytes());
        out.extend_from_slice(&self.right_encoder.to_le_bytes());
        out.extend_from_slice(&[
            self.left_pwm as u8,
            self.right_pwm as u8,
            self.buttons,
            self.charger,
            self.battery_dv,
            self.over_current,
        ]);
    }
}

/// Inertial sensor (sub-payload 4): the gyro's integrated heading and its rate.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct InertialData {
    /// Heading, hundredths of a degree (counter-clockwise positive).
    pub angle_cdeg: i16,
    /// Yaw rate, hundredths of a degree per second.
    pub angle_rate_cdeg_s: i16,
}

impl InertialData {
    pub const LEN: usize = 7;

    pub fn angle_rad(&self) -> f64 {
        (self.angle_cdeg as f64 / 100.0).to_radians()
    }

    pub fn angle_rate_rad_s(&self) -> f64 {
        (self.angle_rate_cdeg_s as f64 / 100.0).to_radians()
    }
}

/// A hardware or firmware version.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Version {
    pub major: u8,
    pub minor: u8,
    pub patch: u8,
}

impl std::fmt::Display for Version {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}.{}.{}", self.major, self.minor, self.patch)
    }
}

/// Controller gains (sub-payload 21, and the set-gain command): P, I, D times 1000.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct ControllerGains {
    /// 0 factory default, 1 user configured.
    pub kind: u8,
    pub p: u32,
    pub i: u32,
    pub d: u32,
}

impl ControllerGains {
    fn decode(d: &[u8]) -> Self {
        let u = |i: usize| u32::from_le_bytes([d[i], d[i + 1], d[i + 2], d[i + 3]]);
        ControllerGains {
            kind: d[0],
            p: u(1),
            i: u(5),
            d: u(9),
        }
    }

    fn encode(&self, out: &mut Vec<u8>) {
        out.push(self.kind);
        for v in [self.p, self.i, self.d] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
}

/// One feedback sub-payload.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum Feedback {
    BasicSensor(BasicSensorData),
    /// Right, central, left docking signal bits.
    DockingIr([u8; 3]),
    Inertial(InertialData),
    /// Right, central, left cliff sensor readings, 0-4095.
    Cliff([u16; 3]),
    /// Left and right motor current, tens of milliamps.
    Current([u8; 2]),
    HardwareVersion(Version),
    FirmwareVersion(Version),
    /// Raw gyro samples: frame id and (x, y, z) at 0.00875 deg/s per digit.
    RawGyro {
        frame_id: u8,
        samples: Vec<[i16; 3]>,
    },
    /// Digital inputs and four analog inputs.
    GpInput {
        digital: u16,
        analog: [u16; 4],
    },
    /// Unique device id, three words.
    Udid([u32; 3]),
    ControllerInfo(ControllerGains),
}

impl Feedback {
    /// The sub-payload id this feedback travels under.
    pub fn id(&self) -> u8 {
        match self {
            Feedback::BasicSensor(_) => feedback::BASIC_SENSOR,
            Feedback::DockingIr(_) => feedback::DOCKING_IR,
            Feedback::Inertial(_) => feedback::INERTIAL,
            Feedback::Cliff(_) => feedback::CLIFF,
            Feedback::Current(_) => feedback::CURRENT,
            Feedback::HardwareVersion(_) => feedback::HARDWARE_VERSION,
            Feedback::FirmwareVersion(_) => feedback::FIRMWARE_VERSION,
            Feedback::RawGyro { .. } => feedback::RAW_GYRO,
            Feedback::GpInput { .. } => feedback::GP_INPUT,
            Feedback::Udid(_) => feedback::UDID,
            Feedback::ControllerInfo(_) => feedback::CONTROLLER_INFO,
        }
    }

    /// Decodes one sub-payload's data; `None` when its length does not match the id (or the
    /// id is unknown), so that the caller skips it by its length.
    pub fn decode(id: u8, d: &[u8]) -> Option<Feedback> {
        let u16_at = |i: usize| u16::from_le_bytes([d[i], d[i + 1]]);
        let version = || Version {
            patch: d[0],
            minor: d[1],
            major: d[2],
        };
        Some(match (id, d.len()) {
            (feedback::BASIC_SENSOR, BasicSensorData::LEN) => {
                Feedback::BasicSensor(BasicSensorData::decode(d))
            }
            (feedback::DOCKING_IR, 3) => Feedback::DockingIr([d[0], d[1], d[2]]),
            (feedback::INERTIAL, InertialData::LEN) => Feedback::Inertial(InertialData {
                angle_cdeg: u16_at(0) as i16,
                angle_rate_cdeg_s: u16_at(2) as i16,
            }),
            (feedback::CLIFF, 6) => Feedback::Cliff([u16_at(0), u16_at(2), u16_at(4)]),
            (feedback::CURRENT, 2) => Feedback::Current([d[0], d[1]]),
            (feedback::HARDWARE_VERSION, 4) => Feedback::HardwareVersion(version()),
            (feedback::FIRMWARE_VERSION, 4) => Feedback::FirmwareVersion(version()),
            (feedback::RAW_GYRO, n)
                if n >= 2 && d[1].is_multiple_of(3) && n == 2 + 2 * d[1] as usize =>
            {
                let samples = (0..d[1] as usize / 3)
                    .map(|k| {
                        let at = 2 + 6 * k;
                        [
                            u16_at(at) as i16,
                            u16_at(at + 2) as i16,
                            u16_at(at + 4) as i16,
                        ]
                    })
                    .collect();
                Feedback::RawGyro {
                    frame_id: d[0],
                    samples,
                }
            }
            (feedback::GP_INPUT, 16) => Feedback::GpInput {
                digital: u16_at(0),
                analog: [u16_at(2), u16_at(4), u16_at(6), u16_at(8)],
            },
            (feedback::UDID, 12) => {
                let w = |i: usize| u32::from_le_bytes([d[i], d[i + 1], d[i + 2], d[i + 3]]);
                Feedback::Udid([w(0), w(4), w(8)])
            }
            (feedback::CONTROLLER_INFO, 13) => Feedback::ControllerInfo(ControllerGains::decode(d)),
            _ => return None,
        })
    }

    /// Appends the sub-payload (id, length, data).
    pub fn encode(&self, out: &mut Vec<u8>) {
        out.push(self.id());
        let len_at = out.len();
        out.push(0);
        match self {
            Feedback::BasicSensor(b) => b.encode(out),
            Feedback::DockingIr(d) => out.extend_from_slice(d),
            Feedback::Inertial(i) => {
                out.extend_from_slice(&i.angle_cdeg.to_le_bytes());
                out.extend_from_slice(&i.angle_rate_cdeg_s.to_le_bytes());
                out.extend_from_slice(&[0, 0, 0]);
            }
            Feedback::Cliff(c) => c
                .iter()
                .for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
            Feedback::Current(c) => out.extend_from_slice(c),
            Feedback::HardwareVersion(v) | Feedback::FirmwareVersion(v) => {
                out.extend_from_slice(&[v.patch, v.minor, v.major, 0])
            }
            Feedback::RawGyro { frame_id, samples } => {
                out.push(*frame_id);
                out.push((samples.len() * 3) as u8);
                for s in samples {
                    s.iter()
                        .for_each(|v| out.extend_from_slice(&v.to_le_bytes()));
                }
            }
            Feedback::GpInput { digital, analog } => {
                out.extend_from_slice(&digital.to_le_bytes());
                analog
                    .iter()
                    .for_each(|v| out.extend_from_slice(&v.to_le_bytes()));
                out.extend_from_slice(&[0, 0, 0, 0, 0, 0]);
            }
            Feedback::Udid(w) => w
                .iter()
                .for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
            Feedback::ControllerInfo(g) => g.encode(out),
        }
        out[len_at] = (out.len() - len_at - 1) as u8;
    }
}

/// Splits a payload into `(id, data)` sub-payloads, skipping by length as `Kobuki::fixPayload`
/// does. A last sub-payload that runs past the end is dropped and counted.
fn subpayloads<'a>(payload: &'a [u8], stats: &mut FrameStats) -> Vec<(u8, &'a [u8])> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < payload.len() {
        if at + 2 > payload.len() {
            stats.truncated_payloads += 1;
            break;
        }
        let (id, len) = (payload[at], payload[at + 1] as usize);
        let end = at + 2 + len;
        if end > payload.len() {
            stats.truncated_payloads += 1;
            break;
        }
        out.push((id, &payload[at + 2..end]));
        at = end;
    }
    out
}

/// Decodes a feedback payload. Unknown ids and sub-payloads of the wrong length are skipped by
/// their length and counted.
pub fn decode_feedback(payload: &[u8], stats: &mut FrameStats) -> Vec<Feedback> {
    let mut out = Vec::new();
    for (id, data) in subpayloads(payload, stats) {
        match Feedback::decode(id, data) {
            Some(f) => out.push(f),
            None => stats.skipped_subpayloads += 1,
        }
    }
    out
}

/// Encodes feedback as one frame.
pub fn encode_feedback(items: &[Feedback]) -> Vec<u8> {
    let mut payload = Vec::with_capacity(96);
    for f in items {
        f.encode(&mut payload);
    }
    encode_frame(&payload)
}

/// One command sub-payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Command {
    /// Speed (mm/s) and radius (mm) as the firmware takes them; see [`base_control`].
    BaseControl {
        speed_mm_s: i16,
        radius_mm: i16,
    },
    /// A note (the firmware's period value) for `duration_ms`.
    Sound {
        note: u16,
        duration_ms: u8,
    },
    /// One of the firmware's sequences, 0-6.
    SoundSequence(u8),
    /// Ask for the version and id sub-payloads ([`request`] flags).
    RequestExtra(u16),
    /// Digital outputs, power rails and LEDs.
    GpOutput(u16),
    SetControllerGain(ControllerGains),
    GetControllerGain,
}

impl Command {
    pub fn id(&self) -> u8 {
        match self {
            Command::BaseControl { .. } => command::BASE_CONTROL,
            Command::Sound { .. } => command::SOUND,
            Command::SoundSequence(_) => command::SOUND_SEQUENCE,
            Command::RequestExtra(_) => command::REQUEST_EXTRA,
            Command::GpOutput(_) => command::GP_OUTPUT,
            Command::SetControllerGain(_) => command::SET_CONTROLLER_GAIN,
            Command::GetControllerGain => command::GET_CONTROLLER_GAIN,
        }
    }

    /// Appends the sub-payload (id, length, data).
    pub fn encode(&self, out: &mut Vec<u8>) {
        out.push(self.id());
        let len_at = out.len();
        out.push(0);
        match *self {
            Command::BaseControl {
                speed_mm_s,
                radius_mm,
            } => {
                out.extend_from_slice(&speed_mm_s.to_le_bytes());
                out.extend_from_slice(&radius_mm.to_le_bytes());
            }
            Command::Sound { note, duration_ms } => {
                out.extend_from_slice(&note.to_le_bytes());
                out.push(duration_ms);
            }
            Command::SoundSequence(s) => out.push(s),
            Command::RequestExtra(flags) => out.extend_from_slice(&flags.to_le_bytes()),
            Command::GpOutput(v) => out.extend_from_slice(&v.to_le_bytes()),
            Command::SetControllerGain(g) => g.encode(out),
            // The firmware expects one (unused) byte.
            Command::GetControllerGain => out.push(0),
        }
        out[len_at] = (out.len() - len_at - 1) as u8;
    }

    /// Decodes one command sub-payload (the base's side); `None` for an unknown id or a length
    /// that does not match it.
    pub fn decode(id: u8, d: &[u8]) -> Option<Command> {
        let u16_at = |i: usize| u16::from_le_bytes([d[i], d[i + 1]]);
        Some(match (id, d.len()) {
            (command::BASE_CONTROL, 4) => Command::BaseControl {
                speed_mm_s: u16_at(0) as i16,
                radius_mm: u16_at(2) as i16,
            },
            (command::SOUND, 3) => Command::Sound {
                note: u16_at(0),
                duration_ms: d[2],
            },
            (command::SOUND_SEQUENCE, 1) => Command::SoundSequence(d[0]),
            (command::REQUEST_EXTRA, 2) => Command::RequestExtra(u16_at(0)),
            (command::GP_OUTPUT, 2) => Command::GpOutput(u16_at(0)),
            (command::SET_CONTROLLER_GAIN, 13) => {
                Command::SetControllerGain(ControllerGains::decode(d))
            }
            (command::GET_CONTROLLER_GAIN, 1) => Command::GetControllerGain,
            _ => return None,
        })
    }
}

/// Encodes commands as one frame.
pub fn encode_commands(commands: &[Command]) -> Vec<u8> {
    let mut payload = Vec::with_capacity(16);
    for c in commands {
        c.encode(&mut payload);
    }
    encode_frame(&payload)
}

/// Decodes a command payload (the base's side). Unknown or malformed sub-payloads are skipped
/// by their length and counted.
pub fn decode_commands(payload: &[u8], stats: &mut FrameStats) -> Vec<Command> {
    let mut out = Vec::new();
    for (id, data) in subpayloads(payload, stats) {
        match Command::decode(id, data) {
            Some(c) => out.push(c),
            None => stats.skipped_subpayloads += 1,
        }
    }
    out
}

fn clamp_s16(v: f64) -> i16 {
    v.round().clamp(i16::MIN as f64, i16::MAX as f64) as i16
}

/// The base-control command for linear velocity `v` (m/s) and angular velocity `w` (rad/s),
/// with the wheel base `b` (m): `DiffDrive::velocityCommands` of kobuki_driver.
///
/// - |w| < 1e-4: radius 0 (straight), speed 1000 v;
/// - pure rotation, or a turning radius of at most 1 mm: radius 1, speed 1000 b w / 2 (the
///   right wheel's speed);
/// - otherwise radius r = 1000 v / w, and speed the outer wheel's, (r + b/2) w for r > 0 or
///   (r - b/2) w for r < 0 (in mm).
pub fn base_control(v: f64, w: f64, wheel_base_m: f64) -> Command {
    let (speed, radius) = if w.abs() < 1e-4 {
        (1000.0 * v, 0.0)
    } else {
        let r = 1000.0 * v / w;
        if v.abs() < 1e-4 || r.abs() <= 1.0 {
            (1000.0 * wheel_base_m * w / 2.0, 1.0)
        } else {
            let half = 1000.0 * wheel_base_m / 2.0;
            let speed = if r > 0.0 {
                (r + half) * w
            } else {
                (r - half) * w
            };
            (speed, r)
        }
    };
    Command::BaseControl {
        speed_mm_s: clamp_s16(speed),
        radius_mm: clamp_s16(radius),
    }
}

/// The wheel speeds (left, right; m/s) the firmware drives for a base-control command: the
/// inverse of [`base_control`].
pub fn wheel_speeds(speed_mm_s: i16, radius_mm: i16, wheel_base_m: f64) -> (f64, f64) {
    let speed = speed_mm_s as f64 / 1000.0;
    let half = wheel_base_m / 2.0;
    match radius_mm {
        0 => (speed, speed),
        // Spin in place: `speed` is the right wheel's.
        1 => (-speed, speed),
        r => {
            let r = r as f64 / 1000.0;
            // `speed` is the outer wheel's, at r + b/2 (r > 0) or r - b/2 (r < 0).
            let w = speed / if r > 0.0 { r + half } else { r - half };
            (w * (r - half), w * (r + half))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(s: &str) -> Vec<u8> {
        s.split_whitespace()
            .map(|b| u8::from_str_radix(b, 16).unwrap())
            .collect()
    }

    #[test]
    fn the_reference_command_examples_encode_byte_for_byte() {
        let b = 0.230;
        // 100 mm/s straight.
        assert_eq!(
            encode_commands(&[base_control(0.1, 0.0, b)]),
            hex("AA 55 06 01 04 64 00 00 00 67")
        );
        // 1 rad/s spin: speed 1000 * 0.23 * 1 / 2 = 115 = 0x73, radius 1.
        assert_eq!(
            encode_commands(&[base_control(0.0, 1.0, b)]),
            hex("AA 55 06 01 04 73 00 01 00 71")
        );
        // Stop.
        assert_eq!(
            encode_commands(&[base_control(0.0, 0.0, b)]),
            hex("AA 55 06 01 04 00 00 00 00 03")
        );
    }

    #[test]
    fn the_reference_examples_decode_as_the_commands_they_are() {
        let mut dec = FrameDecoder::new();
        let mut payloads = Vec::new();
        let mut bytes = hex("AA 55 06 01 04 64 00 00 00 67");
        bytes.extend(hex("AA 55 06 01 04 73 00 01 00 71"));
        dec.push(&bytes, &mut payloads);
        let mut stats = FrameStats::default();
        let cmds: Vec<Command> = payloads
            .iter()
            .flat_map(|p| decode_commands(p, &mut stats))
            .collect();
        assert_eq!(
            cmds,
            vec![
                Command::BaseControl {
                    speed_mm_s: 100,
                    radius_mm: 0
                },
                Command::BaseControl {
                    speed_mm_s: 115,
                    radius_mm: 1
                }
            ]
        );
        assert_eq!(dec.stats.frames, 2);
        assert_eq!(dec.stats.skipped_bytes, 0);
    }

    #[test]
    fn base_control_maps_arcs_as_the_reference_and_inverts_to_the_wheel_speeds() {
        let b = 0.230;
        // 0.2 m/s on a 0.5 m radius to the left: r = 500 mm, outer wheel (500 + 115) * 0.4.
        match base_control(0.2, 0.4, b) {
            Command::BaseControl {
                speed_mm_s,
                radius_mm,
            } => {
                assert_eq!(radius_mm, 500);
                assert_eq!(speed_mm_s, 246);
            }
            c => panic!("{c:?}"),
        }
        // To the right: r = -500, speed (r - 115) * w = (-615) * (-0.4) = 246.
        match base_control(0.2, -0.4, b) {
            Command::BaseControl {
                speed_mm_s,
                radius_mm,
            } => assert_eq!((speed_mm_s, radius_mm), (246, -500)),
            c => panic!("{c:?}"),
        }
        // Backwards on an arc, both ways, and spins: the firmware's wheel speeds give back
        // v and w (to the command's millimetre rounding).
        for (v, w) in [
            (0.2, 0.4),
            (0.2, -0.4),
            (-0.15, 0.3),
            (-0.15, -0.3),
            (0.0, -1.2),
            (0.3, 0.0),
            (0.05, 2.0),
        ] {
            let Command::BaseControl {
                speed_mm_s,
                radius_mm,
            } = base_control(v, w, b)
            else {
                unreachable!()
            };
            let (l, r) = wheel_speeds(speed_mm_s, radius_mm, b);
            let (v2, w2) = ((l + r) / 2.0, (r - l) / b);
            assert!((v2 - v).abs() < 2e-3, "{v} {w}: v {v2}");
            assert!((w2 - w).abs() < 1e-2, "{v} {w}: w {w2}");
        }
        // Out of range values clamp to s16.
        assert_eq!(
            base_control(40.0, 0.0, b),
            Command::BaseControl {
                speed_mm_s: i16::MAX,
                radius_mm: 0
            }
        );
    }

    fn sample_feedback() -> Vec<Feedback> {
        vec![
            Feedback::BasicSensor(BasicSensorData {
                timestamp_ms: 0xFFF0,
                bumper: 0x02,
                wheel_drop: 0,
                cliff: 0x04,
                left_encoder: 65530,
                right_encoder: 12,
                left_pwm: -20,
                right_pwm: 35,
                buttons: 0x01,
                charger: 22,
                battery_dv: 163,
                over_current: 0,
            }),
            Feedback::DockingIr([1, 2, 4]),
            Feedback::Inertial(InertialData {
                angle_cdeg: -9000,
                angle_rate_cdeg_s: 1234,
            }),
            Feedback::Cliff([100, 2000, 4095]),
            Feedback::Current([3, 4]),
            Feedback::RawGyro {
                frame_id: 7,
                samples: vec![[1, -2, 3], [-400, 500, -600]],
            },
            Feedback::GpInput {
                digital: 0x0F,
                analog: [1, 2, 3, 4095],
            },
            Feedback::HardwareVersion(Version {
                major: 1,
                minor: 0,
                patch: 4,
            }),
            Feedback::FirmwareVersion(Version {
                major: 1,
                minor: 2,
                patch: 0,
            }),
            Feedback::Udid([0xDEADBEEF, 7, 0x12345678]),
            Feedback::ControllerInfo(ControllerGains {
                kind: 1,
                p: 100_000,
                i: 100,
                d: 2000,
            }),
        ]
    }

    #[test]
    fn feedback_round_trips_with_the_reference_lengths() {
        let items = sample_feedback();
        let frame = encode_feedback(&items);
        // Reference lengths: basic 15, docking 3, inertial 7, cliff 6, current 2, gyro 2+6N,
        // GP input 16, versions 4, UDID 12, gains 13.
        let expected_payload = (2 + 15)
            + (2 + 3)
            + (2 + 7)
            + (2 + 6)
            + (2 + 2)
            + (2 + 2 + 12)
            + (2 + 16)
            + 2 * (2 + 4)
            + (2 + 12)
            + (2 + 13);
        assert_eq!(frame[2] as usize, expected_payload);
        assert_eq!(&frame[..2], &HEADER);
        let mut dec = FrameDecoder::new();
        let mut payloads = Vec::new();
        dec.push(&frame, &mut payloads);
        assert_eq!(payloads.len(), 1);
        let mut stats = FrameStats::default();
        assert_eq!(decode_feedback(&payloads[0], &mut stats), items);
        assert_eq!(stats, FrameStats::default());
    }

    #[test]
    fn a_basic_sensor_payload_decodes_field_by_field() {
        // timestamp 0x1234, bumper C, no drop, cliff L, encoders 0x0102 / 0xFFFE, pwm -1 / 5,
        // B1, adapter charging, 16.2 V, right over current.
        let data = hex("34 12 02 00 04 02 01 FE FF FF 05 02 16 A2 02");
        let Some(Feedback::BasicSensor(b)) = Feedback::decode(1, &data) else {
            panic!()
        };
        assert_eq!(b.timestamp_ms, 0x1234);
        assert_eq!((b.bumper, b.wheel_drop, b.cliff), (2, 0, 4));
        assert_eq!((b.left_encoder, b.right_encoder), (0x0102, 0xFFFE));
        assert_eq!((b.left_pwm, b.right_pwm), (-1, 5));
        assert_eq!(b.buttons, 2);
        assert!(b.on_adapter());
        assert_eq!(b.charger_state(), ChargerState::Charging);
        assert!((b.battery_v() - 16.2).abs() < 1e-9);
        assert_eq!(b.over_current, 2);
        // Inertial: -90.00 degrees, 12.34 deg/s.
        let Some(Feedback::Inertial(i)) = Feedback::decode(4, &hex("D8 DC D2 04 00 00 00")) else {
            panic!()
        };
        assert!((i.angle_rad() + std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((i.angle_rate_rad_s() - 12.34f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn unknown_and_misfit_subpayloads_are_skipped_by_length() {
        let mut payload = Vec::new();
        // An unknown id 99 with 3 bytes, then a current sub-payload of the wrong length, then a
        // good inertial one, then a truncated one.
        payload.extend(hex("63 03 01 02 03"));
        payload.extend(hex("06 03 01 02 03"));
        Feedback::Inertial(InertialData {
            angle_cdeg: 500,
            angle_rate_cdeg_s: -5,
        })
        .encode(&mut payload);
        payload.extend(hex("01 0F 00 00"));
        let mut stats = FrameStats::default();
        let got = decode_feedback(&payload, &mut stats);
        assert_eq!(
            got,
            vec![Feedback::Inertial(InertialData {
                angle_cdeg: 500,
                angle_rate_cdeg_s: -5
            })]
        );
        assert_eq!(stats.skipped_subpayloads, 2);
        assert_eq!(stats.truncated_payloads, 1);
    }

    #[test]
    fn a_bad_checksum_drops_the_frame_and_the_hunt_resumes_after_it() {
        let good = encode_feedback(&sample_feedback()[..3]);
        let mut bad = good.clone();
        let last = bad.len() - 1;
        bad[last] ^= 0x40;
        let mut stream = hex("00 AA 13 AA");
        stream.extend(&good);
        stream.extend(&bad);
        stream.extend(&good);
        // A frame cut short by a lost byte swallows the header of the next one: both are lost,
        // as in the reference driver, and the third is found.
        let mut short = good.clone();
        short.remove(10);
        stream.extend(&short);
        stream.extend(&good);
        stream.extend(&good);
        stream.extend(&good);
        let mut dec = FrameDecoder::new();
        let mut payloads = Vec::new();
        // Byte by byte: the decoder keeps its state across pushes.
        for b in &stream {
            dec.push(std::slice::from_ref(b), &mut payloads);
        }
        assert_eq!(payloads.len(), 4);
        assert!(payloads.iter().all(|p| p[..] == good[3..good.len() - 1]));
        assert_eq!(dec.stats.frames, 4);
        assert_eq!(dec.stats.checksum_errors, 2);
        assert_eq!(dec.stats.resyncs, 3);
        // The junk, the bad frame whole, the short frame and the good one it swallowed.
        assert_eq!(
            dec.stats.skipped_bytes as usize,
            4 + bad.len() + short.len() + good.len()
        );
        assert_eq!(dec.pending(), 0);
    }

    #[test]
    fn random_bytes_never_panic_and_yield_almost_nothing() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let bytes: Vec<u8> = (0..200_000).map(|_| rng.random()).collect();
        let mut dec = FrameDecoder::new();
        let mut payloads = Vec::new();
        dec.push(&bytes, &mut payloads);
        let mut stats = FrameStats::default();
        for p in &payloads {
            decode_feedback(p, &mut stats);
        }
        // A random frame needs AA 55 (1 in 65536) and a checksum (1 in 256).
        assert!(payloads.len() < 5, "{}", payloads.len());
        assert!(dec.stats.skipped_bytes > 190_000);
    }
}
