//! The device-to-host byte stream: descriptors, single replies and loop records (standard
//! nodes, express and dense capsules), decoded by a pure state machine that never trusts the
//! bytes.
//!
//! Beyond Slamtec's SDK (reference section 1.10), which cuts a loop stream into fixed-size
//! records with two framing bits per standard node, this decoder:
//! - checks every standard node for plausibility (angle below 360 degrees, angles advancing by
//!   a bounded step, the start flag only at the wrap), so junk bytes cannot fake a new scan;
//! - after a failed check, hunts byte by byte for three consecutive nodes that agree with one
//!   another before it locks again, and counts the bytes it skipped and the resyncs;
//! - recognises, while hunting, a new response descriptor or a host request, so a capture with
//!   host commands interleaved (or a device that was stopped and restarted) decodes offline.

use crate::rplidar::protocol::{
    DESCRIPTOR_LEN, DESCRIPTOR_SYNC, Descriptor, Request, RequestParse, SYNC, SendMode, ans,
    parse_request, xor_checksum,
};

/// Full circle in the standard node's Q6 degrees.
const FULL_CIRCLE_Q6: u32 = 360 * 64;
/// Largest angle step accepted between consecutive standard nodes of a locked stream: wide
/// enough for a few dropped nodes, far below the 360 degrees a random angle spreads over.
const MAX_NODE_STEP_Q6: u32 = 10 * 64;
/// While hunting, four candidate nodes must each advance by at most this much, by steps that
/// agree (a real stream advances by one nearly constant step; misaligned bytes do not).
const MAX_HUNT_STEP_Q6: u32 = 5 * 64;
/// While hunting soon after losing lock, the first candidate must lie within this much ahead
/// of the last good node; after [`HUNT_CONTINUITY_BYTES`] skipped bytes any angle may come.
const MAX_HUNT_GAP_Q6: u32 = 45 * 64;
const HUNT_CONTINUITY_BYTES: u64 = 256;
/// A start flag is believed only within this distance of 0 degrees, or at a wrap.
const START_FLAG_WINDOW_Q6: u32 = 10 * 64;
/// Largest start-angle difference accepted between consecutive capsules.
const MAX_CAPSULE_STEP_Q6: u32 = 45 * 64;
/// Capsules lost in a row across which a pending capsule's span is still inferred.
const MAX_LOST_CAPSULES: u32 = 4;

/// One measurement in the device's own terms: clockwise degrees, millimetres, quality.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Clockwise angle in degrees, in [0, 360).
    pub angle_deg: f32,
    /// Distance in millimetres; 0 means no return.
    pub distance_mm: f32,
    /// Return quality: 6 bits for standard nodes, 47 for any capsule return (SDK convention).
    pub quality: u8,
    /// The device (or, for capsules, the angle wrap) marks the first sample of a revolution.
    pub start: bool,
}

/// Something other than samples that the stream carried.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A single reply: its descriptor and payload.
    Reply {
        descriptor: Descriptor,
        payload: Vec<u8>,
        /// Byte offset of the descriptor in the stream.
        offset: u64,
    },
    /// A loop descriptor: records of `data_type` follow. `at_sample` is the length the
    /// caller's sample vector had when it was found, so samples before and after it can be
    /// told apart.
    LoopStarted {
        data_type: u8,
        offset: u64,
        at_sample: usize,
    },
    /// A host request found in the stream (captures of both directions).
    Command {
        request: Request,
        offset: u64,
        at_sample: usize,
    },
}

/// Counts of what the decoder could not use.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct DecodeStats {
    /// Bytes that belonged to nothing decodable.
    pub skipped_bytes: u64,
    /// Times the decoder lost and then regained the record boundaries.
    pub resyncs: u64,
    /// Capsules whose checksum did not match.
    pub checksum_errors: u64,
    /// Records that framed correctly but failed a plausibility check.
    pub implausible_records: u64,
    /// Loop records of a type this crate does not decode (ultra capsules, HQ nodes).
    pub undecoded_records: u64,
    /// Samples decoded.
    pub samples: u64,
}

impl std::ops::Add for DecodeStats {
    type Output = DecodeStats;
    /// Counts over two spans (connections) together.
    fn add(self, b: DecodeStats) -> DecodeStats {
        DecodeStats {
            skipped_bytes: self.skipped_bytes + b.skipped_bytes,
            resyncs: self.resyncs + b.resyncs,
            checksum_errors: self.checksum_errors + b.checksum_errors,
            implausible_records: self.implausible_records + b.implausible_records,
            undecoded_records: self.undecoded_records + b.undecoded_records,
            samples: self.samples + b.samples,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum State {
    /// Waiting for a descriptor (after a command, or at the start).
    AwaitDescriptor,
    /// Reading a single reply's payload.
    Single(Descriptor),
    /// Reading fixed-size loop records.
    Loop {
        data_type: u8,
        record_len: usize,
        /// Whether the record boundaries are trusted; false while hunting.
        locked: bool,
    },
}

/// The previous capsule, kept because its samples are placed only once the next one gives the
/// angle step.
#[derive(Debug, Clone)]
struct PendingCapsule {
    start_q6: u32,
    record: Vec<u8>,
}

/// Streaming decoder of device bytes. Feed it with [`ResponseDecoder::push`].
#[derive(Debug)]
pub struct ResponseDecoder {
    buf: Vec<u8>,
    /// Stream offset of `buf[0]`.
    buf_offset: u64,
    state: State,
    last_node_q6: Option<u32>,
    last_sample_q6: Option<u32>,
    pending_capsule: Option<PendingCapsule>,
    /// The span of the last capsule decoded from its successor (Q6 degrees).
    capsule_step_q6: Option<u32>,
    /// Whether the current run of skipped bytes has been counted as a resync already.
    hunting: bool,
    /// Bytes skipped since the last good record.
    hunt_skipped: u64,
    /// Whether host requests in the stream are looked for (offline captures).
    accept_commands: bool,
    pub stats: DecodeStats,
}

impl Default for ResponseDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl ResponseDecoder {
    /// A decoder for a live device stream (device bytes only).
    pub fn new() -> Self {
        ResponseDecoder {
            buf: Vec::with_capacity(4096),
            buf_offset: 0,
            state: State::AwaitDescriptor,
            last_node_q6: None,
            last_sample_q6: None,
            pending_capsule: None,
            capsule_step_q6: None,
            hunting: false,
            hunt_skipped: 0,
            accept_commands: false,
            stats: DecodeStats::default(),
        }
    }

    /// A decoder for a capture that may hold host requests between device bytes.
    pub fn for_capture() -> Self {
        ResponseDecoder {
            accept_commands: true,
            ..Self::new()
        }
    }

    /// Stream offset of the next byte to be decoded.
    pub fn offset(&self) -> u64 {
        self.buf_offset
    }

    /// Whether the decoder is inside a loop stream (scanning).
    pub fn in_loop(&self) -> bool {
        matches!(self.state, State::Loop { .. })
    }

    /// The host sent a command: the device leaves loop mode (SDK semantics), so the next thing
    /// to expect is a descriptor. Bytes already buffered are kept and searched.
    pub fn command_sent(&mut self) {
        self.state = State::AwaitDescriptor;
        self.pending_capsule = None;
        self.last_node_q6 = None;
        self.last_sample_q6 = None;
    }

    /// Decodes `bytes`, appending samples and events.
    pub fn push(&mut self, bytes: &[u8], samples: &mut Vec<Sample>, events: &mut Vec<Event>) {
        self.buf.extend_from_slice(bytes);
        let consumed = self.run(samples, events, false);
        self.buf.drain(..consumed);
        self.buf_offset += consumed as u64;
    }

    /// End of stream: whatever is left cannot complete; it is counted as skipped.
    pub fn finish(&mut self, samples: &mut Vec<Sample>, events: &mut Vec<Event>) {
        let consumed = self.run(samples, events, true);
        let left = self.buf.len() - consumed;
        self.stats.skipped_bytes += left as u64;
        self.buf_offset += self.buf.len() as u64;
        self.buf.clear();
    }

    fn skip(&mut self, n: usize) {
        if !self.hunting {
            self.hunting = true;
            self.hunt_skipped = 0;
        }
        self.hunt_skipped += n as u64;
        self.stats.skipped_bytes += n as u64;
    }

    fn regained(&mut self) {
        if self.hunting {
            self.hunting = false;
            self.stats.resyncs += 1;
        }
    }

    /// Returns the number of bytes of `buf` consumed.
    fn run(&mut self, samples: &mut Vec<Sample>, events: &mut Vec<Event>, at_end: bool) -> usize {
        let mut pos = 0usize;
        loop {
            let rest = self.buf.len() - pos;
            match self.state {
                State::AwaitDescriptor => {
                    if rest < 2 {
                        return pos;
                    }
                    match self.try_descriptor_or_command(pos, samples.len(), events) {
                        Some(Some(n)) => pos += n,
                        Some(None) => return pos, // need more bytes
                        None => {
                            self.skip(1);
                            pos += 1;
                        }
                    }
                }
                State::Single(d) => {
                    let n = d.length as usize;
                    if rest < n {
                        return pos;
                    }
                    events.push(Event::Reply {
                        descriptor: d,
                        payload: self.buf[pos..pos + n].to_vec(),
                        offset: self.buf_offset + pos as u64 - DESCRIPTOR_LEN as u64,
                    });
                    pos += n;
                    self.state = State::AwaitDescriptor;
                }
                State::Loop {
                    data_type,
                    record_len,
                    locked,
                } => {
                    if data_type == ans::MEASUREMENT {
                        // The hot path: decode a run of locked nodes without leaving the loop.
                        if locked {
                            pos = self.decode_nodes(pos, samples);
                            if !matches!(self.state, State::Loop { locked: true, .. }) {
                                continue;
                            }
                            if self.buf.len() - pos < record_len {
                                return pos;
                            }
                            continue;
                        }
                        match self.hunt_node(pos, samples, events, at_end) {
                            Hunt::Found(n) => pos += n,
                            Hunt::NeedMore => return pos,
                            Hunt::Skip => {
                                self.skip(1);
                                pos += 1;
                            }
                        }
                    } else {
                        if rest < record_len {
                            return pos;
                        }
                        if capsule_frames(&self.buf[pos..pos + record_len]) {
                            self.regained();
                            self.set_locked(true);
                            let rec = self.buf[pos..pos + record_len].to_vec();
                            self.on_capsule(data_type, rec, samples);
                            pos += record_len;
                            continue;
                        }
                        if locked {
                            // A record boundary was trusted and the record is bad. The capsule
                            // before it stays pending: the next good one gives its angles (see
                            // `capsule_step`).
                            self.stats.checksum_errors += 1;
                            self.set_locked(false);
                        }
                        match self.try_descriptor_or_command(pos, samples.len(), events) {
                            Some(Some(n)) => pos += n,
                            Some(None) if !at_end => return pos,
                            _ => {
                                self.skip(1);
                                pos += 1;
                            }
                        }
                    }
                }
            }
        }
    }

    fn set_locked(&mut self, value: bool) {
        if let State::Loop { locked, .. } = &mut self.state {
            *locked = value;
        }
    }

    /// At `pos`: a plausible descriptor or (for captures) a host request? `Some(Some(n))`:
    /// consumed `n` bytes; `Some(None)`: could be one, need more bytes; `None`: neither.
    fn try_descriptor_or_command(
        &mut self,
        pos: usize,
        at_sample: usize,
        events: &mut Vec<Event>,
    ) -> Option<Option<usize>> {
        let b = &self.buf[pos..];
        if b[0] != SYNC {
            return None;
        }
        if b.len() >= 2 && b[1] == DESCRIPTOR_SYNC {
            if b.len() < DESCRIPTOR_LEN {
                return Some(None);
            }
            let d = Descriptor::decode(b)?;
            if !d.is_plausible() {
                return None;
            }
            self.regained();
            let offset = self.buf_offset + pos as u64;
            self.pending_capsule = None;
            self.capsule_step_q6 = None;
            self.last_node_q6 = None;
            self.last_sample_q6 = None;
            match d.mode {
                SendMode::Single => self.state = State::Single(d),
                SendMode::Loop => {
                    events.push(Event::LoopStarted {
                        data_type: d.data_type,
                        offset,
                        at_sample,
                    });
                    self.state = State::Loop {
                        data_type: d.data_type,
                        record_len: d.length as usize,
                        locked: true,
                    };
                }
            }
            return Some(Some(DESCRIPTOR_LEN));
        }
        if !self.accept_commands {
            return None;
        }
        match parse_request(b) {
            RequestParse::Request(request, n) => {
                self.regained();
                events.push(Event::Command {
                    request,
                    offset: self.buf_offset + pos as u64,
                    at_sample,
                });
                self.command_sent();
                Some(Some(n))
            }
            RequestParse::Incomplete => Some(None),
            RequestParse::Invalid => None,
        }
    }

    /// Decodes consecutive locked standard nodes from `pos`; returns the new position. Leaves
    /// the loop unlocked at the first implausible node.
    fn decode_nodes(&mut self, mut pos: usize, samples: &mut Vec<Sample>) -> usize {
        let buf = &self.buf;
        let mut last = self.last_node_q6;
        let mut decoded = 0u64;
        let mut failed = false;
        while pos + 5 <= buf.len() {
            let node = [
                buf[pos],
                buf[pos + 1],
                buf[pos + 2],
                buf[pos + 3],
                buf[pos + 4],
            ];
            match check_node(&node, last) {
                Some(s) => {
                    last = Some(s.0);
                    samples.push(s.1);
                    decoded += 1;
                    pos += 5;
                }
                None => {
                    failed = true;
                    break;
                }
            }
        }
        self.last_node_q6 = last;
        self.stats.samples += decoded;
        if failed {
            self.stats.implausible_records += 1;
            self.set_locked(false);
        }
        pos
    }

    fn hunt_node(
        &mut self,
        pos: usize,
        samples: &mut Vec<Sample>,
        events: &mut Vec<Event>,
        at_end: bool,
    ) -> Hunt {
        let b = &self.buf[pos..];
        if b.is_empty() {
            return Hunt::NeedMore;
        }
        if b[0] == SYNC {
            match self.try_descriptor_or_command(pos, samples.len(), events) {
                Some(Some(n)) => return Hunt::Found(n),
                Some(None) if !at_end => return Hunt::NeedMore,
                _ => {}
            }
        }
        let b = &self.buf[pos..];
        // Four nodes that agree with each other, and soon after a loss with the last good node.
        if b.len() < 20 {
            if !at_end {
                return Hunt::NeedMore;
            }
            return Hunt::Skip;
        }
        let node = |k: usize| -> [u8; 5] { b[5 * k..5 * k + 5].try_into().expect("5 bytes") };
        let Some((a0, s0)) = check_node(&node(0), None) else {
            return Hunt::Skip;
        };
        if let Some(last) = self.last_node_q6
            && self.hunt_skipped < HUNT_CONTINUITY_BYTES
            && forward_q6(last, a0) > MAX_HUNT_GAP_Q6
        {
            return Hunt::Skip;
        }
        let mut prev = a0;
        let mut first_step = None;
        for k in 1..4 {
            let Some((a, _)) = check_node(&node(k), Some(prev)) else {
                return Hunt::Skip;
            };
            let step = forward_q6(prev, a);
            if !(1..=MAX_HUNT_STEP_Q6).contains(&step) {
                return Hunt::Skip;
            }
            match first_step {
                None => first_step = Some(step),
                Some(f) if step.abs_diff(f) > (f / 4).max(4) => return Hunt::Skip,
                Some(_) => {}
            }
            prev = a;
        }
        // A start flag right after regaining lock is believed only near 0 degrees.
        let mut s0 = s0;
        if s0.start && !near_zero(a0) {
            s0.start = false;
        }
        self.regained();
        self.last_node_q6 = Some(a0);
        self.stats.samples += 1;
        samples.push(s0);
        self.set_locked(true);
        Hunt::Found(5)
    }

    fn on_capsule(&mut self, data_type: u8, rec: Vec<u8>, samples: &mut Vec<Sample>) {
        match data_type {
            ans::CAPSULED | ans::DENSE_CAPSULED => {}
            _ => {
                self.stats.undecoded_records += 1;
                return;
            }
        }
        let raw = u16::from_le_bytes([rec[2], rec[3]]);
        let start_q6 = (raw & 0x7FFF) as u32;
        let new_scan = raw & 0x8000 != 0;
        if start_q6 >= FULL_CIRCLE_Q6 {
            self.stats.implausible_records += 1;
            self.pending_capsule = None;
            return;
        }
        if new_scan {
            // The SDK discards its cache and starts over at a new-scan capsule.
            self.pending_capsule = None;
            self.last_sample_q6 = None;
        }
        if let Some(prev) = self.pending_capsule.take() {
            let diff = forward_q6(prev.start_q6, start_q6);
            if let Some(diff) = self.capsule_step(diff) {
                let before = samples.len();
                if data_type == ans::CAPSULED {
                    decode_express(&prev.record, prev.start_q6, diff, samples);
                } else {
                    decode_dense(&prev.record, prev.start_q6, diff, samples);
                }
                self.mark_wraps(&mut samples[before..]);
                self.stats.samples += (samples.len() - before) as u64;
            } else {
                self.stats.implausible_records += 1;
            }
        }
        self.pending_capsule = Some(PendingCapsule {
            start_q6,
            record: rec,
        });
    }

    /// The angle a pending capsule spans, from the forward angle `diff` to the next good
    /// capsule's start. Normally that is `diff` itself. When capsules were lost between the two
    /// (a dropped byte breaks one capsule's checksum; junk may break another), `diff` is a whole
    /// number of steps of the last good pair, and one step is the pending capsule's span. The
    /// SDK drops the pending capsule then, which loses two capsules to every fault; the motor
    /// turns at a steady rate over the few milliseconds of a gap, so its samples are kept.
    fn capsule_step(&mut self, diff: u32) -> Option<u32> {
        if diff == 0 {
            return None;
        }
        let last = self.capsule_step_q6;
        let single = diff <= MAX_CAPSULE_STEP_Q6 && last.is_none_or(|l| 2 * diff < 3 * l);
        if single {
            self.capsule_step_q6 = Some(diff);
            return Some(diff);
        }
        let l = last? as f64;
        let k = (diff as f64 / l).round();
        if (2.0..=MAX_LOST_CAPSULES as f64 + 1.0).contains(&k)
            && (diff as f64 - k * l).abs() <= l / 4.0
        {
            return Some((diff as f64 / k).round() as u32);
        }
        None
    }

    /// Capsule samples carry no start flag: set it where the angle wraps past 360 degrees.
    fn mark_wraps(&mut self, samples: &mut [Sample]) {
        for s in samples {
            let q6 = (s.angle_deg * 64.0) as u32;
            if let Some(last) = self.last_sample_q6 {
                s.start = q6 < last && last - q6 > FULL_CIRCLE_Q6 / 2;
            }
            self.last_sample_q6 = Some(q6);
        }
    }
}

enum Hunt {
    Found(usize),
    NeedMore,
    Skip,
}

/// Forward angular distance from `a` to `b` in Q6 degrees, in [0, 360).
fn forward_q6(a: u32, b: u32) -> u32 {
    (b + FULL_CIRCLE_Q6 - a) % FULL_CIRCLE_Q6
}

fn near_zero(a: u32) -> bool {
    !(START_FLAG_WINDOW_Q6..=FULL_CIRCLE_Q6 - START_FLAG_WINDOW_Q6).contains(&a)
}

/// Framing and plausibility of one standard node after the node at `last` (Q6 degrees).
/// Returns its angle in Q6 and the sample.
#[inline]
fn check_node(n: &[u8; 5], last: Option<u32>) -> Option<(u32, Sample)> {
    let b0 = n[0];
    let start = b0 & 1 != 0;
    if start == (b0 & 2 != 0) {
        return None;
    }
    let angle_word = u16::from_le_bytes([n[1], n[2]]);
    if angle_word & 1 == 0 {
        return None;
    }
    let angle_q6 = (angle_word >> 1) as u32;
    if angle_q6 >= FULL_CIRCLE_Q6 {
        return None;
    }
    if let Some(last) = last {
        let step = forward_q6(last, angle_q6);
        if step > MAX_NODE_STEP_Q6 {
            return None;
        }
        let wrapped = angle_q6 < last;
        if start && !wrapped && !near_zero(angle_q6) {
            return None;
        }
    }
    let dist_q2 = u16::from_le_bytes([n[3], n[4]]);
    Some((
        angle_q6,
        Sample {
            angle_deg: angle_q6 as f32 / 64.0,
            distance_mm: dist_q2 as f32 / 4.0,
            quality: b0 >> 2,
            start,
        },
    ))
}

/// Sync nibbles `A`, `5` and the XOR checksum of every byte after the first two.
fn capsule_frames(rec: &[u8]) -> bool {
    if rec.len() < 4 || rec[0] >> 4 != 0xA || rec[1] >> 4 != 0x5 {
        return false;
    }
    let expected = (rec[0] & 0x0F) | ((rec[1] & 0x0F) << 4);
    xor_checksum(&rec[2..]) == expected
}

/// Legacy express capsule (0x82): 16 cabins of two samples, angle offsets in Q3 subtracted
/// from the linear interpolation, exactly as the SDK computes them.
fn decode_express(rec: &[u8], start_q6: u32, diff_q6: u32, out: &mut Vec<Sample>) {
    let start_q8 = (start_q6 << 2) as i64;
    let diff_q8 = (diff_q6 << 2) as i64;
    let inc_q16 = diff_q8 << 3; // diff / 32 samples, in Q16
    let mut cur_q16 = start_q8 << 8;
    for cabin in 0..16 {
        let c = &rec[4 + cabin * 5..4 + cabin * 5 + 5];
        let d1 = u16::from_le_bytes([c[0], c[1]]);
        let d2 = u16::from_le_bytes([c[2], c[3]]);
        let off = c[4];
        let offsets = [
            ((off & 0x0F) as i64) | (((d1 & 3) as i64) << 4),
            ((off >> 4) as i64) | (((d2 & 3) as i64) << 4),
        ];
        for (k, dist) in [d1, d2].into_iter().enumerate() {
            let mut angle_q6 = (cur_q16 - (offsets[k] << 13)) >> 10;
            cur_q16 += inc_q16;
            angle_q6 = angle_q6.rem_euclid(FULL_CIRCLE_Q6 as i64);
            let dist_q2 = dist & 0xFFFC;
            out.push(Sample {
                angle_deg: angle_q6 as f32 / 64.0,
                distance_mm: (dist_q2 >> 2) as f32,
                quality: if dist_q2 != 0 { 0x2F } else { 0 },
                start: false,
            });
        }
    }
}

/// Dense capsule (0x85): 40 distances in mm at linearly interpolated angles.
fn decode_dense(rec: &[u8], start_q6: u32, diff_q6: u32, out: &mut Vec<Sample>) {
    let start_q8 = (start_q6 << 2) as i64;
    let diff_q8 = (diff_q6 << 2) as i64;
    let inc_q16 = (diff_q8 << 8) / 40;
    let mut cur_q16 = start_q8 << 8;
    for i in 0..40 {
        let dist = u16::from_le_bytes([rec[4 + 2 * i], rec[5 + 2 * i]]);
        let angle_q6 = (cur_q16 >> 10).rem_euclid(FULL_CIRCLE_Q6 as i64);
        cur_q16 += inc_q16;
        out.push(Sample {
            angle_deg: angle_q6 as f32 / 64.0,
            distance_mm: dist as f32,
            quality: if dist != 0 { 0x2F } else { 0 },
            start: false,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rplidar::encode::{encode_dense_capsule, encode_express_capsule, encode_node};
    use crate::rplidar::protocol::{Descriptor, cmd, encode_request};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn decode_all(bytes: &[u8]) -> (Vec<Sample>, Vec<Event>, DecodeStats) {
        let mut d = ResponseDecoder::for_capture();
        let (mut s, mut e) = (Vec::new(), Vec::new());
        for piece in bytes.chunks(37) {
            d.push(piece, &mut s, &mut e);
        }
        d.finish(&mut s, &mut e);
        (s, e, d.stats)
    }

    /// A standard stream: descriptor, then `revs` revolutions of `per_rev` nodes.
    /// Nodes as (angle Q6, distance Q2, quality, start flag).
    type Node = (u16, u16, u8, bool);

    fn standard_stream(revs: usize, per_rev: usize) -> (Vec<u8>, Vec<Node>) {
        let mut bytes = Descriptor::looping(ans::MEASUREMENT, 5).encode().to_vec();
        let mut nodes = Vec::new();
        for r in 0..revs {
            for i in 0..per_rev {
                let angle_q6 = (i * 360 * 64 / per_rev) as u16 + 3;
                let dist_q2 = ((1000 + 7 * i + r) * 4) as u16;
                let node = (angle_q6, dist_q2, (i % 16) as u8, i == 0);
                bytes.extend(encode_node(node.0, node.1, node.2, node.3));
                nodes.push(node);
            }
        }
        (bytes, nodes)
    }

    #[test]
    fn a_real_a1_node_decodes_as_the_reference_says() {
        let mut bytes = Descriptor::looping(ans::MEASUREMENT, 5).encode().to_vec();
        bytes.extend([0x3E, 0x8B, 0xA7, 0x34, 0x0E]);
        let (s, e, stats) = decode_all(&bytes);
        assert_eq!(e.len(), 1);
        assert_eq!(s.len(), 1);
        assert!(!s[0].start);
        assert_eq!(s[0].quality, 15);
        assert!((s[0].angle_deg - 335.08).abs() < 0.01);
        assert_eq!(s[0].distance_mm, 909.0);
        assert_eq!(stats.skipped_bytes, 0);
    }

    #[test]
    fn standard_nodes_round_trip() {
        let (bytes, nodes) = standard_stream(3, 500);
        let (s, _, stats) = decode_all(&bytes);
        assert_eq!(s.len(), nodes.len());
        for (got, want) in s.iter().zip(&nodes) {
            assert_eq!(got.angle_deg, want.0 as f32 / 64.0);
            assert_eq!(got.distance_mm, want.1 as f32 / 4.0);
            assert_eq!(got.quality, want.2);
            assert_eq!(got.start, want.3);
        }
        assert_eq!(stats.skipped_bytes, 0);
        assert_eq!(stats.resyncs, 0);
    }

    #[test]
    fn junk_is_skipped_counted_and_never_fakes_a_start() {
        let (clean, nodes) = standard_stream(6, 700);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // Insert 40 bursts of 1-20 random bytes at node boundaries after the descriptor.
        let mut bytes = clean[..7].to_vec();
        let mut junk_total = 0;
        let mut burst_at: Vec<usize> = (0..40).map(|_| rng.random_range(1..nodes.len())).collect();
        burst_at.sort();
        let mut next = 0;
        for (i, chunk) in clean[7..].chunks(5).enumerate() {
            while next < burst_at.len() && burst_at[next] == i {
                let n = rng.random_range(1..=20);
                junk_total += n;
                bytes.extend((0..n).map(|_| rng.random::<u8>()));
                next += 1;
            }
            bytes.extend_from_slice(chunk);
        }
        let (s, _, stats) = decode_all(&bytes);
        // Every start flag decoded is a real one.
        let real_starts = nodes.iter().filter(|n| n.3).count();
        let starts = s.iter().filter(|x| x.start).count();
        assert!(starts <= real_starts, "{starts} starts, {real_starts} real");
        assert!(
            starts >= real_starts - 2,
            "{starts} of {real_starts} starts kept"
        );
        // Almost every node survives (a node next to junk may be lost while hunting).
        assert!(
            s.len() + 3 * 40 >= nodes.len(),
            "{} of {}",
            s.len(),
            nodes.len()
        );
        assert!(stats.resyncs >= 1 && stats.resyncs <= 40, "{stats:?}");
        assert!(stats.skipped_bytes as usize >= junk_total / 2, "{stats:?}");
        // Every decoded sample is one of the real nodes (no invented samples).
        let real: std::collections::HashSet<(u32, u32)> =
            nodes.iter().map(|n| (n.0 as u32, n.1 as u32)).collect();
        let fakes = s
            .iter()
            .filter(|x| {
                !real.contains(&((x.angle_deg * 64.0) as u32, (x.distance_mm * 4.0) as u32))
            })
            .count();
        assert!(fakes <= 2, "{fakes} invented samples");
    }

    #[test]
    fn random_bytes_give_nothing_and_no_panic() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for len in [0usize, 1, 6, 7, 100, 10_000] {
            let bytes: Vec<u8> = (0..len).map(|_| rng.random()).collect();
            let (s, _, stats) = decode_all(&bytes);
            assert!(s.len() < 5, "{} samples from {len} random bytes", s.len());
            assert!(stats.skipped_bytes as usize <= len);
        }
        // Random bytes after a valid descriptor: the hunt rarely locks onto junk.
        let mut bytes = Descriptor::looping(ans::MEASUREMENT, 5).encode().to_vec();
        bytes.extend((0..50_000).map(|_| rng.random::<u8>()));
        let (s, _, _) = decode_all(&bytes);
        assert!(s.len() < 50, "{} samples from junk", s.len());
        assert!(s.iter().all(|x| x.angle_deg < 360.0));
    }

    #[test]
    fn express_capsules_round_trip_with_offsets() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut bytes = Descriptor::looping(ans::CAPSULED, 84).encode().to_vec();
        let step_q6: u32 = 64; // one degree per capsule sample pair... 32 samples per capsule
        let mut expected = Vec::new();
        let mut caps = Vec::new();
        for k in 0..30u32 {
            let start = (k * 32 * step_q6 / 2) % (360 * 64);
            let samples: [(u16, u8); 32] =
                std::array::from_fn(|_| (rng.random_range(0..12000), rng.random_range(0..64)));
            caps.push((start, samples));
            bytes.extend(encode_express_capsule(start as u16, k == 0, &samples));
        }
        for k in 0..caps.len() - 1 {
            let (start, samples) = caps[k];
            let diff = (caps[k + 1].0 + 360 * 64 - start) % (360 * 64);
            for (j, (d, off)) in samples.iter().enumerate() {
                let a =
                    start as f64 / 64.0 + j as f64 * diff as f64 / 64.0 / 32.0 - *off as f64 / 8.0;
                expected.push((a.rem_euclid(360.0), *d as f32));
            }
        }
        let (s, _, stats) = decode_all(&bytes);
        assert_eq!(
            s.len(),
            expected.len(),
            "the last capsule waits for its successor"
        );
        for (got, want) in s.iter().zip(&expected) {
            let da = (got.angle_deg as f64 - want.0).rem_euclid(360.0);
            assert!(
                da.min(360.0 - da) < 1.0 / 64.0 + 1e-6,
                "{} vs {}",
                got.angle_deg,
                want.0
            );
            assert_eq!(got.distance_mm, want.1);
            assert_eq!(got.quality, if want.1 > 0.0 { 0x2F } else { 0 });
        }
        assert_eq!(stats.checksum_errors, 0);
    }

    #[test]
    fn junk_between_capsules_and_a_lost_byte_cost_only_the_broken_capsule() {
        let mut bytes = Descriptor::looping(ans::CAPSULED, 84).encode().to_vec();
        let d: [(u16, u8); 32] = std::array::from_fn(|i| (1000 + i as u16, 0));
        // Capsules every 8 degrees; junk before capsule 4, a byte lost from capsule 6, and
        // capsules 9 and 10 both broken.
        for k in 0..14u16 {
            let mut cap = encode_express_capsule(k * 8 * 64, false, &d).to_vec();
            if k == 4 {
                bytes.extend([0xA5, 0x13, 0x77, 0x5A, 0x00]);
            }
            if k == 6 {
                cap.remove(40);
            }
            if k == 9 || k == 10 {
                cap[50] ^= 0x11;
            }
            bytes.extend(cap);
        }
        let (s, _, stats) = decode_all(&bytes);
        // 14 capsules less the three broken, and the last waits for its successor.
        assert_eq!(s.len(), 32 * 10, "{stats:?}");
        assert!(stats.checksum_errors >= 3, "{stats:?}");
        // Every sample sits where its capsule put it: capsule k covers [8k, 8k + 8) degrees.
        let mut per_capsule = [0usize; 14];
        for x in &s {
            per_capsule[(x.angle_deg / 8.0).floor() as usize] += 1;
        }
        assert_eq!(
            per_capsule,
            [32, 32, 32, 32, 32, 32, 0, 32, 32, 0, 0, 32, 32, 0]
        );
        assert!(
            s.iter()
                .all(|x| x.distance_mm >= 1000.0 && x.distance_mm < 1032.0)
        );
    }

    #[test]
    fn a_capsule_with_a_bad_checksum_is_dropped_and_its_predecessor_kept() {
        let mut bytes = Descriptor::looping(ans::DENSE_CAPSULED, 84)
            .encode()
            .to_vec();
        let d: [u16; 40] = std::array::from_fn(|i| 500 + i as u16);
        for k in 0..10u16 {
            let mut cap = encode_dense_capsule(k * 40 * 16, false, &d);
            if k == 4 {
                cap[30] ^= 0x55;
            }
            bytes.extend(cap);
        }
        let (s, _, stats) = decode_all(&bytes);
        assert_eq!(stats.checksum_errors, 1);
        // 9 good capsules; capsule 3 spans half the way to capsule 5, capsule 9 waits for its
        // successor.
        assert_eq!(s.len(), 40 * 8);
        // Capsule k spans 10 degrees; the dropped one leaves one 10-degree gap.
        let steps: Vec<f32> = s
            .windows(2)
            .map(|w| (w[1].angle_deg - w[0].angle_deg).rem_euclid(360.0))
            .collect();
        assert_eq!(steps.iter().filter(|&&x| x > 0.3).count(), 1);
        assert!(
            steps
                .iter()
                .all(|&x| (x - 0.25).abs() < 0.02 || (x - 10.25).abs() < 0.02)
        );
        assert!(
            s.iter()
                .all(|x| x.distance_mm >= 500.0 && x.distance_mm < 540.0)
        );
    }

    #[test]
    fn a_capture_with_host_commands_interleaved() {
        let mut bytes = encode_request(cmd::GET_INFO, &[]);
        bytes.extend(Descriptor::single(ans::DEVINFO, 20).encode());
        bytes.extend([0x18, 0x1D, 0x01, 0x07]);
        bytes.extend([0x42; 16]);
        bytes.extend(encode_request(cmd::SCAN, &[]));
        let (scan, nodes) = standard_stream(2, 300);
        bytes.extend(&scan);
        bytes.extend(encode_request(cmd::STOP, &[]));
        bytes.extend(encode_request(cmd::SCAN, &[]));
        bytes.extend(&scan);
        let (s, e, stats) = decode_all(&bytes);
        assert_eq!(s.len(), 2 * nodes.len());
        let commands = e
            .iter()
            .filter(|x| matches!(x, Event::Command { .. }))
            .count();
        assert_eq!(commands, 4);
        assert!(
            e.iter()
                .any(|x| matches!(x, Event::Reply { payload, .. } if payload[0] == 0x18))
        );
        assert_eq!(stats.skipped_bytes, 0, "{stats:?}");
    }
}
