//! One simulated world that live emulators share: the robot's true path as the base emulator
//! drives it, read by the LiDAR emulators and the camera as they measure.
//!
//! Time is seconds since the track's epoch (an [`Instant`]), the clock every emulator of one
//! world keeps.

use std::collections::VecDeque;
use std::sync::{Arc, RwLock};
use std::time::Instant;

use nalgebra::{Translation3, UnitQuaternion, Vector3};

use crate::geometry::Pose3;

/// How much of the path is kept: enough for a revolution or an image in flight.
const KEEP_S: f64 = 5.0;

/// A planar pose at a time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackPoint {
    pub t_s: f64,
    pub x_m: f64,
    pub y_m: f64,
    pub yaw_rad: f64,
    /// Velocities, for the few milliseconds a reader may be ahead of the writer.
    pub v_m_s: f64,
    pub w_rad_s: f64,
}

/// The robot's true path, written by one emulator and read by the others.
#[derive(Debug, Clone)]
pub struct RobotTrack {
    epoch: Instant,
    points: Arc<RwLock<VecDeque<TrackPoint>>>,
}

impl RobotTrack {
    /// A track whose robot stands at `start` (x, y, yaw) from now.
    pub fn new(start: (f64, f64, f64)) -> Self {
        let mut points = VecDeque::new();
        points.push_back(TrackPoint {
            t_s: 0.0,
            x_m: start.0,
            y_m: start.1,
            yaw_rad: start.2,
            v_m_s: 0.0,
            w_rad_s: 0.0,
        });
        RobotTrack {
            epoch: Instant::now(),
            points: Arc::new(RwLock::new(points)),
        }
    }

    /// Seconds since the epoch.
    pub fn now_s(&self) -> f64 {
        self.epoch.elapsed().as_secs_f64()
    }

    pub fn epoch(&self) -> Instant {
        self.epoch
    }

    /// Appends the pose at `p.t_s` (times must grow).
    pub fn push(&self, p: TrackPoint) {
        if let Ok(mut points) = self.points.write() {
            if points.back().is_some_and(|b| b.t_s >= p.t_s) {
                return;
            }
            points.push_back(p);
            while points.len() > 2 && points[1].t_s < p.t_s - KEEP_S {
                points.pop_front();
            }
        }
    }

    /// The latest pose.
    pub fn latest(&self) -> TrackPoint {
        self.points
            .read()
            .ok()
            .and_then(|p| p.back().copied())
            .expect("a track holds its start")
    }

    /// `(x, y, yaw)` at `t`: interpolated between the poses kept, carried on with the latest
    /// velocities beyond the last (a reader a few milliseconds ahead of the writer), the
    /// oldest kept before the first.
    pub fn at(&self, t: f64) -> (f64, f64, f64) {
        let Ok(points) = self.points.read() else {
            return (0.0, 0.0, 0.0);
        };
        let last = *points.back().expect("a track holds its start");
        if t >= last.t_s {
            let dt = t - last.t_s;
            let mid = last.yaw_rad + 0.5 * last.w_rad_s * dt;
            return (
                last.x_m + last.v_m_s * dt * mid.cos(),
                last.y_m + last.v_m_s * dt * mid.sin(),
                last.yaw_rad + last.w_rad_s * dt,
            );
        }
        let i = points.partition_point(|p| p.t_s <= t);
        if i == 0 {
            let p = points[0];
            return (p.x_m, p.y_m, p.yaw_rad);
        }
        let (a, b) = (points[i - 1], points[i]);
        let w = (t - a.t_s) / (b.t_s - a.t_s);
        let dyaw = (b.yaw_rad - a.yaw_rad + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        (
            a.x_m + w * (b.x_m - a.x_m),
            a.y_m + w * (b.y_m - a.y_m),
            a.yaw_rad + w * dyaw,
        )
    }

    pub fn world_from_base(&self, t: f64) -> Pose3 {
        let (x, y, yaw) = self.at(t);
        Pose3::from_parts(
            Translation3::new(x, y, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_track_interpolates_and_carries_on_beyond_the_last_pose() {
        let track = RobotTrack::new((1.0, 2.0, 0.0));
        for k in 1..=10 {
            let t = k as f64 * 0.01;
            track.push(TrackPoint {
                t_s: t,
                x_m: 1.0 + 0.5 * t,
                y_m: 2.0,
                yaw_rad: 0.0,
                v_m_s: 0.5,
                w_rad_s: 0.0,
            });
        }
        let (x, y, _) = track.at(0.055);
        assert!((x - 1.0275).abs() < 1e-12 && (y - 2.0).abs() < 1e-12);
        let (x, _, _) = track.at(0.12);
        assert!((x - 1.06).abs() < 1e-12);
        // Out of order: ignored.
        track.push(TrackPoint {
            t_s: 0.05,
            x_m: 9.0,
            y_m: 9.0,
            yaw_rad: 0.0,
            v_m_s: 0.0,
            w_rad_s: 0.0,
        });
        assert!((track.latest().x_m - 1.05).abs() < 1e-12);
    }
}
