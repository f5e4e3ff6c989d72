//! 2D LiDAR scans in the ROS `LaserScan` form, and the figures of the RPLiDAR models.
//!
//! Angles grow counter-clockwise from the LiDAR's +x (ROS convention, see [`crate::geometry`]);
//! the RPLiDAR's native clockwise degrees are converted at the driver boundary, never here.
//!
//! Not for: talking to devices (`devices`, a later issue) or detecting targets ([`crate::vboard`]).

use nalgebra::Point2;
use serde::{Deserialize, Serialize};

/// RPLiDAR models the stack knows the figures of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum LidarModel {
    #[default]
    A1,
    A2,
    A3,
    S1,
}

/// Range noise model: standard deviation `sigma = constant_m + per_metre * range_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeNoise {
    pub constant_m: f64,
    pub per_metre: f64,
}

impl RangeNoise {
    pub fn sigma_m(&self, range_m: f64) -> f64 {
        self.constant_m + self.per_metre * range_m
    }
}

/// Figures of one model, used by the simulator and by detection thresholds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelSpec {
    /// Rotation rate in Hz.
    pub scan_rate_hz: f64,
    /// Angle between consecutive samples in degrees.
    pub angular_step_deg: f64,
    pub range_min_m: f64,
    pub range_max_m: f64,
    /// Typical range noise (what a real unit shows about a flat wall).
    pub typical_noise: RangeNoise,
    /// The datasheet's bound, for worst-case runs.
    pub datasheet_noise: RangeNoise,
    /// Standard deviation of the beam angle about the reported angle, in degrees.
    pub angle_jitter_deg: f64,
    /// Relative standard deviation of the motor speed from scan to scan.
    pub motor_jitter: f64,
    /// Probability that a sample on a good surface returns nothing.
    pub dropout: f64,
}

impl LidarModel {
    /// The model's figures. A1: measured on real captures (design.md section 8: 3 mm about a
    /// flat wall at 0.5-1 m, 5-6 mm at 1.5-2.5 m, 8-9 mm at 3-4.5 m), 2000 samples/s at 5.5 Hz.
    /// A2/A3/S1: Slamtec datasheets (standard or boost mode), typical noise scaled from A1.
    pub fn spec(self) -> ModelSpec {
        match self {
            LidarModel::A1 => ModelSpec {
                scan_rate_hz: 5.5,
                angular_step_deg: 360.0 * 5.5 / 2000.0,
                range_min_m: 0.15,
                range_max_m: 12.0,
                typical_noise: RangeNoise {
                    constant_m: 0.0015,
                    per_metre: 0.0017,
                },
                datasheet_noise: RangeNoise {
                    constant_m: 0.0,
                    per_metre: 0.01,
                },
                angle_jitter_deg: 0.05,
                motor_jitter: 0.02,
                dropout: 0.02,
            },
            LidarModel::A2 => ModelSpec {
                scan_rate_hz: 10.0,
                angular_step_deg: 360.0 * 10.0 / 8000.0,
                range_min_m: 0.2,
                range_max_m: 16.0,
                typical_noise: RangeNoise {
                    constant_m: 0.001,
                    per_metre: 0.0012,
                },
                datasheet_noise: RangeNoise {
                    constant_m: 0.0,
                    per_metre: 0.01,
                },
                angle_jitter_deg: 0.03,
                motor_jitter: 0.01,
                dropout: 0.01,
            },
            LidarModel::A3 => ModelSpec {
                scan_rate_hz: 10.0,
                angular_step_deg: 360.0 * 10.0 / 16000.0,
                range_min_m: 0.2,
                range_max_m: 25.0,
                typical_noise: RangeNoise {
                    constant_m: 0.001,
                    per_metre: 0.001,
                },
                datasheet_noise: RangeNoise {
                    constant_m: 0.0,
                    per_metre: 0.01,
                },
                angle_jitter_deg: 0.02,
                motor_jitter: 0.01,
                dropout: 0.01,
            },
            LidarModel::S1 => ModelSpec {
                scan_rate_hz: 10.0,
                angular_step_deg: 360.0 * 10.0 / 9200.0,
                range_min_m: 0.1,
                range_max_m: 40.0,
                // Time of flight: noise about constant with range.
                typical_noise: RangeNoise {
                    constant_m: 0.01,
                    per_metre: 0.0,
                },
                datasheet_noise: RangeNoise {
                    constant_m: 0.03,
                    per_metre: 0.0,
                },
                angle_jitter_deg: 0.02,
                motor_jitter: 0.01,
                dropout: 0.01,
            },
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            LidarModel::A1 => "a1",
            LidarModel::A2 => "a2",
            LidarModel::A3 => "a3",
            LidarModel::S1 => "s1",
        }
    }
}

/// One revolution of a 2D LiDAR, in the fields and meaning of ROS `sensor_msgs/LaserScan`.
/// A range outside `[range_min, range_max]` (the simulator writes 0) means no return.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LaserScan {
    /// Time of the first ray, seconds.
    pub stamp: f64,
    /// Angle of the first ray, radians, counter-clockwise from +x.
    pub angle_min: f64,
    /// Angle between consecutive rays, radians (positive: counter-clockwise).
    pub angle_increment: f64,
    /// Time between consecutive rays, seconds.
    pub time_increment: f64,
    pub range_min: f64,
    pub range_max: f64,
    /// Ranges in metres. In JSON, `null` is a ray with no return (read as +inf): JSON has no
    /// inf or NaN, so serde_json writes them as `null`, as `lidar scan --json` does.
    #[serde(deserialize_with = "floats_or_null")]
    pub ranges: Vec<f32>,
    /// Return strength (RPLiDAR quality), same length as `ranges` (`null` read as 0).
    #[serde(deserialize_with = "floats_or_null_zero")]
    pub intensities: Vec<f32>,
}

/// `ranges`: numbers, `null` for no return (+inf, outside every `[range_min, range_max]`).
fn floats_or_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
    let v: Vec<Option<f32>> = serde::Deserialize::deserialize(d)?;
    Ok(v.into_iter().map(|x| x.unwrap_or(f32::INFINITY)).collect())
}

/// `intensities`: numbers, `null` (no return) read as 0.
fn floats_or_null_zero<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
    let v: Vec<Option<f32>> = serde::Deserialize::deserialize(d)?;
    Ok(v.into_iter().map(|x| x.unwrap_or(0.0)).collect())
}

/// One valid return of a scan, in the LiDAR frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanPoint {
    /// Index of the ray in the scan.
    pub index: usize,
    pub angle_rad: f64,
    pub range_m: f64,
    /// Position in the scan plane (LiDAR frame, metres).
    pub position: Point2<f64>,
}

impl LaserScan {
    /// Angle of ray `i`, radians.
    pub fn angle(&self, i: usize) -> f64 {
        self.angle_min + self.angle_increment * i as f64
    }

    /// Whether ray `i` holds a return.
    pub fn is_valid(&self, i: usize) -> bool {
        let r = self.ranges[i] as f64;
        r.is_finite() && r >= self.range_min && r <= self.range_max
    }

    /// The valid returns as points in the scan plane, in ray order.
    pub fn points(&self) -> Vec<ScanPoint> {
        (0..self.ranges.len())
            .filter(|&i| self.is_valid(i))
            .map(|i| {
                let (a, r) = (self.angle(i), self.ranges[i] as f64);
                ScanPoint {
                    index: i,
                    angle_rad: a,
                    range_m: r,
                    position: Point2::new(r * a.cos(), r * a.sin()),
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a1_steps_about_one_degree_at_5_5_hz() {
        let s = LidarModel::A1.spec();
        assert!((s.angular_step_deg - 0.99).abs() < 0.01);
        assert!((s.typical_noise.sigma_m(2.0) - 0.0049).abs() < 1e-4);
        assert!((s.datasheet_noise.sigma_m(2.0) - 0.02).abs() < 1e-12);
    }

    #[test]
    fn points_follow_the_ros_convention() {
        let scan = LaserScan {
            stamp: 0.0,
            angle_min: 0.0,
            angle_increment: std::f64::consts::FRAC_PI_2,
            time_increment: 1e-3,
            range_min: 0.15,
            range_max: 12.0,
            ranges: vec![1.0, 2.0, 0.0, 20.0],
            intensities: vec![15.0; 4],
        };
        let pts = scan.points();
        assert_eq!(pts.len(), 2, "no-return rays are dropped");
        assert!((pts[0].position - Point2::new(1.0, 0.0)).norm() < 1e-12);
        // Counter-clockwise: a quarter turn is to the left (+y).
        assert!((pts[1].position - Point2::new(0.0, 2.0)).norm() < 1e-12);
    }
}
