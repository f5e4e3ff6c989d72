//! The device-to-host byte stream: descriptors, single replies and loop records (standard
//! nodes, express and dense capsules), decoded by a pure state machine that never trusts the
//! bytes.
//!
//! Slamtec's SDK (reference section 1.10) cuts a loop stream into fixed-size records and keeps
//! every standard node whose two framing bits are right. This decoder keeps every such node
//! too, and beyond the SDK:
//! - a node with no return (distance 0) is kept, but its angle field is not trusted: real A1
//!   firmware sends such nodes with angles out of sequence by several to tens of degrees. It
//!   waits for the next node with a range and is placed between its neighbours, so it becomes a
//!   no-return ray of its revolution;
//! - every node with a range is checked for plausibility (angle below 360 degrees, advancing by
//!   a bounded step from the last node with a range, the start flag only at the wrap), so junk
//!   bytes cannot fake a new scan. A node that fails, framing or plausibility, while the records
//!   after it frame and agree, costs that node alone;
//! - when the record boundaries are lost it hunts byte by byte for a run of nodes that frame
//!   and agree with one another before it locks again, and counts the bytes it skipped and the
//!   resyncs;
//! - it recognises, while hunting, a new response descriptor or a host request, so a capture
//!   with host commands interleaved (or a device that was stopped and restarted) decodes
//!   offline.

use crate::rplidar::protocol::{
    DESCRIPTOR_LEN, DESCRIPTOR_SYNC, Descriptor, Request, RequestParse, SYNC, SendMode, ans,
    parse_request, xor_checksum,
};

/// Full circle in the standard node's Q6 degrees.
const FULL_CIRCLE_Q6: u32 = 360 * 64;
/// Largest angle step accepted between consecutive standard nodes with a range of a locked
/// stream: wide enough for a few dropped nodes, far below the 360 degrees a random angle
/// spreads over.
const MAX_NODE_STEP_Q6: u32 = 10 * 64;
/// Each node between two nodes with a range (no return, or dropped alone) widens the step
/// accepted between them by this much.
const MAX_GAP_STEP_Q6: u32 = 5 * 64;
/// While hunting, four candidate nodes with a range must each advance by at most this much a
/// node, by steps that agree (a real stream advances by one nearly constant step; misaligned
/// bytes do not).
const MAX_HUNT_STEP_Q6: u32 = 5 * 64;
/// Nodes with a range the hunt wants in agreement before it locks...
const HUNT_RANGED: usize = 4;
/// ...among at most this many consecutive framed records; that many framed records in a row
/// lock even with fewer returns (random bytes frame one record in four).
const HUNT_MAX_RECORDS: usize = 12;
/// Records after a failed node that must frame and agree for it to be dropped alone.
const LOOKAHEAD_RECORDS: usize = 3;
/// Zero-distance nodes are held for the next node with a range to place them, up to a
/// revolution's worth (by the usual step; this many while no step is known, and at least the
/// minimum): a device that sees nothing for a whole turn still delivers its revolutions, placed
/// ahead by the usual step.
const PENDING_ZEROS_UNKNOWN_STEP: usize = 1024;
const MIN_PENDING_ZEROS: usize = 64;
/// Zeros placed ahead of the last node alone reach the start flag among them this short of the
/// wrap and it is still believed (degrees): the step may have drifted over a long stretch.
const FLUSH_START_SLACK_DEG: f64 = 36.0;
/// Placement ahead or back from one neighbour uses this share of the usual step: short of the
/// true angles rather than past the next node.
const EXTRAPOLATION_SHARE: f64 = 0.95;
/// Spacing of zero-distance nodes placed from one neighbour before any step is known (degrees).
const UNKNOWN_STEP_DEG: f64 = 1.0 / 64.0;
/// How far below the wrap zero-distance nodes before a start flag are kept (degrees).
const BEFORE_WRAP_DEG: f64 = 1.0 / 128.0;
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
    /// Angle of the last standard node with a range (the last trusted angle).
    last_node_q6: Option<u32>,
    /// Records since that node (no-return nodes, nodes dropped alone).
    since_ranged: u32,
    /// Zero-distance nodes waiting for the next node with a range to place them.
    pending_zeros: Vec<Sample>,
    /// Where the last zero-distance node placed ahead of its neighbours went (degrees): the
    /// anchor for the next ones, which the angle plausibility never uses.
    placed_anchor_deg: Option<f64>,
    /// The usual angle step between consecutive standard nodes (Q6 degrees, a running mean).
    node_step_q6: Option<f32>,
    /// Lock was just regained: a start flag is believed only near 0 degrees.
    just_regained: bool,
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
            since_ranged: 0,
            pending_zeros: Vec::new(),
            placed_anchor_deg: None,
            node_step_q6: None,
            just_regained: false,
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
        self.last_sample_q6 = None;
        // Zero-distance nodes still waiting belong to a revolution the restart abandons.
        self.reset_nodes();
    }

    /// Forgets the standard-node sequence (a new loop, a command, a restart).
    fn reset_nodes(&mut self) {
        self.last_node_q6 = None;
        self.since_ranged = 0;
        self.pending_zeros.clear();
        self.placed_anchor_deg = None;
        self.node_step_q6 = None;
        self.just_regained = false;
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
        // Zero-distance nodes at the very end have no next neighbour: placed from the last.
        self.flush_zeros(samples);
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
                            let waiting;
                            (pos, waiting) = self.decode_nodes(pos, samples, at_end);
                            if !matches!(self.state, State::Loop { locked: true, .. }) {
                                continue;
                            }
                            if waiting || self.buf.len() - pos < record_len {
                                return pos;
                            }
                            continue;
                        }
                        match self.hunt_node(pos, samples.len(), events, at_end) {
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
            self.last_sample_q6 = None;
            self.reset_nodes();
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

    /// Decodes locked standard nodes from `pos`. Returns the new position, and whether it
    /// stopped only to wait for the bytes that tell a bad node from lost record boundaries.
    /// Leaves the loop unlocked where the boundaries are lost.
    fn decode_nodes(
        &mut self,
        mut pos: usize,
        samples: &mut Vec<Sample>,
        at_end: bool,
    ) -> (usize, bool) {
        while pos + 5 <= self.buf.len() {
            if self.pending_zeros.is_empty() && !self.just_regained {
                pos = self.decode_returns(pos, samples);
                if pos + 5 > self.buf.len() {
                    break;
                }
            }
            let node = frame_node(&self.buf[pos..pos + 5]);
            match node {
                Some(n) if n.dist_q2 == 0 => {
                    self.since_ranged += 1;
                    self.pending_zeros.push(n.sample());
                    if self.pending_zeros.len() >= MIN_PENDING_ZEROS
                        && self.pending_zeros.len() >= self.max_pending_zeros()
                    {
                        self.flush_zeros(samples);
                    }
                    pos += 5;
                    continue;
                }
                Some(n) if plausible(&n, self.last_node_q6, self.since_ranged) => {
                    self.emit_ranged(n, samples);
                    pos += 5;
                    continue;
                }
                _ => {}
            }
            let framed = node.is_some();
            match self.lone_bad_node(pos, at_end) {
                None => return (pos, true),
                Some(true) => {
                    // The records after it agree: this node alone is bad.
                    if framed {
                        self.stats.implausible_records += 1;
                    }
                    self.stats.skipped_bytes += 5;
                    self.since_ranged += 1;
                    pos += 5;
                }
                Some(false) => {
                    if framed {
                        self.stats.implausible_records += 1;
                    }
                    // What waits is placed from the last good node before hunting.
                    self.flush_zeros(samples);
                    self.set_locked(false);
                    return (pos, false);
                }
            }
        }
        (pos, false)
    }

    /// The hot path: a run of plausible nodes with a range and nothing waiting, decoded with
    /// the state in locals. Stops before the first node it cannot take this way.
    fn decode_returns(&mut self, mut pos: usize, samples: &mut Vec<Sample>) -> usize {
        let buf = &self.buf;
        let mut last = self.last_node_q6;
        let mut gap = self.since_ranged;
        let mut last_step = None;
        let before = samples.len();
        while pos + 5 <= buf.len() {
            let Some(n) = frame_node(&buf[pos..pos + 5]) else {
                break;
            };
            if n.dist_q2 == 0 || !plausible(&n, last, gap) {
                break;
            }
            if let Some(l) = last
                && gap == 0
            {
                last_step = Some(forward_q6(l, n.angle_q6));
            }
            last = Some(n.angle_q6);
            gap = 0;
            samples.push(n.sample());
            pos += 5;
        }
        if samples.len() > before {
            self.last_node_q6 = last;
            self.since_ranged = 0;
            self.placed_anchor_deg = None;
            self.stats.samples += (samples.len() - before) as u64;
            if let Some(step) = last_step.filter(|&s| s <= MAX_NODE_STEP_Q6) {
                let step = step as f32;
                self.node_step_q6 = Some(match self.node_step_q6 {
                    Some(s) => s + (step - s) / 16.0,
                    None => step,
                });
            }
        }
        pos
    }

    /// A node with a range that passed the checks: places the zero-distance nodes before it
    /// between it and the last node, and emits them and it.
    fn emit_ranged(&mut self, mut n: Node, samples: &mut Vec<Sample>) {
        if self.just_regained && n.start && !near_zero(n.angle_q6) {
            n.start = false;
        }
        if !self.pending_zeros.is_empty() {
            let to = n.angle_q6 as f64 / 64.0;
            let from = match self.placed_anchor_deg {
                // Zeros placed ahead went past this node (the motor slowed): start afresh
                // from this node rather than cross the circle.
                Some(v) if (to - v).rem_euclid(360.0) > 180.0 => None,
                Some(v) => Some(v),
                None => self.last_node_q6.map(|a| a as f64 / 64.0),
            };
            let step = self.extrapolation_step_deg();
            let anywhere = self.start_believed_anywhere();
            place_zeros(
                &mut self.pending_zeros,
                from,
                Some((to, n.start)),
                step,
                anywhere,
            );
            self.stats.samples += self.pending_zeros.len() as u64;
            samples.append(&mut self.pending_zeros);
        }
        if let Some(last) = self.last_node_q6
            && self.since_ranged < 4
        {
            let step = forward_q6(last, n.angle_q6);
            if step <= MAX_NODE_STEP_Q6 {
                let per_node = step as f32 / (self.since_ranged + 1) as f32;
                self.node_step_q6 = Some(match self.node_step_q6 {
                    Some(s) => s + (per_node - s) / 16.0,
                    None => per_node,
                });
            }
        }
        self.last_node_q6 = Some(n.angle_q6);
        self.since_ranged = 0;
        self.placed_anchor_deg = None;
        self.just_regained = false;
        self.stats.samples += 1;
        samples.push(n.sample());
    }

    /// Places and emits the zero-distance nodes waiting, from the last node alone (no next
    /// neighbour is coming soon, or the stream ends or loses lock).
    fn flush_zeros(&mut self, samples: &mut Vec<Sample>) {
        if self.pending_zeros.is_empty() {
            return;
        }
        let from = self
            .placed_anchor_deg
            .or(self.last_node_q6.map(|a| a as f64 / 64.0));
        let step = self.extrapolation_step_deg();
        let anywhere = self.start_believed_anywhere();
        place_zeros(&mut self.pending_zeros, from, None, step, anywhere);
        if from.is_some() {
            self.placed_anchor_deg = self.pending_zeros.last().map(|s| s.angle_deg as f64);
        }
        self.stats.samples += self.pending_zeros.len() as u64;
        samples.append(&mut self.pending_zeros);
    }

    /// A revolution's worth of nodes at the usual step.
    fn max_pending_zeros(&self) -> usize {
        self.node_step_q6
            .map_or(PENDING_ZEROS_UNKNOWN_STEP, |s| {
                (FULL_CIRCLE_Q6 as f32 / s.max(1.0)) as usize
            })
            .clamp(
                MIN_PENDING_ZEROS,
                crate::rplidar::scan::MAX_SAMPLES_PER_SCAN / 2,
            )
    }

    fn extrapolation_step_deg(&self) -> f64 {
        self.node_step_q6
            .map_or(UNKNOWN_STEP_DEG, |s| EXTRAPOLATION_SHARE * s as f64 / 64.0)
    }

    /// At the start of a loop, as for a node with a range, a start flag is believed at any
    /// angle; after a loss only near 0 degrees.
    fn start_believed_anywhere(&self) -> bool {
        self.last_node_q6.is_none() && self.placed_anchor_deg.is_none() && !self.just_regained
    }

    /// After the node at `pos` failed: `Some(true)` if the records after it frame and agree
    /// with the last good node (the node alone is bad), `Some(false)` if the boundaries are
    /// lost (or a descriptor or request may start here), `None` to wait for more bytes.
    fn lone_bad_node(&self, pos: usize, at_end: bool) -> Option<bool> {
        let b = &self.buf[pos..];
        if b[0] == SYNC
            && (b.len() < 2
                || b[1] == DESCRIPTOR_SYNC
                || (self.accept_commands && !matches!(parse_request(b), RequestParse::Invalid)))
        {
            return Some(false);
        }
        if b.len() < 5 * (1 + LOOKAHEAD_RECORDS) && !at_end {
            return None;
        }
        let mut last = self.last_node_q6;
        let mut gap = self.since_ranged + 1;
        for r in b[5..].chunks_exact(5).take(LOOKAHEAD_RECORDS) {
            let Some(n) = frame_node(r) else {
                return Some(false);
            };
            if n.dist_q2 == 0 {
                gap += 1;
                continue;
            }
            if !plausible(&n, last, gap) {
                return Some(false);
            }
            last = Some(n.angle_q6);
            gap = 0;
        }
        Some(true)
    }

    fn hunt_node(
        &mut self,
        pos: usize,
        at_sample: usize,
        events: &mut Vec<Event>,
        at_end: bool,
    ) -> Hunt {
        let b = &self.buf[pos..];
        if b.is_empty() {
            return Hunt::NeedMore;
        }
        if b[0] == SYNC {
            match self.try_descriptor_or_command(pos, at_sample, events) {
                Some(Some(n)) => return Hunt::Found(n),
                Some(None) if !at_end => return Hunt::NeedMore,
                _ => {}
            }
        }
        let b = &self.buf[pos..];
        if b.len() < 5 * HUNT_MAX_RECORDS && !at_end {
            return Hunt::NeedMore;
        }
        // Consecutive records that all frame; those with a range advance by one steady step
        // (no-return nodes between them count as nodes, their angles as nothing) and, soon
        // after a loss, start near the last good node.
        let continuity = self
            .last_node_q6
            .filter(|_| self.hunt_skipped < HUNT_CONTINUITY_BYTES);
        let mut prev: Option<u32> = None;
        let mut gap = 0u32;
        let mut per_node_step: Option<u32> = None;
        let mut ranged = 0usize;
        let mut framed = 0usize;
        for r in b.chunks_exact(5).take(HUNT_MAX_RECORDS) {
            let Some(n) = frame_node(r) else {
                return Hunt::Skip;
            };
            framed += 1;
            if n.dist_q2 == 0 {
                gap += 1;
                continue;
            }
            if n.angle_q6 >= FULL_CIRCLE_Q6 {
                return Hunt::Skip;
            }
            match prev {
                None => {
                    if let Some(last) = continuity
                        && forward_q6(last, n.angle_q6) > MAX_HUNT_GAP_Q6 + gap * MAX_HUNT_STEP_Q6
                    {
                        return Hunt::Skip;
                    }
                }
                Some(p) => {
                    let step = forward_q6(p, n.angle_q6);
                    let nodes = gap + 1;
                    if step < nodes || step > nodes * MAX_HUNT_STEP_Q6 {
                        return Hunt::Skip;
                    }
                    if n.start && n.angle_q6 >= p && !near_zero(n.angle_q6) {
                        return Hunt::Skip;
                    }
                    let per = step / nodes;
                    match per_node_step {
                        None => per_node_step = Some(per),
                        Some(f) if per.abs_diff(f) > (f / 4).max(4) => return Hunt::Skip,
                        Some(_) => {}
                    }
                }
            }
            prev = Some(n.angle_q6);
            gap = 0;
            ranged += 1;
            if ranged >= HUNT_RANGED {
                break;
            }
        }
        if ranged < HUNT_RANGED && framed < HUNT_MAX_RECORDS {
            return Hunt::Skip;
        }
        // Lock here: the locked decoder takes these records from the first (its checks are
        // looser than the ones above, so it makes progress), with no trusted angle yet.
        self.regained();
        self.last_node_q6 = None;
        self.since_ranged = 0;
        self.placed_anchor_deg = None;
        self.just_regained = true;
        self.set_locked(true);
        Hunt::Found(0)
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

/// One standard node as its fields say.
#[derive(Debug, Clone, Copy)]
struct Node {
    angle_q6: u32,
    dist_q2: u16,
    quality: u8,
    start: bool,
}

impl Node {
    fn sample(&self) -> Sample {
        Sample {
            angle_deg: self.angle_q6 as f32 / 64.0,
            distance_mm: self.dist_q2 as f32 / 4.0,
            quality: self.quality,
            start: self.start,
        }
    }
}

/// The SDK's framing of one standard node (`n` holds 5 bytes): the start flag and its inverse
/// differ, and the check bit is set.
#[inline]
fn frame_node(n: &[u8]) -> Option<Node> {
    let b0 = n[0];
    let start = b0 & 1 != 0;
    if start == (b0 & 2 != 0) {
        return None;
    }
    let angle_word = u16::from_le_bytes([n[1], n[2]]);
    if angle_word & 1 == 0 {
        return None;
    }
    Some(Node {
        angle_q6: (angle_word >> 1) as u32,
        dist_q2: u16::from_le_bytes([n[3], n[4]]),
        quality: b0 >> 2,
        start,
    })
}

/// Plausibility of a node with a range after the last node with a range, at `last` (Q6
/// degrees), `gap` records before.
#[inline]
fn plausible(n: &Node, last: Option<u32>, gap: u32) -> bool {
    if n.angle_q6 >= FULL_CIRCLE_Q6 {
        return false;
    }
    let Some(last) = last else {
        return true;
    };
    if forward_q6(last, n.angle_q6) > MAX_NODE_STEP_Q6 + gap * MAX_GAP_STEP_Q6 {
        return false;
    }
    let wrapped = n.angle_q6 < last;
    !(n.start && !wrapped && !near_zero(n.angle_q6))
}

/// Gives zero-distance samples (in stream order) the angles their neighbours imply: evenly
/// between the node before them (`from`, degrees) and the node with a range after them (`to`:
/// its angle and start flag), or by `step_deg` a node ahead of the one or back from the other
/// when only one is known; with neither, their own angle fields are all there is.
///
/// A start flag among them is believed where the span crosses 0 degrees (placed ahead alone:
/// comes near it), near 0 degrees, or anywhere if `start_anywhere`; the wrap is then put at it (the nodes before it stay below
/// 360 degrees), as it is put before a node with a range that carries the flag.
fn place_zeros(
    zeros: &mut [Sample],
    from: Option<f64>,
    to: Option<(f64, bool)>,
    step_deg: f64,
    start_anywhere: bool,
) {
    let k = zeros.len();
    if k == 0 {
        return;
    }
    // Unwrapped positions, and the ends of the span they lie in.
    let (lo, hi, mut pos): (f64, f64, Vec<f64>) = match (from, to) {
        (Some(a), Some((b, _))) => {
            let span = (b - a).rem_euclid(360.0);
            let pos = (1..=k)
                .map(|j| a + span * j as f64 / (k + 1) as f64)
                .collect();
            (a, a + span, pos)
        }
        (Some(a), None) => {
            let pos = (1..=k).map(|j| a + step_deg * j as f64).collect();
            (a, a + step_deg * (k + 1) as f64, pos)
        }
        (None, Some((b, _))) => {
            let mut lo = b - step_deg * (k + 1) as f64;
            let mut hi = b;
            if lo < 0.0 {
                lo += 360.0;
                hi += 360.0;
            }
            let pos = (1..=k).map(|j| lo + step_deg * j as f64).collect();
            (lo, hi, pos)
        }
        (None, None) => {
            let pos: Vec<f64> = zeros.iter().map(|z| z.angle_deg as f64).collect();
            (0.0, 0.0, pos)
        }
    };
    let wrap = ((lo / 360.0).floor() + 1.0) * 360.0;
    let slack = if to.is_none() {
        FLUSH_START_SLACK_DEG
    } else {
        0.0
    };
    let crossing = (from.is_some() || to.is_some()) && hi + slack >= wrap;
    let mut split = None;
    for (j, z) in zeros.iter_mut().enumerate() {
        if z.start {
            let believed = split.is_none() && (crossing || start_anywhere || near_zero_deg(pos[j]));
            if believed {
                split = Some(j);
            } else {
                z.start = false;
            }
        }
    }
    if split.is_none() && to.is_some_and(|t| t.1) {
        split = Some(k);
    }
    if crossing && let Some(s) = split {
        for (j, p) in pos.iter_mut().enumerate() {
            *p = if j < s {
                p.min(wrap - BEFORE_WRAP_DEG)
            } else {
                p.max(wrap)
            };
        }
    }
    for (z, p) in zeros.iter_mut().zip(pos) {
        let a = p.rem_euclid(360.0) as f32;
        z.angle_deg = if a >= 360.0 { 0.0 } else { a };
    }
}

fn near_zero_deg(a: f64) -> bool {
    let a = a.rem_euclid(360.0);
    let window = START_FLAG_WINDOW_Q6 as f64 / 64.0;
    !(window..=360.0 - window).contains(&a)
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

    /// Slamtec's SDK framing, written from reference sections 1.10 and 1.7, not from this
    /// decoder: the loop bytes are cut into 5-byte nodes; byte 0 must have bit 0 != bit 1 (else
    /// it is dropped), byte 1 must have bit 0 set (else the node restarts and that byte is
    /// dropped); a node with S = 1 publishes the scan in progress and starts the next, and
    /// nodes before the first S are dropped. The published scans, as (angle Q6, distance Q2,
    /// quality) per node.
    fn sdk_scans(body: &[u8]) -> Vec<Vec<(u16, u16, u8)>> {
        let mut rec: Vec<u8> = Vec::with_capacity(5);
        let mut scans = Vec::new();
        let mut current: Option<Vec<(u16, u16, u8)>> = None;
        for &b in body {
            match rec.len() {
                0 if (b & 1) == ((b >> 1) & 1) => continue,
                1 if b & 1 == 0 => {
                    rec.clear();
                    continue;
                }
                _ => rec.push(b),
            }
            if rec.len() == 5 {
                let node = (
                    u16::from_le_bytes([rec[1], rec[2]]) >> 1,
                    u16::from_le_bytes([rec[3], rec[4]]),
                    rec[0] >> 2,
                );
                if rec[0] & 1 == 1 {
                    scans.extend(current.take());
                    current = Some(Vec::new());
                }
                if let Some(c) = current.as_mut() {
                    c.push(node);
                }
                rec.clear();
            }
        }
        scans
    }

    /// One node of a hand-made A1 stream: its true angle and what it sends.
    struct A1Node {
        true_q6: u16,
        field_q6: u16,
        dist_q2: u16,
        quality: u8,
        start: bool,
    }

    /// `revs` revolutions as a real A1 sends them: about 360 nodes a revolution at a rate
    /// that varies from one to the next, 42% with no return in runs (dark and far stretches;
    /// revolution 2 has a 130-node stretch, revolutions 4 and 5 start with one), and the angle
    /// field of those out of sequence by 3 to 40 degrees either way (one in 20 beyond 360
    /// degrees), their quality mostly 0. The start flag is on each revolution's first node.
    fn a1_like_stream(seed: u64, revs: usize) -> (Vec<u8>, Vec<A1Node>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut bytes = Descriptor::looping(ans::MEASUREMENT, 5).encode().to_vec();
        let mut nodes = Vec::new();
        let mut in_zero_run = false;
        for r in 0..revs {
            let n = 360 + rng.random_range(-3i32..=3) as usize;
            let step = 360.0 * 64.0 / n as f64;
            let phase = rng.random::<f64>() * step;
            for i in 0..n {
                let true_q6 = (phase + i as f64 * step).round() as u16 % (360 * 64);
                in_zero_run = if in_zero_run {
                    rng.random::<f64>() < 0.75
                } else {
                    rng.random::<f64>() < 0.18
                };
                let zero = in_zero_run
                    || (r == 2 && (100..230).contains(&i))
                    || (r == 4 && i == 0)
                    || (r == 5 && i < 3);
                let node = if zero {
                    let field = if rng.random_range(0..20) == 0 {
                        360 * 64 + rng.random_range(0..9000)
                    } else {
                        let off = rng.random_range(3.0..40.0) * 64.0;
                        let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
                        (true_q6 as f64 + sign * off).rem_euclid(360.0 * 64.0) as u16
                    };
                    let quality = if rng.random_range(0..8) == 0 {
                        rng.random_range(1..=3)
                    } else {
                        0
                    };
                    A1Node {
                        true_q6,
                        field_q6: field,
                        dist_q2: 0,
                        quality,
                        start: i == 0,
                    }
                } else {
                    A1Node {
                        true_q6,
                        field_q6: true_q6,
                        dist_q2: rng.random_range(500 * 4..6000 * 4),
                        quality: rng.random_range(10..=15),
                        start: i == 0,
                    }
                };
                bytes.extend(encode_node(
                    node.field_q6,
                    node.dist_q2,
                    node.quality,
                    node.start,
                ));
                nodes.push(node);
            }
        }
        (bytes, nodes)
    }

    #[test]
    fn zero_distance_nodes_at_out_of_sequence_angles_keep_what_the_sdk_keeps() {
        for seed in [1, 2, 3] {
            let revs = 8;
            let (bytes, nodes) = a1_like_stream(seed, revs);
            let zeros = nodes.iter().filter(|n| n.dist_q2 == 0).count();
            let share = zeros as f64 / nodes.len() as f64;
            assert!((0.35..0.55).contains(&share), "{share} with no return");
            let sdk = sdk_scans(&bytes[DESCRIPTOR_LEN..]);
            let ours = crate::rplidar::decode_capture(&bytes);
            assert_eq!(sdk.len(), revs - 1);
            assert_eq!(ours.scans.len(), sdk.len(), "revolutions");
            assert_eq!(ours.stats.skipped_bytes, 0, "{:?}", ours.stats);
            assert_eq!(ours.stats.implausible_records, 0, "{:?}", ours.stats);
            assert_eq!(ours.stats.resyncs, 0, "{:?}", ours.stats);
            // The true angles of the nodes the SDK published, in order.
            let mut truth = nodes.iter().skip_while(|n| !n.start).map(|n| n.true_q6);
            let mut seen_return = false;
            for (k, (scan, want)) in ours.scans.iter().zip(&sdk).enumerate() {
                let got = &scan.samples;
                assert_eq!(got.len(), want.len(), "seed {seed} revolution {k}");
                for (j, (s, &(angle, dist, quality))) in got.iter().zip(want).enumerate() {
                    let true_deg = truth.next().unwrap() as f32 / 64.0;
                    assert_eq!(s.distance_mm, dist as f32 / 4.0);
                    assert_eq!(s.quality, quality);
                    assert_eq!(s.start, j == 0, "revolution {k} sample {j}");
                    if dist != 0 {
                        assert_eq!(s.angle_deg, angle as f32 / 64.0);
                        seen_return = true;
                    } else {
                        // Placed by its neighbours: near its true angle, not its field. Those
                        // before the stream's first return have one neighbour and no step yet
                        // (they go just before it).
                        let e = (s.angle_deg - true_deg).rem_euclid(360.0);
                        let e = e.min(360.0 - e);
                        let bound = if seen_return { 2.0 } else { 20.0 };
                        assert!(e < bound, "revolution {k} sample {j}: {e} degrees off");
                    }
                    if j > 0 {
                        assert!(s.angle_deg >= got[j - 1].angle_deg, "ascending");
                    }
                }
                // The ROS form: one ray a node, +inf for each no return.
                let ros = crate::rplidar::to_laser_scan(got, 1.0, 1e-3, 0.15, 12.0).unwrap();
                assert_eq!(ros.ranges.len(), got.len());
                let no_return = got.iter().filter(|s| s.distance_mm == 0.0).count();
                assert_eq!(
                    ros.ranges.iter().filter(|r| r.is_infinite()).count(),
                    no_return
                );
            }
        }
    }

    #[test]
    fn a_bad_node_costs_that_node_alone() {
        let revs = 4;
        let (mut bytes, nodes) = a1_like_stream(9, revs);
        // Three nodes with a range in revolution 1, each after a node with a range: one
        // with its angle 90 degrees off, one with its check bit cleared, one with a start
        // flag half way round.
        let candidates: Vec<usize> = (420..nodes.len())
            .filter(|&i| nodes[i].dist_q2 != 0 && nodes[i - 1].dist_q2 != 0)
            .filter(|&i| nodes[i + 1].dist_q2 != 0 && !nodes[i].start)
            .collect();
        let bad = [candidates[10], candidates[40], candidates[70]];
        let at = |i: usize| DESCRIPTOR_LEN + 5 * i;
        let n = &nodes[bad[0]];
        let moved = encode_node(
            (n.true_q6 + 90 * 64) % (360 * 64),
            n.dist_q2,
            n.quality,
            false,
        );
        bytes[at(bad[0])..at(bad[0]) + 5].copy_from_slice(&moved);
        bytes[at(bad[1]) + 1] &= !1;
        bytes[at(bad[2])] = (bytes[at(bad[2])] & !3) | 1;
        let ours = crate::rplidar::decode_capture(&bytes);
        assert_eq!(
            ours.stats.samples as usize,
            nodes.len() - 3,
            "{:?}",
            ours.stats
        );
        assert_eq!(ours.stats.implausible_records, 2, "{:?}", ours.stats);
        assert_eq!(ours.stats.skipped_bytes, 15, "{:?}", ours.stats);
        assert_eq!(ours.stats.resyncs, 0, "{:?}", ours.stats);
        assert_eq!(ours.scans.len(), revs - 1);
        let starts: usize = ours
            .scans
            .iter()
            .map(|s| s.samples.iter().filter(|x| x.start).count())
            .sum();
        assert_eq!(starts, revs - 1, "the fake start is not believed");
    }
}
