//! Revolutions from samples, and their conversion to the ROS `LaserScan` convention.
//!
//! RPLiDAR angles grow clockwise and the device measures in that order. ROS angles grow
//! counter-clockwise, so the device's clockwise angle `a` becomes `pi - a` (rplidar_ros's
//! mapping, reference section 1.7) and the array is reversed: `ranges[0]` is the last sample
//! measured. The message stays exact in time as well: `stamp` is the time of `ranges[0]` and
//! `time_increment` is negative, so ray `j` was measured at `stamp + j * time_increment` as
//! ROS's `laser_geometry` assumes.

use crate::lidar2d::LaserScan;
use crate::rplidar::stream::Sample;

/// The SDK's buffer cap: a "revolution" longer than this is junk, not a scan.
pub const MAX_SAMPLES_PER_SCAN: usize = 8192;
/// A new revolution may begin only after this much of the current one (degrees).
const MIN_COVERAGE_DEG: f32 = 180.0;

/// Cuts a sample stream into revolutions: at a start flag or at the angle wrap, whichever comes
/// first, once the current revolution covers half a turn (so a flag next to the wrap does not
/// make a one-sample scan). Samples before the first boundary are dropped, as the SDK does.
#[derive(Debug, Default)]
pub struct ScanAssembler {
    current: Vec<Sample>,
    coverage_deg: f32,
    started: bool,
    /// Revolutions dropped for exceeding [`MAX_SAMPLES_PER_SCAN`].
    pub oversized: u64,
    /// Samples dropped for going backwards (not across 0 degrees).
    pub out_of_order: u64,
}

impl ScanAssembler {
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets the revolution in progress (after a stop, a restart or a reconnection).
    pub fn reset(&mut self) {
        self.current.clear();
        self.coverage_deg = 0.0;
        self.started = false;
    }

    /// Samples of the revolution in progress.
    pub fn pending(&self) -> usize {
        self.current.len()
    }

    /// Adds one sample; returns the revolution it closes, if any.
    ///
    /// A sample behind the previous one that does not cross 0 degrees (a step back of more
    /// than half a turn that is not a wrap from the last quarter to the first) is dropped: it
    /// can only be junk that passed the decoder's checks, and letting it in would split the
    /// revolution in two.
    pub fn push(&mut self, s: Sample) -> Option<Vec<Sample>> {
        let mut boundary = s.start;
        let mut step = 0.0;
        if let Some(last) = self.current.last() {
            step = (s.angle_deg - last.angle_deg).rem_euclid(360.0);
            let wrap = last.angle_deg > 270.0 && s.angle_deg < 90.0;
            if step > 180.0 && !wrap {
                self.out_of_order += 1;
                return None;
            }
            boundary |= wrap;
        }
        if !self.started {
            // Keep the last sample only, to see the wrap.
            self.current.clear();
            self.current.push(s);
            self.coverage_deg = 0.0;
            self.started = boundary;
            return None;
        }
        if boundary && self.coverage_deg >= MIN_COVERAGE_DEG {
            let done = std::mem::replace(&mut self.current, Vec::with_capacity(2048));
            self.current.push(s);
            self.coverage_deg = 0.0;
            return Some(done);
        }
        self.coverage_deg += step;
        self.current.push(s);
        if self.current.len() > MAX_SAMPLES_PER_SCAN {
            self.oversized += 1;
            self.reset();
        }
        None
    }
}

/// Converts one revolution (device order) to a ROS `LaserScan`.
///
/// `last_sample_time` is the time of the revolution's last sample (which becomes `ranges[0]`
/// and the stamp) and `sample_period` the time between samples (seconds). The ray grid comes
/// from the sample angles: the step is the median angle difference, each sample goes to the
/// ray its angle falls on (samples lost on the line leave rays with no return rather than
/// shifting their neighbours; every sample keeps a ray of its own), and the grid is the
/// least-squares line through them. A range
/// of 0 (no return) becomes `+inf` as rplidar_ros publishes it. Returns `None` for fewer than
/// two samples.
pub fn to_laser_scan(
    samples: &[Sample],
    last_sample_time: f64,
    sample_period: f64,
    range_min_m: f64,
    range_max_m: f64,
) -> Option<LaserScan> {
    let n = samples.len();
    if n < 2 {
        return None;
    }
    // Unwrapped clockwise angles, degrees.
    let mut unwrapped = Vec::with_capacity(n);
    let mut acc = samples[0].angle_deg as f64;
    unwrapped.push(acc);
    let mut steps = Vec::with_capacity(n - 1);
    for w in samples.windows(2) {
        let step = ((w[1].angle_deg - w[0].angle_deg) as f64).rem_euclid(360.0);
        steps.push(step);
        acc += step;
        unwrapped.push(acc);
    }
    steps.sort_by(f64::total_cmp);
    let step = steps[steps.len() / 2];
    if step <= 0.0 {
        return None;
    }
    // Ray index of every sample, step by step: a normal step moves one ray, a step of about
    // k median steps (samples lost between) moves k. Rounding each step, not the distance from
    // the first sample, keeps the quantised angles (1/64 degree) from drifting a ray off.
    let mut rays: Vec<(usize, usize)> = Vec::with_capacity(n);
    rays.push((0, 0));
    for i in 1..n {
        let d = unwrapped[i] - unwrapped[i - 1];
        let k = rays[i - 1].0 + ((d / step).round() as usize).max(1);
        rays.push((k, i));
    }
    let count = rays.last().map_or(0, |r| r.0) + 1;
    if count > MAX_SAMPLES_PER_SCAN {
        return None;
    }
    let (alpha, beta) = fit_line(
        &rays.iter().map(|&(k, _)| k as f64).collect::<Vec<_>>(),
        &rays.iter().map(|&(_, i)| unwrapped[i]).collect::<Vec<_>>(),
    );
    let last_deg = alpha + beta * (count - 1) as f64;
    let angle_min = wrap_pi(std::f64::consts::PI - last_deg.to_radians());
    let mut ranges = vec![f32::INFINITY; count];
    let mut intensities = vec![0.0f32; count];
    for &(k, i) in &rays {
        let s = &samples[i];
        let j = count - 1 - k;
        if s.distance_mm > 0.0 {
            ranges[j] = s.distance_mm / 1000.0;
        }
        intensities[j] = s.quality as f32;
    }
    Some(LaserScan {
        stamp: last_sample_time,
        angle_min,
        angle_increment: beta.to_radians(),
        time_increment: -sample_period,
        range_min: range_min_m,
        range_max: range_max_m,
        ranges,
        intensities,
    })
}

/// Least-squares `y = a + b x`.
fn fit_line(x: &[f64], y: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let mean_x = x.iter().sum::<f64>() / n;
    let mean_y = y.iter().sum::<f64>() / n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (xi, yi) in x.iter().zip(y) {
        sxy += (xi - mean_x) * (yi - mean_y);
        sxx += (xi - mean_x) * (xi - mean_x);
    }
    let b = sxy / sxx;
    (mean_y - b * mean_x, b)
}

fn wrap_pi(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    (a + PI).rem_euclid(TAU) - PI
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(angle_deg: f32, start: bool) -> Sample {
        Sample {
            angle_deg,
            distance_mm: 1000.0 + angle_deg,
            quality: 15,
            start,
        }
    }

    #[test]
    fn revolutions_split_at_the_start_flag_or_the_wrap() {
        let mut asm = ScanAssembler::new();
        let mut scans = Vec::new();
        // Starts mid-revolution: dropped until the first boundary.
        for rev in 0..3 {
            for i in 0..360 {
                let a = ((i as f32) + 200.0) % 360.0;
                // Revolution 1 loses its flagged sample: the wrap still splits it.
                let start = a == 0.0 && rev != 1;
                if let Some(s) = asm.push(sample(a, start)) {
                    scans.push(s);
                }
            }
        }
        assert_eq!(scans.len(), 2);
        for s in &scans {
            assert_eq!(s.len(), 360);
            assert_eq!(s[0].angle_deg, 0.0);
        }
        // A flag next to the wrap does not make a tiny scan.
        let mut asm = ScanAssembler::new();
        let mut sizes = Vec::new();
        for _ in 0..3 {
            for i in 0..360 {
                let a = i as f32;
                if let Some(s) = asm.push(sample(a, i == 1)) {
                    sizes.push(s.len());
                }
            }
        }
        // The first revolution starts at the flag (1 degree), later ones at the wrap.
        assert_eq!(sizes, vec![359, 360]);
    }

    #[test]
    fn ros_conversion_reverses_to_counter_clockwise() {
        // Clockwise samples at 10, 11, ..., 19 degrees, 1 ms apart.
        let samples: Vec<Sample> = (0..10).map(|i| sample(10.0 + i as f32, false)).collect();
        let scan = to_laser_scan(&samples, 5.009, 1e-3, 0.15, 12.0).unwrap();
        assert_eq!(scan.ranges.len(), 10);
        assert!((scan.angle_increment - 1f64.to_radians()).abs() < 1e-9);
        // ranges[0] is the last sample (19 deg clockwise = 161 deg counter-clockwise).
        assert!((scan.angle_min - 161f64.to_radians()).abs() < 1e-9);
        assert!((scan.ranges[0] - 1.019).abs() < 1e-6);
        assert!((scan.stamp - 5.009).abs() < 1e-12);
        assert!((scan.time_increment + 1e-3).abs() < 1e-15);
        // Every ray: angle pi - a and time t0 + i * dt of its sample.
        for (j, s) in samples.iter().rev().enumerate() {
            let ros = std::f64::consts::PI - (s.angle_deg as f64).to_radians();
            assert!((scan.angle(j) - ros).abs() < 1e-6);
        }
        let mut missing = samples.clone();
        missing[9].distance_mm = 0.0;
        let scan = to_laser_scan(&missing, 0.0, 1e-3, 0.15, 12.0).unwrap();
        assert!(scan.ranges[0].is_infinite() && !scan.is_valid(0));
        // Samples lost on the line leave empty rays; the others keep their angles.
        // Express-mode angles: a step of 0.4955 degrees quantised to 1/64 (steps of 31 and 32
        // Q6): one ray per sample over a whole revolution, none merged.
        let quantised: Vec<Sample> = (0..726)
            .map(|i| sample(((i as f64 * 0.4955 * 64.0).round() / 64.0) as f32, false))
            .collect();
        let scan = to_laser_scan(&quantised, 0.0, 1e-3, 0.15, 12.0).unwrap();
        assert_eq!(scan.ranges.len(), 726);
        assert!((scan.angle_increment.to_degrees() - 0.4955).abs() < 1e-4);
        let mut gappy = samples.clone();
        gappy.drain(3..6);
        let scan = to_laser_scan(&gappy, 0.0, 1e-3, 0.15, 12.0).unwrap();
        assert_eq!(scan.ranges.len(), 10);
        assert_eq!(scan.ranges.iter().filter(|r| r.is_infinite()).count(), 3);
        for (j, s) in samples.iter().rev().enumerate() {
            let ros = std::f64::consts::PI - (s.angle_deg as f64).to_radians();
            assert!((scan.angle(j) - ros).abs() < 1e-6);
        }
    }
}
