//! Wheel odometry from the Kobuki's feedback: wrap-safe encoder deltas, differential-drive
//! integration, the gyro's heading used in place of the wheels' (kobuki_node's default,
//! `use_imu_heading`), velocities over the firmware's clock, and covariances propagated from a
//! wheel-slip model.
//!
//! The reference driver composes poses with an Euler step (x += ds cos(theta_before)). Here the
//! step uses the heading halfway through it, which is exact to second order on an arc and costs
//! nothing; over a 20 m path with turns the Euler step drifts by centimetres more.

use serde::Serialize;

use crate::kobuki::protocol::{BasicSensorData, InertialData};
use crate::rig::BaseSpec;

/// Where the heading comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HeadingSource {
    /// The gyro's integrated heading (zeroed at the first reading), as kobuki_node does by
    /// default; the wheels give only the distance. Falls back to the wheels for frames without
    /// an inertial sub-payload.
    #[default]
    Gyro,
    /// The wheels' difference, divided by the wheel base.
    Encoders,
}

/// The base's geometry and the noise model of its odometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryConfig {
    pub wheel_base_m: f64,
    pub ticks_per_metre: f64,
    pub heading: HeadingSource,
    /// Variance of each wheel's travel per metre travelled (m^2 / m): slip and tyre wear. The
    /// default, 1e-4, is a 1 cm standard deviation over 1 m.
    pub wheel_variance_per_m: f64,
    /// Variance added to the gyro heading per radian turned (rad^2 / rad), its scale error, and
    /// per second (rad^2 / s), its drift.
    pub gyro_variance_per_rad: f64,
    pub gyro_variance_per_s: f64,
    /// The pose (x, y, yaw) in the odom frame at the first frame: zero, as kobuki_node starts,
    /// or where a run that reconnected the base left off.
    pub start: (f64, f64, f64),
}

impl OdometryConfig {
    /// The Kobuki's figures: wheel base 0.230 m, 11724.41658 ticks per metre.
    pub fn kobuki() -> Self {
        OdometryConfig {
            wheel_base_m: 0.230,
            ticks_per_metre: 11724.41658,
            heading: HeadingSource::Gyro,
            wheel_variance_per_m: 1e-4,
            // 0.5% scale error; drift of about 1 degree per minute.
            gyro_variance_per_rad: 0.005f64.powi(2),
            gyro_variance_per_s: (1f64.to_radians() / 60.0).powi(2),
            start: (0.0, 0.0, 0.0),
        }
    }

    /// The rig's base, with its heading source.
    pub fn from_base(base: &BaseSpec) -> Self {
        OdometryConfig {
            wheel_base_m: base.wheel_base_m,
            ticks_per_metre: base.ticks_per_metre,
            heading: base.heading.unwrap_or_default(),
            ..Self::kobuki()
        }
    }
}

/// The tick difference `current - last` of a 16-bit counter that wraps:
/// `(s16)((cur - last) & 0xFFFF)` as kobuki_driver computes it.
pub fn tick_delta(current: u16, last: u16) -> i16 {
    current.wrapping_sub(last) as i16
}

/// The odometry after one feedback frame, in the odom frame (its origin is where the base was
/// at the first frame, heading zero).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct OdomEstimate {
    /// Firmware time since the first frame, seconds (the 16-bit millisecond clock unwrapped).
    pub firmware_time_s: f64,
    pub x_m: f64,
    pub y_m: f64,
    pub yaw_rad: f64,
    /// Forward and yaw velocities over the last frame interval.
    pub v_m_s: f64,
    pub w_rad_s: f64,
    /// Covariance of (x, y, yaw), row-major.
    pub pose_covariance: [f64; 9],
    /// Covariance of (v, w), row-major.
    pub twist_covariance: [f64; 4],
    /// Path length of the base's centre so far (spins in place add nothing), metres.
    pub distance_m: f64,
}

/// What stands in a ROS covariance for a degree of freedom the base does not measure (z, roll,
/// pitch): kobuki_node's `DBL_MAX`.
pub const UNMEASURED_VARIANCE: f64 = f64::MAX;

impl OdomEstimate {
    /// The 6x6 row-major ROS pose covariance (x, y, z, roll, pitch, yaw).
    pub fn ros_pose_covariance(&self) -> [f64; 36] {
        ros6(&self.pose_covariance, 3, [0, 1, 5])
    }

    /// The 6x6 row-major ROS twist covariance (vx, vy, vz, wx, wy, wz); the base cannot slide
    /// sideways, so vy is known to be zero.
    pub fn ros_twist_covariance(&self) -> [f64; 36] {
        let mut c = ros6(&self.twist_covariance, 2, [0, 5, 5]);
        c[7] = 0.0;
        c
    }
}

/// Spreads an n x n covariance over the 6x6 ROS layout at the given axes; the others are
/// unmeasured.
fn ros6(small: &[f64], n: usize, axes: [usize; 3]) -> [f64; 36] {
    let mut c = [0.0; 36];
    for i in 0..6 {
        c[i * 6 + i] = UNMEASURED_VARIANCE;
    }
    for i in 0..n {
        for j in 0..n {
            c[axes[i] * 6 + axes[j]] = small[i * n + j];
        }
    }
    c
}

/// The odometry integrator. Feed it every basic-sensor frame (with the same frame's inertial
/// data, when it has some) in order.
#[derive(Debug, Clone)]
pub struct Odometry {
    config: OdometryConfig,
    last: Option<Last>,
    /// The gyro reading taken as heading zero.
    gyro_zero: Option<f64>,
    time_s: f64,
    x: f64,
    y: f64,
    yaw: f64,
    /// (x, y, yaw) covariance.
    cov: nalgebra::Matrix3<f64>,
    v: f64,
    w: f64,
    twist_cov: nalgebra::Matrix2<f64>,
    distance: f64,
    /// Frames whose clock did not move (repeated frames): not integrated twice.
    pub repeated_frames: u64,
    /// Frames dropped as forged by line noise (see [`Odometry::update`]).
    pub implausible_frames: u64,
    /// A frame held by [`Odometry::update`] until the next one confirms it.
    pending: Option<(BasicSensorData, Option<InertialData>)>,
}

/// The most a wheel may travel between two frames before the frame is held for confirmation:
/// 0.1 m, seven times what a Kobuki at its 0.7 m/s covers in its 20 ms frame period.
pub const MAX_FRAME_TRAVEL_M: f64 = 0.1;

#[derive(Debug, Clone, Copy)]
struct Last {
    timestamp_ms: u16,
    left: u16,
    right: u16,
}

fn wrap_pi(a: f64) -> f64 {
    let t = (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU);
    t - std::f64::consts::PI
}

impl Odometry {
    pub fn new(config: OdometryConfig) -> Self {
        Odometry {
            config,
            last: None,
            gyro_zero: None,
            time_s: 0.0,
            x: config.start.0,
            y: config.start.1,
            yaw: config.start.2,
            cov: nalgebra::Matrix3::zeros(),
            v: 0.0,
            w: 0.0,
            twist_cov: nalgebra::Matrix2::zeros(),
            distance: 0.0,
            repeated_frames: 0,
            implausible_frames: 0,
            pending: None,
        }
    }

    pub fn config(&self) -> &OdometryConfig {
        &self.config
    }

    /// Starts again from the origin at the next frame (a reconnected base: its counters and
    /// clock may have restarted).
    pub fn reset(&mut self) {
        *self = Odometry::new(self.config);
    }

    /// Forgets the previous frame but keeps the pose: the next frame's counters are taken as
    /// the new reference (after a gap in which the base may have restarted its counters). The
    /// gyro zero is taken again too, keeping the current heading.
    pub fn resume(&mut self) {
        self.last = None;
        self.gyro_zero = None;
        self.pending = None;
    }

    /// Integrates one frame.
    ///
    /// A frame whose wheels moved more than [`MAX_FRAME_TRAVEL_M`] since the last one is held
    /// until the next frame says which it is: a real jump (after frames lost on the line; the
    /// next frame is near it) is integrated, a frame forged by line noise that passed the 8-bit
    /// checksum (its counters random; the next frame is near the last one) is dropped and
    /// counted in `implausible_frames`. Its timestamp is random too, so no speed limit over its
    /// own dt could tell.
    pub fn update(
        &mut self,
        basic: &BasicSensorData,
        inertial: Option<&InertialData>,
    ) -> OdomEstimate {
        let Some(last) = self.last else {
            return self.integrate(basic, inertial);
        };
        let tpm = self.config.ticks_per_metre;
        let travel = |b: &BasicSensorData, left: u16, right: u16| {
            tick_delta(b.left_encoder, left)
                .unsigned_abs()
                .max(tick_delta(b.right_encoder, right).unsigned_abs()) as f64
                / tpm
        };
        let far_from_last = travel(basic, last.left, last.right) > MAX_FRAME_TRAVEL_M;
        match self.pending.take() {
            Some((held, held_inertial)) => {
                let near_held =
                    travel(basic, held.left_encoder, held.right_encoder) <= MAX_FRAME_TRAVEL_M;
                if !far_from_last {
                    // The held frame was the odd one out.
                    self.implausible_frames += 1;
                } else if near_held {
                    self.integrate(&held, held_inertial.as_ref());
                } else {
                    // Far from both: hold this one instead.
                    self.implausible_frames += 1;
                    self.pending = Some((*basic, inertial.copied()));
                    return self.estimate();
                }
            }
            None if far_from_last => {
                self.pending = Some((*basic, inertial.copied()));
                return self.estimate();
            }
            None => {}
        }
        self.integrate(basic, inertial)
    }

    /// Integrates one frame that has passed [`Self::update`]'s check.
    fn integrate(
        &mut self,
        basic: &BasicSensorData,
        inertial: Option<&InertialData>,
    ) -> OdomEstimate {
        let gyro_heading = inertial.map(|i| {
            let angle = i.angle_rad();
            let zero = *self.gyro_zero.get_or_insert(angle - self.yaw);
            wrap_pi(angle - zero)
        });
        let Some(last) = self.last else {
            self.last = Some(Last {
                timestamp_ms: basic.timestamp_ms,
                left: basic.left_encoder,
                right: basic.right_encoder,
            });
            return self.estimate();
        };
        let dt_ms = basic.timestamp_ms.wrapping_sub(last.timestamp_ms);
        let dl_ticks = tick_delta(basic.left_encoder, last.left);
        let dr_ticks = tick_delta(basic.right_encoder, last.right);
        if dt_ms == 0 && dl_ticks == 0 && dr_ticks == 0 {
            self.repeated_frames += 1;
            return self.estimate();
        }
        self.last = Some(Last {
            timestamp_ms: basic.timestamp_ms,
            left: basic.left_encoder,
            right: basic.right_encoder,
        });
        let c = self.config;
        let dl = dl_ticks as f64 / c.ticks_per_metre;
        let dr = dr_ticks as f64 / c.ticks_per_metre;
        let ds = 0.5 * (dl + dr);
        let use_gyro = c.heading == HeadingSource::Gyro && gyro_heading.is_some();
        let dyaw = match gyro_heading {
            Some(h) if use_gyro => wrap_pi(h - self.yaw),
            _ => (dr - dl) / c.wheel_base_m,
        };
        let mid = self.yaw + 0.5 * dyaw;
        let (s, co) = mid.sin_cos();
        // Covariance: P' = F P F^T + G Q G^T, with F the Jacobian in the state and G in the
        // wheel travels (each with variance proportional to its distance).
        let f = nalgebra::Matrix3::new(1.0, 0.0, -ds * s, 0.0, 1.0, ds * co, 0.0, 0.0, 1.0);
        let heading_row = if use_gyro {
            [0.0, 0.0]
        } else {
            [-1.0 / c.wheel_base_m, 1.0 / c.wheel_base_m]
        };
        let g = nalgebra::Matrix3x2::new(
            0.5 * co,
            0.5 * co,
            0.5 * s,
            0.5 * s,
            heading_row[0],
            heading_row[1],
        );
        let q = nalgebra::Matrix2::new(
            c.wheel_variance_per_m * dl.abs(),
            0.0,
            0.0,
            c.wheel_variance_per_m * dr.abs(),
        );
        let dt = dt_ms as f64 / 1000.0;
        self.cov = f * self.cov * f.transpose() + g * q * g.transpose();
        if use_gyro {
            self.cov[(2, 2)] += c.gyro_variance_per_rad * dyaw.abs() + c.gyro_variance_per_s * dt;
        }
        self.x += ds * co;
        self.y += ds * s;
        self.yaw = wrap_pi(self.yaw + dyaw);
        self.distance += ds.abs();
        self.time_s += dt;
        if dt > 0.0 {
            self.v = ds / dt;
            self.w = match inertial {
                Some(i) if use_gyro => i.angle_rate_rad_s(),
                _ => dyaw / dt,
            };
            // Velocity variance from the same wheel model over this interval.
            let jv = nalgebra::Matrix2::new(
                0.5 / dt,
                0.5 / dt,
                -1.0 / (c.wheel_base_m * dt),
                1.0 / (c.wheel_base_m * dt),
            );
            self.twist_cov = jv * q * jv.transpose();
            if use_gyro {
                self.twist_cov[(1, 0)] = 0.0;
                self.twist_cov[(0, 1)] = 0.0;
                self.twist_cov[(1, 1)] = c.gyro_variance_per_s.max(1e-8);
            }
        }
        self.estimate()
    }

    /// The current estimate.
    pub fn estimate(&self) -> OdomEstimate {
        let mut pose_covariance = [0.0; 9];
        let mut twist_covariance = [0.0; 4];
        for i in 0..3 {
            for j in 0..3 {
                pose_covariance[i * 3 + j] = self.cov[(i, j)];
            }
        }
        for i in 0..2 {
            for j in 0..2 {
                twist_covariance[i * 2 + j] = self.twist_cov[(i, j)];
            }
        }
        OdomEstimate {
            firmware_time_s: self.time_s,
            x_m: self.x,
            y_m: self.y,
            yaw_rad: self.yaw,
            v_m_s: self.v,
            w_rad_s: self.w,
            pose_covariance,
            twist_covariance,
            distance_m: self.distance,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(ts: u16, left: u16, right: u16) -> BasicSensorData {
        BasicSensorData {
            timestamp_ms: ts,
            left_encoder: left,
            right_encoder: right,
            ..Default::default()
        }
    }

    /// A frame forged by line noise (random counters) is dropped; a real jump after lost
    /// frames (confirmed by the next frame) is integrated.
    #[test]
    fn a_forged_frame_is_dropped_and_a_real_jump_is_kept() {
        let config = OdometryConfig::kobuki();
        let tpm = config.ticks_per_metre;
        let frame = |t: u16, l: f64, r: f64| BasicSensorData {
            timestamp_ms: t,
            left_encoder: ((l * tpm).round() as i64).rem_euclid(65536) as u16,
            right_encoder: ((r * tpm).round() as i64).rem_euclid(65536) as u16,
            ..BasicSensorData::default()
        };
        let mut o = Odometry::new(OdometryConfig {
            heading: HeadingSource::Encoders,
            ..config
        });
        o.update(&frame(0, 0.0, 0.0), None);
        o.update(&frame(20, 0.01, 0.01), None);
        // Forged: 2 m of travel and a random clock; the next frame is 1 cm on from the last.
        o.update(&frame(41_000, 2.0, -1.5), None);
        let e = o.update(&frame(40, 0.02, 0.02), None);
        assert_eq!(o.implausible_frames, 1);
        assert!((e.x_m - 0.02).abs() < 1e-3, "{e:?}");
        // A real jump: 0.5 m while frames were lost, then 1 cm on from there.
        o.update(&frame(1040, 0.52, 0.52), None);
        let e = o.update(&frame(1060, 0.53, 0.53), None);
        assert_eq!(o.implausible_frames, 1);
        assert!((e.x_m - 0.53).abs() < 1e-3, "{e:?}");
    }

    #[test]
    fn tick_deltas_are_wrap_safe() {
        assert_eq!(tick_delta(5, 65530), 11);
        assert_eq!(tick_delta(65530, 5), -11);
        assert_eq!(tick_delta(1000, 1000), 0);
        assert_eq!(tick_delta(300, 100), 200);
    }

    /// The reference's kinematics by hand: ds = (dL + dR) / 2, dtheta = (dR - dL) / b, each
    /// step taken at the heading halfway through it.
    #[test]
    fn encoder_odometry_matches_a_hand_integrated_path() {
        let mut config = OdometryConfig::kobuki();
        config.heading = HeadingSource::Encoders;
        let tpm = config.ticks_per_metre;
        let b = config.wheel_base_m;
        let mut odo = Odometry::new(config);
        // Counters start near the wrap so that both wrap during the path.
        let (mut l, mut r, mut ts) = (65000u16, 64000u16, 65500u16);
        odo.update(&frame(ts, l, r), None);
        let (mut x, mut y, mut th, mut dist) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        // Straight, arc left, spin, arc right backwards: ticks per 20 ms frame.
        let legs: [(i16, i16, usize); 4] =
            [(60, 60, 100), (40, 70, 150), (-30, 30, 80), (-50, -35, 120)];
        for (dl, dr, frames) in legs {
            for _ in 0..frames {
                l = l.wrapping_add(dl as u16);
                r = r.wrapping_add(dr as u16);
                ts = ts.wrapping_add(20);
                let e = odo.update(&frame(ts, l, r), None);
                let (sl, sr) = (dl as f64 / tpm, dr as f64 / tpm);
                let ds = (sl + sr) / 2.0;
                let dth = (sr - sl) / b;
                x += ds * (th + dth / 2.0).cos();
                y += ds * (th + dth / 2.0).sin();
                th += dth;
                dist += ds.abs();
                assert!((e.x_m - x).abs() < 1e-9 && (e.y_m - y).abs() < 1e-9);
                assert!((e.yaw_rad - wrap_pi(th)).abs() < 1e-9);
                assert!((e.v_m_s - ds / 0.02).abs() < 1e-9);
                assert!((e.w_rad_s - dth / 0.02).abs() < 1e-9);
            }
        }
        let e = odo.estimate();
        assert!((e.distance_m - dist).abs() < 1e-9);
        assert!((e.firmware_time_s - 450.0 * 0.02).abs() < 1e-9);
        // The covariance grew and stays symmetric and positive.
        let p = nalgebra::Matrix3::from_row_slice(&e.pose_covariance);
        assert!((p - p.transpose()).norm() < 1e-15);
        assert!(p.symmetric_eigenvalues().iter().all(|&v| v >= -1e-15));
        assert!(p[(0, 0)] > 0.0 && p[(2, 2)] > 0.0);
    }

    #[test]
    fn the_gyro_heading_replaces_the_wheels_and_is_zeroed_at_the_first_reading() {
        let mut odo = Odometry::new(OdometryConfig::kobuki());
        let tpm = odo.config().ticks_per_metre;
        let gyro = |cdeg: i16| InertialData {
            angle_cdeg: cdeg,
            angle_rate_cdeg_s: 0,
        };
        // The gyro starts at 170 degrees: heading zero. The wheels say straight, the gyro
        // turns through +180 to -170 (wrapping): 20 degrees in all.
        odo.update(&frame(0, 0, 0), Some(&gyro(17000)));
        let mut heading = 17000i32;
        let step = (0.01 * tpm).round() as u16;
        let (mut l, mut r) = (0u16, 0u16);
        for k in 1..=20u16 {
            heading += 100;
            let wrapped = ((heading + 18000).rem_euclid(36000) - 18000) as i16;
            l = l.wrapping_add(step);
            r = r.wrapping_add(step);
            let e = odo.update(&frame(k * 20, l, r), Some(&gyro(wrapped)));
            assert!(
                (e.yaw_rad - (k as f64).to_radians()).abs() < 1e-9,
                "{k}: {}",
                e.yaw_rad
            );
        }
        let e = odo.estimate();
        // Each 1 cm step at the midpoint heading of its turn: a 20 cm chord of a 20 degree arc.
        let (mut x, mut y) = (0.0, 0.0);
        let d = step as f64 / tpm;
        for k in 0..20 {
            let mid = (k as f64 + 0.5).to_radians();
            x += d * mid.cos();
            y += d * mid.sin();
        }
        assert!((e.x_m - x).abs() < 1e-9 && (e.y_m - y).abs() < 1e-9);
    }

    #[test]
    fn repeated_frames_are_not_integrated_twice_and_time_wraps() {
        let mut config = OdometryConfig::kobuki();
        config.heading = HeadingSource::Encoders;
        let mut odo = Odometry::new(config);
        odo.update(&frame(65530, 10, 10), None);
        let a = odo.update(&frame(14, 1010, 1010), None);
        let b = odo.update(&frame(14, 1010, 1010), None);
        assert_eq!(a, b);
        assert_eq!(odo.repeated_frames, 1);
        assert!((a.firmware_time_s - 0.020).abs() < 1e-12);
        assert!((a.x_m - 1000.0 / config.ticks_per_metre).abs() < 1e-12);
    }

    #[test]
    fn ros_covariances_have_the_measured_axes_in_place() {
        let mut odo = Odometry::new(OdometryConfig::kobuki());
        odo.update(&frame(0, 0, 0), None);
        let e = odo.update(&frame(20, 200, 260), None);
        let c = e.ros_pose_covariance();
        assert_eq!(c[0], e.pose_covariance[0]);
        assert_eq!(c[5], e.pose_covariance[2]);
        assert_eq!(c[35], e.pose_covariance[8]);
        assert_eq!(c[14], UNMEASURED_VARIANCE);
        let t = e.ros_twist_covariance();
        assert_eq!(t[0], e.twist_covariance[0]);
        assert_eq!(t[35], e.twist_covariance[3]);
        assert_eq!(t[7], 0.0);
    }
}
