//! Pairing a log's messages into frames, streaming: each camera frame with the nearest scan of
//! each LiDAR and the odometry around it, within bounds. Only a few seconds of messages are
//! held, however long the log.
//!
//! Times are the messages' header stamps. A stream may arrive slightly out of order (messages
//! are put back in order and counted); a stamp that goes back by more than the clock-jump bound
//! is a clock jump: what is pending is paired with what came before, then the buffers start
//! afresh.

use std::collections::VecDeque;

use nalgebra::{Translation3, UnitQuaternion, Vector3};

use crate::geometry::Pose3;
use crate::image_decode::{self, ImageDecodeError, RawImage};
use crate::lidar2d::LaserScan;
use crate::log::msgs::{CompressedImageMsg, ImageMsg};

/// Bounds of the pairing.
#[derive(Debug, Clone)]
pub struct PairingConfig {
    /// Largest distance between an image's time and the middle of a scan's sweep.
    pub max_scan_gap_s: f64,
    /// Largest gap between two odometry samples to interpolate across.
    pub max_odom_gap_s: f64,
    /// How far odometry may be extrapolated past its first or last sample.
    pub odom_extrapolate_s: f64,
    /// A stamp going back by more than this is a clock jump.
    pub clock_jump_s: f64,
    /// An image is paired once every stream has passed its time by this much (or the log ended,
    /// or some stream has passed it by `stall_s`: a stream that stopped does not stall the map).
    pub horizon_s: f64,
    pub stall_s: f64,
    /// Odometry and scans are kept this long behind the oldest pending image (or the newest
    /// message), for images that arrive late: a camera's latency, or the simulator's renderer
    /// in `lidarcam run --emulate`, which sends a frame a second or more after its stamp on a
    /// busy machine.
    pub keep_s: f64,
}

impl Default for PairingConfig {
    fn default() -> Self {
        PairingConfig {
            max_scan_gap_s: 0.12,
            max_odom_gap_s: 0.25,
            odom_extrapolate_s: 0.05,
            clock_jump_s: 1.0,
            horizon_s: 0.4,
            stall_s: 2.0,
            keep_s: 3.0,
        }
    }
}

/// One odometry sample: the base's planar pose in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdomSample {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl OdomSample {
    pub fn from_pose(t: f64, p: &Pose3) -> OdomSample {
        let (_, _, yaw) = p.rotation.euler_angles();
        OdomSample {
            t,
            x: p.translation.x,
            y: p.translation.y,
            yaw,
        }
    }

    pub fn pose(&self) -> Pose3 {
        Pose3::from_parts(
            Translation3::new(self.x, self.y, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw),
        )
    }
}

fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// Odometry samples in time order, interpolated.
#[derive(Debug, Clone, Default)]
pub struct PoseTrack {
    samples: VecDeque<OdomSample>,
}

impl PoseTrack {
    /// Adds a sample in its time order; returns whether it came out of order.
    pub fn push(&mut self, s: OdomSample) -> bool {
        match self.samples.back() {
            Some(last) if s.t < last.t => {
                let i = self.samples.partition_point(|x| x.t < s.t);
                self.samples.insert(i, s);
                true
            }
            _ => {
                self.samples.push_back(s);
                false
            }
        }
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn latest(&self) -> Option<f64> {
        self.samples.back().map(|s| s.t)
    }

    pub fn clear(&mut self) {
        self.samples.clear();
    }

    /// Drops samples older than `t`, keeping the last one before it (to interpolate at `t`).
    pub fn prune_before(&mut self, t: f64) {
        while self.samples.len() > 2 && self.samples[1].t < t {
            self.samples.pop_front();
        }
    }

    /// The interpolated pose at `t`, `None` outside the samples (beyond the extrapolation
    /// bound) or across a gap longer than `max_gap`.
    pub fn at(&self, t: f64, cfg: &PairingConfig) -> Option<OdomSample> {
        let (first, last) = (self.samples.front()?, self.samples.back()?);
        // Held constant past the ends: over the few tens of milliseconds allowed, a robot at
        // walking speed moves a centimetre at most.
        if t <= first.t {
            return (first.t - t <= cfg.odom_extrapolate_s).then_some(OdomSample { t, ..*first });
        }
        if t >= last.t {
            return (t - last.t <= cfg.odom_extrapolate_s).then_some(OdomSample { t, ..*last });
        }
        let i = self.samples.partition_point(|s| s.t <= t);
        let (a, b) = (&self.samples[i - 1], &self.samples[i]);
        if b.t - a.t > cfg.max_odom_gap_s {
            return None;
        }
        let w = (t - a.t) / (b.t - a.t);
        Some(OdomSample {
            t,
            x: a.x + w * (b.x - a.x),
            y: a.y + w * (b.y - a.y),
            yaw: wrap(a.yaw + w * wrap(b.yaw - a.yaw)),
        })
    }

    /// The samples within `[t0, t1]` plus one either side: a self-contained snapshot.
    pub fn window(&self, t0: f64, t1: f64) -> PoseTrack {
        let i0 = self.samples.partition_point(|s| s.t < t0).saturating_sub(1);
        let i1 = (self.samples.partition_point(|s| s.t <= t1) + 1).min(self.samples.len());
        PoseTrack {
            samples: self.samples.range(i0..i1).copied().collect(),
        }
    }
}

/// The camera frame as the log holds it; decoded to RGB only once it is paired.
#[derive(Debug, Clone)]
pub enum ImagePayload {
    /// JPEG or PNG (`format` `jpeg`, `png`, or `"bgr8; jpeg compressed bgr8"`).
    Compressed(CompressedImageMsg),
    /// Raw pixels in one of the encodings of [`crate::image_decode::SUPPORTED_ENCODINGS`].
    Raw(ImageMsg),
}

impl ImagePayload {
    /// Checks the frame without converting its pixels (format, encoding, headers, size);
    /// returns its width and height. A frame that passes can still hold corrupt pixel data.
    pub fn check(&self) -> Result<(u32, u32), ImageDecodeError> {
        match self {
            ImagePayload::Compressed(m) => image_decode::check_compressed(&m.format, &m.data),
            ImagePayload::Raw(m) => {
                image_decode::check_raw(&RawImage::from_msg(m)).map(|()| (m.width, m.height))
            }
        }
    }

    /// Decodes to RGB.
    pub fn decode(&self) -> Result<image::RgbImage, ImageDecodeError> {
        match self {
            ImagePayload::Compressed(m) => image_decode::decode_compressed_msg(m),
            ImagePayload::Raw(m) => image_decode::decode_image_msg(m),
        }
    }
}

/// A camera frame with what it was paired with.
#[derive(Debug, Clone)]
pub struct PairedFrame {
    pub index: usize,
    pub stamp_s: f64,
    pub image: ImagePayload,
    /// The nearest scan per LiDAR (rig order), `None` where none was within the bound.
    pub scans: Vec<Option<LaserScan>>,
    /// Odometry around the frame (covers the scans' sweeps where the log has it).
    pub odometry: PoseTrack,
    /// The true base pose around the frame, when the log carries it (simulated logs).
    pub truth: PoseTrack,
}

/// What the pairing counted.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct PairingCounts {
    pub images: u64,
    /// Frames handed on to the map (with odometry and at least one scan).
    pub frames: u64,
    pub frames_without_odometry: u64,
    pub frames_without_scans: u64,
    /// Frames with some but not all LiDARs' scans.
    pub frames_missing_a_scan: u64,
    pub scans: Vec<u64>,
    pub odometry: u64,
    pub out_of_order: u64,
    pub clock_jumps: u64,
}

/// Streams messages in, frames out.
pub struct Pairer {
    pub config: PairingConfig,
    scans: Vec<VecDeque<LaserScan>>,
    scan_latest: Vec<Option<f64>>,
    odometry: PoseTrack,
    truth: PoseTrack,
    images: VecDeque<(f64, ImagePayload)>,
    /// Newest stamp of any stream, and per stream (images, odometry, then each LiDAR).
    latest: f64,
    stream_latest: Vec<f64>,
    pub counts: PairingCounts,
    next_index: usize,
}

fn scan_mid(s: &LaserScan) -> f64 {
    s.stamp + 0.5 * s.time_increment * s.ranges.len().saturating_sub(1) as f64
}

impl Pairer {
    pub fn new(lidars: usize, config: PairingConfig) -> Pairer {
        Pairer {
            config,
            scans: vec![VecDeque::new(); lidars],
            scan_latest: vec![None; lidars],
            odometry: PoseTrack::default(),
            truth: PoseTrack::default(),
            images: VecDeque::new(),
            latest: f64::NEG_INFINITY,
            stream_latest: vec![f64::NEG_INFINITY; lidars + 2],
            counts: PairingCounts {
                scans: vec![0; lidars],
                ..PairingCounts::default()
            },
            next_index: 0,
        }
    }

    /// Messages held now (images, scans, odometry samples): bounded by the horizon.
    pub fn held(&self) -> usize {
        self.images.len()
            + self.scans.iter().map(VecDeque::len).sum::<usize>()
            + self.odometry.len()
            + self.truth.len()
    }

    /// Checks a stamp against the newest of its stream; on a clock jump, pairs what is
    /// pending into `out` and starts afresh. Returns whether the message is out of order
    /// within its stream (streams interleave freely).
    fn arrive(&mut self, stream: usize, t: f64, out: &mut Vec<PairedFrame>) -> bool {
        if t < self.stream_latest[stream] - self.config.clock_jump_s {
            self.counts.clock_jumps += 1;
            self.finish_into(out);
            for s in &mut self.scans {
                s.clear();
            }
            self.scan_latest.iter_mut().for_each(|l| *l = None);
            self.odometry.clear();
            self.truth.clear();
            self.stream_latest
                .iter_mut()
                .for_each(|l| *l = f64::NEG_INFINITY);
            self.latest = t;
            self.stream_latest[stream] = t;
            return false;
        }
        let late = t < self.stream_latest[stream];
        self.stream_latest[stream] = self.stream_latest[stream].max(t);
        self.latest = self.latest.max(t);
        late
    }

    pub fn push_scan(&mut self, lidar: usize, scan: LaserScan, out: &mut Vec<PairedFrame>) {
        let t = scan.stamp;
        let late = self.arrive(2 + lidar, t, out);
        self.counts.scans[lidar] += 1;
        let q = &mut self.scans[lidar];
        if late {
            self.counts.out_of_order += 1;
            let i = q.partition_point(|s| s.stamp < t);
            q.insert(i, scan);
        } else {
            q.push_back(scan);
        }
        let l = &mut self.scan_latest[lidar];
        *l = Some(l.map_or(t, |x: f64| x.max(t)));
        self.pair_ready(out, false);
    }

    pub fn push_odometry(&mut self, s: OdomSample, out: &mut Vec<PairedFrame>) {
        // Odometry is put back in order by its track, which says when it came late.
        self.arrive(1, s.t, out);
        self.counts.odometry += 1;
        if self.odometry.push(s) {
            self.counts.out_of_order += 1;
        }
        self.pair_ready(out, false);
    }

    pub fn push_truth(&mut self, s: OdomSample) {
        self.truth.push(s);
    }

    pub fn push_image(&mut self, stamp_s: f64, image: ImagePayload, out: &mut Vec<PairedFrame>) {
        let late = self.arrive(0, stamp_s, out);
        self.counts.images += 1;
        if late {
            self.counts.out_of_order += 1;
            let i = self.images.partition_point(|(t, _)| *t < stamp_s);
            self.images.insert(i, (stamp_s, image));
        } else {
            self.images.push_back((stamp_s, image));
        }
        self.pair_ready(out, false);
    }

    /// Counts a camera frame that never enters the pairing (its image cannot be decoded),
    /// so that `images` counts every camera frame of the log.
    pub fn count_image_not_paired(&mut self) {
        self.counts.images += 1;
    }

    /// Pairs everything still pending (the log ended).
    pub fn finish_into(&mut self, out: &mut Vec<PairedFrame>) {
        self.pair_ready(out, true);
    }

    fn pair_ready(&mut self, out: &mut Vec<PairedFrame>, force: bool) {
        while let Some(&(t, _)) = self.images.front() {
            let h = self.config.horizon_s;
            let passed = |latest: Option<f64>| latest.is_some_and(|l| l >= t + h);
            let ready = force
                || self.latest >= t + self.config.stall_s
                || (passed(self.odometry.latest()) && self.scan_latest.iter().all(|l| passed(*l)));
            if !ready {
                break;
            }
            let (t, image) = self.images.pop_front().expect("front exists");
            if let Some(frame) = self.pair(t, image) {
                out.push(frame);
            }
        }
        // Keep what later images may still need.
        let keep_from = self
            .images
            .front()
            .map_or(self.latest, |(t, _)| *t)
            .min(self.latest)
            - self.config.keep_s;
        for q in &mut self.scans {
            while q.len() > 1 && q[1].stamp < keep_from {
                q.pop_front();
            }
        }
        self.odometry.prune_before(keep_from);
        self.truth.prune_before(keep_from);
    }

    fn pair(&mut self, t: f64, image: ImagePayload) -> Option<PairedFrame> {
        if self.odometry.at(t, &self.config).is_none() {
            self.counts.frames_without_odometry += 1;
            return None;
        }
        let scans: Vec<Option<LaserScan>> = self
            .scans
            .iter()
            .map(|q| {
                q.iter()
                    .filter(|s| (scan_mid(s) - t).abs() <= self.config.max_scan_gap_s)
                    .min_by(|a, b| (scan_mid(a) - t).abs().total_cmp(&(scan_mid(b) - t).abs()))
                    .cloned()
            })
            .collect();
        let found = scans.iter().filter(|s| s.is_some()).count();
        if found == 0 {
            self.counts.frames_without_scans += 1;
            return None;
        }
        if found < scans.len() {
            self.counts.frames_missing_a_scan += 1;
        }
        let (t0, t1) = scans.iter().flatten().fold((t, t), |(a, b), s| {
            let end = s.stamp + s.time_increment * s.ranges.len().saturating_sub(1) as f64;
            (a.min(s.stamp.min(end)), b.max(s.stamp.max(end)))
        });
        let index = self.next_index;
        self.next_index += 1;
        self.counts.frames += 1;
        Some(PairedFrame {
            index,
            stamp_s: t,
            image,
            scans,
            odometry: self.odometry.window(t0, t1),
            truth: self.truth.window(t, t),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(stamp: f64) -> LaserScan {
        LaserScan {
            stamp,
            angle_min: 0.0,
            angle_increment: 0.02,
            time_increment: -0.18 / 300.0,
            range_min: 0.15,
            range_max: 12.0,
            ranges: vec![1.0; 301],
            intensities: vec![10.0; 301],
        }
    }

    fn odo(t: f64) -> OdomSample {
        OdomSample {
            t,
            x: 0.25 * t,
            y: 0.0,
            yaw: 0.1 * t,
        }
    }

    #[test]
    fn odometry_interpolates_and_refuses_gaps() {
        let cfg = PairingConfig::default();
        let mut track = PoseTrack::default();
        for k in 0..10 {
            track.push(odo(k as f64 * 0.02));
        }
        track.push(odo(1.0)); // a gap of 0.82 s
        let p = track.at(0.05, &cfg).unwrap();
        assert!((p.x - 0.0125).abs() < 1e-12 && (p.yaw - 0.005).abs() < 1e-12);
        assert!(track.at(0.5, &cfg).is_none());
        assert!(track.at(1.04, &cfg).is_some() && track.at(1.2, &cfg).is_none());
        // Yaw interpolates through the wrap.
        let mut t2 = PoseTrack::default();
        t2.push(OdomSample {
            t: 0.0,
            x: 0.0,
            y: 0.0,
            yaw: 3.1,
        });
        t2.push(OdomSample {
            t: 0.1,
            x: 0.0,
            y: 0.0,
            yaw: -3.1,
        });
        let mid = t2.at(0.05, &cfg).unwrap().yaw;
        assert!((mid.abs() - std::f64::consts::PI).abs() < 1e-9, "{mid}");
    }

    #[test]
    fn frames_pair_with_the_nearest_scans_and_skip_what_cannot_pair() {
        let mut p = Pairer::new(2, PairingConfig::default());
        let mut out = Vec::new();
        // Odometry at 50 Hz for 4 s; LiDAR 0 at 5.5 Hz throughout, LiDAR 1 only for 2 s.
        let mut events: Vec<(f64, u8)> = (0..200).map(|k| (k as f64 * 0.02, 0)).collect();
        events.extend((1..22).map(|k| (k as f64 / 5.5, 1)));
        events.extend((1..11).map(|k| (k as f64 / 5.5 + 0.03, 2)));
        events.extend((0..8).map(|k| (0.25 + k as f64 * 0.5, 3)));
        events.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (t, kind) in events {
            match kind {
                0 => p.push_odometry(odo(t), &mut out),
                1 => p.push_scan(0, scan(t), &mut out),
                2 => p.push_scan(1, scan(t), &mut out),
                _ => p.push_image(t, ImagePayload::Compressed(Default::default()), &mut out),
            }
            // Bounded by the stall bound plus what is kept for late images, of every stream
            // (50 + 2 x 5.5 + 2 Hz), however long the stream runs.
            let bound = (p.config.stall_s + p.config.keep_s + 0.5) * 63.0;
            assert!(
                (p.held() as f64) < bound,
                "buffers stay bounded: {}",
                p.held()
            );
        }
        p.finish_into(&mut out);
        assert_eq!(p.counts.images, 8);
        assert_eq!(out.len() as u64, p.counts.frames);
        for f in &out {
            let s0 = f.scans[0].as_ref().expect("LiDAR 0 always there");
            assert!((scan_mid(s0) - f.stamp_s).abs() <= 0.12);
            assert!(f.odometry.at(s0.stamp, &p.config).is_some());
        }
        // After 2 s LiDAR 1 is gone: those frames miss a scan but are still mapped.
        assert!(p.counts.frames_missing_a_scan >= 3, "{:?}", p.counts);
        assert!(out.iter().any(|f| f.scans[1].is_some()));
    }

    #[test]
    fn out_of_order_and_clock_jumps_are_counted() {
        let mut p = Pairer::new(1, PairingConfig::default());
        let mut out = Vec::new();
        for k in 0..100 {
            p.push_odometry(odo(k as f64 * 0.02), &mut out);
        }
        p.push_odometry(odo(1.7), &mut out); // late, put back in order
        assert_eq!(p.counts.out_of_order, 1);
        p.push_image(1.9, ImagePayload::Compressed(Default::default()), &mut out);
        p.push_odometry(odo(0.1), &mut out); // 1.88 s back: a jump
        assert_eq!(p.counts.clock_jumps, 1);
        // The pending image was paired (no scan: skipped and counted) before the reset.
        assert_eq!(p.counts.frames_without_scans, 1);
        assert_eq!(p.held(), 1);
    }
}
