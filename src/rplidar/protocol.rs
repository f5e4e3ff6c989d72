//! RPLiDAR serial protocol: requests, response descriptors and single-reply payloads, both
//! ways (the driver encodes requests and decodes replies; the emulator does the opposite).
//!
//! Facts from `shared/reference/rplidar-protocol.md` (sections 1.2-1.4); multi-byte fields are
//! little-endian throughout. Nothing here does I/O.

use std::fmt;

/// First byte of every request and of every response descriptor.
pub const SYNC: u8 = 0xA5;
/// Second byte of a response descriptor.
pub const DESCRIPTOR_SYNC: u8 = 0x5A;
/// Length of a response descriptor: `A5 5A <u32 len|mode> <type>`.
pub const DESCRIPTOR_LEN: usize = 7;
/// Bit 7 of a command byte: the request carries a payload and a checksum.
const HAS_PAYLOAD: u8 = 0x80;

/// Request command bytes (`sl_lidar_cmd.h`).
pub mod cmd {
    pub const STOP: u8 = 0x25;
    pub const RESET: u8 = 0x40;
    pub const SCAN: u8 = 0x20;
    pub const FORCE_SCAN: u8 = 0x21;
    pub const EXPRESS_SCAN: u8 = 0x82;
    pub const HQ_SCAN: u8 = 0x83;
    pub const GET_INFO: u8 = 0x50;
    pub const GET_HEALTH: u8 = 0x52;
    pub const GET_SAMPLERATE: u8 = 0x59;
    pub const GET_LIDAR_CONF: u8 = 0x84;
    pub const SET_LIDAR_CONF: u8 = 0x85;
    pub const SET_MOTOR_PWM: u8 = 0xF0;
    pub const HQ_MOTOR_SPEED_CTRL: u8 = 0xA8;
    pub const GET_ACC_BOARD_FLAG: u8 = 0xFF;
    pub const NEW_BAUDRATE_CONFIRM: u8 = 0x90;
}

/// Response data types (the descriptor's last byte).
pub mod ans {
    pub const DEVINFO: u8 = 0x04;
    pub const DEVHEALTH: u8 = 0x06;
    pub const SAMPLE_RATE: u8 = 0x15;
    pub const GET_LIDAR_CONF: u8 = 0x20;
    pub const SET_LIDAR_CONF: u8 = 0x21;
    pub const ACC_BOARD_FLAG: u8 = 0xFF;
    pub const MEASUREMENT: u8 = 0x81;
    pub const CAPSULED: u8 = 0x82;
    pub const HQ: u8 = 0x83;
    pub const ULTRA_CAPSULED: u8 = 0x84;
    pub const DENSE_CAPSULED: u8 = 0x85;
    pub const ULTRA_DENSE_CAPSULED: u8 = 0x86;
}

/// `GET_LIDAR_CONF` types (`SL_LIDAR_CONF_*`).
pub mod conf {
    pub const DESIRED_ROT_FREQ: u32 = 0x01;
    pub const MIN_ROT_FREQ: u32 = 0x04;
    pub const MAX_ROT_FREQ: u32 = 0x05;
    pub const SCAN_MODE_COUNT: u32 = 0x70;
    pub const SCAN_MODE_US_PER_SAMPLE: u32 = 0x71;
    pub const SCAN_MODE_MAX_DISTANCE: u32 = 0x74;
    pub const SCAN_MODE_ANS_TYPE: u32 = 0x75;
    pub const SCAN_MODE_TYPICAL: u32 = 0x7C;
    pub const SCAN_MODE_NAME: u32 = 0x7F;
}

/// XOR of every byte (the request checksum covers the sync byte, command and size too).
pub fn xor_checksum(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0, |acc, b| acc ^ b)
}

/// Encodes a request: `A5 cmd` alone, or `A5 cmd size payload checksum` when bit 7 of `cmd` is
/// set. A payload-less command with bit 7 set gets an empty payload, as the SDK sends it.
pub fn encode_request(command: u8, payload: &[u8]) -> Vec<u8> {
    let mut out = vec![SYNC, command];
    if command & HAS_PAYLOAD != 0 {
        debug_assert!(
            payload.len() <= 255,
            "request payloads are at most 255 bytes"
        );
        out.push(payload.len() as u8);
        out.extend_from_slice(payload);
        out.push(xor_checksum(&out));
    }
    out
}

/// `GET_LIDAR_CONF` request for `conf_type`, with the scan-mode id for per-mode types.
pub fn encode_get_conf(conf_type: u32, mode: Option<u16>) -> Vec<u8> {
    let mut payload = conf_type.to_le_bytes().to_vec();
    if let Some(m) = mode {
        payload.extend_from_slice(&m.to_le_bytes());
    }
    encode_request(cmd::GET_LIDAR_CONF, &payload)
}

/// `EXPRESS_SCAN` request: legacy devices use mode 0, conf-capable ones the scan-mode id.
pub fn encode_express_scan(mode: u8) -> Vec<u8> {
    encode_request(cmd::EXPRESS_SCAN, &[mode, 0, 0, 0, 0])
}

/// `SET_MOTOR_PWM` (A2/A3 with the accessory board).
pub fn encode_motor_pwm(pwm: u16) -> Vec<u8> {
    encode_request(cmd::SET_MOTOR_PWM, &pwm.to_le_bytes())
}

/// `HQ_MOTOR_SPEED_CTRL` (built-in motor control, S-series).
pub fn encode_motor_rpm(rpm: u16) -> Vec<u8> {
    encode_request(cmd::HQ_MOTOR_SPEED_CTRL, &rpm.to_le_bytes())
}

/// A request as the device sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Request {
    pub command: u8,
    pub payload: Vec<u8>,
}

impl Request {
    pub fn name(&self) -> &'static str {
        command_name(self.command)
    }

    /// The first four payload bytes as a little-endian u32 (the conf type of conf requests).
    pub fn payload_u32(&self, at: usize) -> Option<u32> {
        let b = self.payload.get(at..at + 4)?;
        Some(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    pub fn payload_u16(&self, at: usize) -> Option<u16> {
        let b = self.payload.get(at..at + 2)?;
        Some(u16::from_le_bytes([b[0], b[1]]))
    }
}

/// Human name of a command byte, for logs and errors.
pub fn command_name(command: u8) -> &'static str {
    match command {
        cmd::STOP => "STOP",
        cmd::RESET => "RESET",
        cmd::SCAN => "SCAN",
        cmd::FORCE_SCAN => "FORCE_SCAN",
        cmd::EXPRESS_SCAN => "EXPRESS_SCAN",
        cmd::HQ_SCAN => "HQ_SCAN",
        cmd::GET_INFO => "GET_INFO",
        cmd::GET_HEALTH => "GET_HEALTH",
        cmd::GET_SAMPLERATE => "GET_SAMPLERATE",
        cmd::GET_LIDAR_CONF => "GET_LIDAR_CONF",
        cmd::SET_LIDAR_CONF => "SET_LIDAR_CONF",
        cmd::SET_MOTOR_PWM => "SET_MOTOR_PWM",
        cmd::HQ_MOTOR_SPEED_CTRL => "HQ_MOTOR_SPEED_CTRL",
        cmd::GET_ACC_BOARD_FLAG => "GET_ACC_BOARD_FLAG",
        cmd::NEW_BAUDRATE_CONFIRM => "NEW_BAUDRATE_CONFIRM",
        _ => "unknown",
    }
}

/// Whether `command` is one a host sends (used to tell host bytes from device bytes in a
/// capture of both directions).
pub fn is_known_command(command: u8) -> bool {
    command_name(command) != "unknown"
}

/// What parsing a request from the head of a byte buffer found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RequestParse {
    /// A whole request, and how many bytes it took.
    Request(Request, usize),
    /// The buffer starts like a request but more bytes are needed.
    Incomplete,
    /// Not a request at this position (wrong sync, unknown command or bad checksum).
    Invalid,
}

/// Parses one request at the start of `buf` (no resynchronisation: see [`RequestDecoder`]).
pub fn parse_request(buf: &[u8]) -> RequestParse {
    if buf.is_empty() {
        return RequestParse::Incomplete;
    }
    if buf[0] != SYNC {
        return RequestParse::Invalid;
    }
    let Some(&command) = buf.get(1) else {
        return RequestParse::Incomplete;
    };
    if !is_known_command(command) {
        return RequestParse::Invalid;
    }
    if command & HAS_PAYLOAD == 0 {
        return RequestParse::Request(
            Request {
                command,
                payload: Vec::new(),
            },
            2,
        );
    }
    let Some(&size) = buf.get(2) else {
        return RequestParse::Incomplete;
    };
    let total = 3 + size as usize + 1;
    if buf.len() < total {
        return RequestParse::Incomplete;
    }
    if xor_checksum(&buf[..total - 1]) != buf[total - 1] {
        return RequestParse::Invalid;
    }
    RequestParse::Request(
        Request {
            command,
            payload: buf[3..total - 1].to_vec(),
        },
        total,
    )
}

/// Splits a host-to-device byte stream into requests, skipping (and counting) bytes that do not
/// form one. Used by the emulator.
#[derive(Debug, Default)]
pub struct RequestDecoder {
    buf: Vec<u8>,
    pub skipped_bytes: u64,
}

impl RequestDecoder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Feeds bytes and returns the whole requests they complete.
    pub fn push(&mut self, bytes: &[u8]) -> Vec<Request> {
        self.buf.extend_from_slice(bytes);
        let mut out = Vec::new();
        let mut pos = 0;
        while pos < self.buf.len() {
            match parse_request(&self.buf[pos..]) {
                RequestParse::Request(r, n) => {
                    out.push(r);
                    pos += n;
                }
                RequestParse::Incomplete => break,
                RequestParse::Invalid => {
                    self.skipped_bytes += 1;
                    pos += 1;
                }
            }
        }
        self.buf.drain(..pos);
        out
    }
}

/// Send mode of a response: one reply, or records until the next command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SendMode {
    Single,
    Loop,
}

/// A response descriptor `A5 5A <len:30|mode:2> <type>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Descriptor {
    pub length: u32,
    pub mode: SendMode,
    pub data_type: u8,
}

impl Descriptor {
    pub fn single(data_type: u8, length: u32) -> Self {
        Descriptor {
            length,
            mode: SendMode::Single,
            data_type,
        }
    }

    pub fn looping(data_type: u8, length: u32) -> Self {
        Descriptor {
            length,
            mode: SendMode::Loop,
            data_type,
        }
    }

    pub fn encode(&self) -> [u8; DESCRIPTOR_LEN] {
        let mode_bits: u32 = match self.mode {
            SendMode::Single => 0,
            SendMode::Loop => 1,
        };
        let word = (self.length & 0x3FFF_FFFF) | (mode_bits << 30);
        let w = word.to_le_bytes();
        [
            SYNC,
            DESCRIPTOR_SYNC,
            w[0],
            w[1],
            w[2],
            w[3],
            self.data_type,
        ]
    }

    /// Decodes 7 bytes starting with `A5 5A`; `None` if the sync bytes are wrong.
    pub fn decode(b: &[u8]) -> Option<Descriptor> {
        if b.len() < DESCRIPTOR_LEN || b[0] != SYNC || b[1] != DESCRIPTOR_SYNC {
            return None;
        }
        let word = u32::from_le_bytes([b[2], b[3], b[4], b[5]]);
        let mode = match word >> 30 {
            0 => SendMode::Single,
            1 => SendMode::Loop,
            _ => return None,
        };
        Some(Descriptor {
            length: word & 0x3FFF_FFFF,
            mode,
            data_type: b[6],
        })
    }

    /// Whether this descriptor is one a device sends: a known type with its length. The
    /// descriptor has no checksum, so this is the only guard against junk that starts `A5 5A`.
    pub fn is_plausible(&self) -> bool {
        let len = self.length;
        match (self.mode, self.data_type) {
            (SendMode::Loop, ans::MEASUREMENT) => len == 5,
            (SendMode::Loop, ans::CAPSULED | ans::DENSE_CAPSULED) => len == 84,
            (SendMode::Loop, ans::ULTRA_CAPSULED) => len == 132,
            (SendMode::Loop, ans::ULTRA_DENSE_CAPSULED) => len == 170,
            (SendMode::Loop, ans::HQ) => len == 781,
            (SendMode::Single, ans::DEVINFO) => len == 20,
            (SendMode::Single, ans::DEVHEALTH) => len == 3,
            (SendMode::Single, ans::SAMPLE_RATE) => len == 4,
            (SendMode::Single, ans::GET_LIDAR_CONF) => (4..=256).contains(&len),
            (SendMode::Single, ans::SET_LIDAR_CONF) => len == 4 || len == 8,
            (SendMode::Single, ans::ACC_BOARD_FLAG) => len == 4,
            _ => false,
        }
    }
}

/// Device information (`GET_INFO`, 20 bytes).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceInfo {
    pub model: u8,
    pub firmware_major: u8,
    pub firmware_minor: u8,
    pub hardware: u8,
    pub serial: [u8; 16],
}

impl DeviceInfo {
    pub fn decode(b: &[u8]) -> Result<DeviceInfo, PayloadError> {
        need("device info", b, 20)?;
        let fw = u16::from_le_bytes([b[1], b[2]]);
        let mut serial = [0u8; 16];
        serial.copy_from_slice(&b[4..20]);
        Ok(DeviceInfo {
            model: b[0],
            firmware_major: (fw >> 8) as u8,
            firmware_minor: (fw & 0xFF) as u8,
            hardware: b[3],
            serial,
        })
    }

    pub fn encode(&self) -> [u8; 20] {
        let mut out = [0u8; 20];
        out[0] = self.model;
        let fw = ((self.firmware_major as u16) << 8) | self.firmware_minor as u16;
        out[1..3].copy_from_slice(&fw.to_le_bytes());
        out[3] = self.hardware;
        out[4..].copy_from_slice(&self.serial);
        out
    }

    pub fn major_model(&self) -> u8 {
        self.model >> 4
    }

    /// Model name as Slamtec's SDK spells it ("A1M8", "S1", ...).
    pub fn model_name(&self) -> String {
        let (major, minor) = (self.model >> 4, self.model & 0x0F);
        match major {
            1..=3 => format!("A{major}M{minor}"),
            4 => "C1".to_string(),
            6 => "S1".to_string(),
            7 => "S2".to_string(),
            8 => "S3".to_string(),
            9 => "T1".to_string(),
            12 => "M1".to_string(),
            _ => format!("unknown (0x{:02X})", self.model),
        }
    }

    pub fn firmware(&self) -> String {
        format!("{}.{:02}", self.firmware_major, self.firmware_minor)
    }

    /// Serial number as the SDK prints it: 16 bytes in upper-case hex.
    pub fn serial_hex(&self) -> String {
        self.serial.iter().map(|b| format!("{b:02X}")).collect()
    }

    /// Firmware 1.24 or later, or a dToF design, answers `GET_LIDAR_CONF`.
    pub fn supports_conf(&self) -> bool {
        self.major_model() >= 4 || (self.firmware_major, self.firmware_minor) >= (1, 24)
    }

    /// Firmware 1.17 or later answers `GET_SAMPLERATE`.
    pub fn supports_sample_rate(&self) -> bool {
        self.major_model() >= 4 || (self.firmware_major, self.firmware_minor) >= (1, 17)
    }

    /// How the motor is driven (`checkMotorCtrlSupport`), before asking for the accessory
    /// board: A-series use DTR (or PWM with the board), dToF majors 6 and up use rpm.
    pub fn motor_control(&self) -> MotorControl {
        match self.major_model() {
            0..=1 => MotorControl::Dtr,
            2..=5 => MotorControl::DtrOrPwm,
            _ => MotorControl::Rpm,
        }
    }
}

/// Motor control method by model (reference section 1.8).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotorControl {
    /// Serial DTR line: cleared spins, set stops.
    Dtr,
    /// DTR, or `SET_MOTOR_PWM` if `GET_ACC_BOARD_FLAG` reports the accessory board.
    DtrOrPwm,
    /// `HQ_MOTOR_SPEED_CTRL` in rpm.
    Rpm,
}

/// Health status (`GET_HEALTH`, 3 bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Health {
    pub status: u8,
    pub error_code: u16,
}

impl Health {
    pub fn decode(b: &[u8]) -> Result<Health, PayloadError> {
        need("health", b, 3)?;
        Ok(Health {
            status: b[0],
            error_code: u16::from_le_bytes([b[1], b[2]]),
        })
    }

    pub fn encode(&self) -> [u8; 3] {
        let e = self.error_code.to_le_bytes();
        [self.status, e[0], e[1]]
    }

    pub fn status_name(&self) -> &'static str {
        match self.status {
            0 => "ok",
            1 => "warning",
            2 => "error",
            _ => "unknown",
        }
    }
}

impl fmt::Display for Health {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.error_code == 0 {
            write!(f, "{}", self.status_name())
        } else {
            write!(
                f,
                "{} (error 0x{:04X})",
                self.status_name(),
                self.error_code
            )
        }
    }
}

/// Sample durations (`GET_SAMPLERATE`, 4 bytes), microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleRate {
    pub standard_us: u16,
    pub express_us: u16,
}

impl SampleRate {
    pub fn decode(b: &[u8]) -> Result<SampleRate, PayloadError> {
        need("sample rate", b, 4)?;
        Ok(SampleRate {
            standard_us: u16::from_le_bytes([b[0], b[1]]),
            express_us: u16::from_le_bytes([b[2], b[3]]),
        })
    }

    pub fn encode(&self) -> [u8; 4] {
        let s = self.standard_us.to_le_bytes();
        let e = self.express_us.to_le_bytes();
        [s[0], s[1], e[0], e[1]]
    }
}

/// One scan mode as `GET_LIDAR_CONF` describes it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ScanMode {
    pub id: u16,
    pub name: String,
    /// Response type of the mode's records (0x81 standard, 0x82 express, 0x84 ultra, ...).
    pub answer_type: u8,
    pub us_per_sample: f64,
    pub max_distance_m: f64,
}

impl ScanMode {
    /// Whether this crate decodes the mode's records.
    pub fn is_decodable(&self) -> bool {
        is_decodable_answer(self.answer_type)
    }
}

/// Record types whose samples [`crate::rplidar::ResponseDecoder`] decodes. Ultra capsules
/// (0x84) are not among them: their samples come from an optical model we cannot check
/// against a real capture here, so the driver picks another mode instead.
pub fn is_decodable_answer(answer_type: u8) -> bool {
    matches!(
        answer_type,
        ans::MEASUREMENT | ans::CAPSULED | ans::DENSE_CAPSULED
    )
}

/// A conf reply: the echoed type and the data after it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfReply {
    pub conf_type: u32,
    pub data: Vec<u8>,
}

impl ConfReply {
    pub fn decode(b: &[u8]) -> Result<ConfReply, PayloadError> {
        need("lidar conf", b, 4)?;
        Ok(ConfReply {
            conf_type: u32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            data: b[4..].to_vec(),
        })
    }

    pub fn encode(conf_type: u32, data: &[u8]) -> Vec<u8> {
        let mut out = conf_type.to_le_bytes().to_vec();
        out.extend_from_slice(data);
        out
    }

    pub fn u16(&self) -> Result<u16, PayloadError> {
        need("lidar conf u16", &self.data, 2)?;
        Ok(u16::from_le_bytes([self.data[0], self.data[1]]))
    }

    pub fn u32(&self) -> Result<u32, PayloadError> {
        need("lidar conf u32", &self.data, 4)?;
        Ok(u32::from_le_bytes([
            self.data[0],
            self.data[1],
            self.data[2],
            self.data[3],
        ]))
    }

    pub fn u8(&self) -> Result<u8, PayloadError> {
        need("lidar conf u8", &self.data, 1)?;
        Ok(self.data[0])
    }

    /// NUL-terminated string (the scan-mode name).
    pub fn string(&self) -> String {
        let end = self
            .data
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(self.data.len());
        String::from_utf8_lossy(&self.data[..end]).into_owned()
    }
}

/// A reply payload shorter than its layout.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{what} reply: expected at least {expected} bytes, got {got}")]
pub struct PayloadError {
    pub what: &'static str,
    pub expected: usize,
    pub got: usize,
}

fn need(what: &'static str, b: &[u8], expected: usize) -> Result<(), PayloadError> {
    if b.len() < expected {
        Err(PayloadError {
            what,
            expected,
            got: b.len(),
        })
    } else {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(s: &str) -> Vec<u8> {
        s.split_whitespace()
            .map(|h| u8::from_str_radix(h, 16).unwrap())
            .collect()
    }

    #[test]
    fn requests_match_the_reference_vectors() {
        assert_eq!(
            encode_get_conf(conf::SCAN_MODE_TYPICAL, None),
            hex("A5 84 04 7C 00 00 00 59")
        );
        assert_eq!(
            encode_get_conf(conf::SCAN_MODE_US_PER_SAMPLE, Some(0)),
            hex("A5 84 06 71 00 00 00 00 00 56")
        );
        assert_eq!(
            encode_get_conf(conf::SCAN_MODE_US_PER_SAMPLE, Some(3)),
            hex("A5 84 06 71 00 00 00 03 00 55")
        );
        assert_eq!(encode_express_scan(0), hex("A5 82 05 00 00 00 00 00 22"));
        assert_eq!(encode_express_scan(3), hex("A5 82 05 03 00 00 00 00 21"));
        assert_eq!(encode_motor_pwm(660), hex("A5 F0 02 94 02 C1"));
        assert_eq!(encode_motor_pwm(0), hex("A5 F0 02 00 00 57"));
        assert_eq!(
            encode_request(cmd::GET_ACC_BOARD_FLAG, &[0, 0, 0, 0]),
            hex("A5 FF 04 00 00 00 00 5E")
        );
        assert_eq!(encode_request(cmd::SCAN, &[]), hex("A5 20"));
    }

    #[test]
    fn descriptors_match_the_reference_vectors() {
        let cases = [
            (
                "A5 5A 05 00 00 40 81",
                Descriptor::looping(ans::MEASUREMENT, 5),
            ),
            (
                "A5 5A 54 00 00 40 82",
                Descriptor::looping(ans::CAPSULED, 84),
            ),
            (
                "A5 5A 84 00 00 40 84",
                Descriptor::looping(ans::ULTRA_CAPSULED, 132),
            ),
            ("A5 5A 14 00 00 00 04", Descriptor::single(ans::DEVINFO, 20)),
        ];
        for (bytes, d) in cases {
            assert_eq!(d.encode().to_vec(), hex(bytes));
            assert_eq!(Descriptor::decode(&hex(bytes)), Some(d));
            assert!(d.is_plausible());
        }
        let mut health = Descriptor::single(ans::DEVHEALTH, 3).encode().to_vec();
        health.extend_from_slice(
            &Health {
                status: 0,
                error_code: 0,
            }
            .encode(),
        );
        assert_eq!(health, hex("A5 5A 03 00 00 00 06 00 00 00"));
        // A chance `A5 5A` inside scan data (as in a real A1 capture) is not a descriptor.
        let chance = Descriptor::decode(&hex("A5 5A 98 04 3E 8B A7"));
        assert!(chance.is_none_or(|d| !d.is_plausible()));
    }

    #[test]
    fn device_info_of_a_real_a1m8() {
        let mut b = hex("18 1D 01 07");
        b.extend_from_slice(&[0xAB; 16]);
        let info = DeviceInfo::decode(&b).unwrap();
        assert_eq!(info.model_name(), "A1M8");
        assert_eq!(info.firmware(), "1.29");
        assert_eq!(info.hardware, 7);
        assert!(info.supports_conf());
        assert_eq!(info.motor_control(), MotorControl::Dtr);
        assert_eq!(info.encode().to_vec(), b);
        assert!(DeviceInfo::decode(&b[..19]).is_err());
    }

    #[test]
    fn request_decoder_skips_junk_and_waits_for_more() {
        let mut d = RequestDecoder::new();
        let mut stream = vec![0x00, 0x13];
        stream.extend(encode_get_conf(conf::SCAN_MODE_NAME, Some(2)));
        stream.extend(hex("A5 50"));
        stream.extend(hex("A5 84 06 71 00 00")); // cut mid-request
        let got = d.push(&stream);
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].command, cmd::GET_LIDAR_CONF);
        assert_eq!(got[0].payload_u32(0), Some(conf::SCAN_MODE_NAME));
        assert_eq!(got[0].payload_u16(4), Some(2));
        assert_eq!(got[1].command, cmd::GET_INFO);
        assert_eq!(d.skipped_bytes, 2);
        let rest = d.push(&hex("00 00 00 56"));
        assert_eq!(rest.len(), 1);
        assert_eq!(rest[0].payload_u16(4), Some(0));
        // A bad checksum is skipped byte by byte, not taken.
        let bad = d.push(&hex("A5 82 05 00 00 00 00 00 23"));
        assert!(bad.is_empty());
    }
}
