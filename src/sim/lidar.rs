//! RPLiDAR scan simulation: a spinning single beam with the model's angular step and rate,
//! motor-speed jitter from scan to scan, a random start phase, beam-angle jitter, range noise
//! growing with distance, dropouts, and no return from grazing or dark surfaces.

use nalgebra::{Point3, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};

use crate::geometry::Pose3;
use crate::lidar2d::{LaserScan, ModelSpec, RangeNoise};
use crate::sim::Scene;

/// Incidence beyond which nothing comes back (angle from the surface normal).
const MAX_INCIDENCE_DEG: f64 = 80.0;

/// Simulates one revolution starting at `stamp_s`, for a LiDAR at `world_from_lidar`. Rays
/// come in counter-clockwise order with a positive `time_increment` (static scenes, where the
/// spin direction does not matter).
pub fn simulate_scan(
    scene: &Scene,
    spec: &ModelSpec,
    noise: &RangeNoise,
    world_from_lidar: &Pose3,
    stamp_s: f64,
    rng: &mut impl Rng,
) -> LaserScan {
    simulate_revolution(
        scene,
        spec,
        noise,
        &|_| *world_from_lidar,
        stamp_s,
        Spin::CounterClockwise,
        rng,
    )
}

/// Which way the beam turns: real RPLiDARs turn clockwise (seen from above).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Spin {
    CounterClockwise,
    Clockwise,
}

/// Simulates one revolution whose first measured ray is at `start_s`, each ray cast from the
/// pose `world_from_lidar_at(t)` at its own time (a moving robot). With [`Spin::Clockwise`] the
/// scan follows the driver's convention ([`crate::rplidar::scan`]): `ranges[0]` is the last ray
/// measured, `stamp` its time, and `time_increment` negative.
pub fn simulate_revolution(
    scene: &Scene,
    spec: &ModelSpec,
    noise: &RangeNoise,
    world_from_lidar_at: &dyn Fn(f64) -> Pose3,
    start_s: f64,
    spin: Spin,
    rng: &mut impl Rng,
) -> LaserScan {
    let plan = RevolutionPlan::new(spec, rng);
    let (count, dt) = (plan.count, plan.dt);
    let mut ranges = vec![0.0f32; count];
    let mut intensities = vec![0.0f32; count];
    for k in 0..count {
        // k counts rays in the order they are measured.
        let i = match spin {
            Spin::CounterClockwise => k,
            Spin::Clockwise => count - 1 - k,
        };
        let world_from_lidar = world_from_lidar_at(start_s + k as f64 * dt);
        (ranges[i], intensities[i]) =
            measure_ray(scene, spec, noise, &world_from_lidar, plan.angle(i), rng);
    }
    let (stamp, time_increment) = match spin {
        Spin::CounterClockwise => (start_s, dt),
        Spin::Clockwise => (start_s + (count - 1) as f64 * dt, -dt),
    };
    LaserScan {
        stamp,
        angle_min: plan.angle_min,
        angle_increment: plan.increment,
        time_increment,
        range_min: spec.range_min_m,
        range_max: spec.range_max_m,
        ranges,
        intensities,
    }
}

/// The rays of one revolution: how many, their spacing in angle and time, and where the first
/// falls (motor-speed jitter from revolution to revolution, a free-running phase).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RevolutionPlan {
    pub count: usize,
    /// Angle between rays (radians) and time between them (seconds).
    pub increment: f64,
    pub dt: f64,
    /// The reported angle of ray 0 (ROS convention), within one step of -pi.
    pub angle_min: f64,
}

impl RevolutionPlan {
    pub fn new(spec: &ModelSpec, rng: &mut impl Rng) -> Self {
        let std_normal = Normal::new(0.0, 1.0).expect("unit normal");
        let rate = spec.scan_rate_hz * (1.0 + spec.motor_jitter * std_normal.sample(rng));
        let samples_per_s = 360.0 * spec.scan_rate_hz / spec.angular_step_deg;
        let count = (samples_per_s / rate).round().max(8.0) as usize;
        let increment = std::f64::consts::TAU / count as f64;
        let dt = 1.0 / (rate * count as f64);
        // The first ray falls anywhere within one step of -pi, as a free-running motor gives.
        let angle_min = -std::f64::consts::PI + rng.random::<f64>() * increment;
        RevolutionPlan {
            count,
            increment,
            dt,
            angle_min,
        }
    }

    /// The reported angle of ray `i` (ROS order).
    pub fn angle(&self, i: usize) -> f64 {
        self.angle_min + self.increment * i as f64
    }
}

/// One ray at reported angle `reported` (radians, in the LiDAR's frame) from `world_from_lidar`:
/// its range (0 for no return) and intensity, with beam-angle jitter, range noise, dropouts and
/// no return from grazing or dark surfaces.
pub fn measure_ray(
    scene: &Scene,
    spec: &ModelSpec,
    noise: &RangeNoise,
    world_from_lidar: &Pose3,
    reported: f64,
    rng: &mut impl Rng,
) -> (f32, f32) {
    let std_normal = Normal::new(0.0, 1.0).expect("unit normal");
    let cos_max = MAX_INCIDENCE_DEG.to_radians().cos();
    let origin: Point3<f64> = world_from_lidar.translation.vector.into();
    let beam = reported + spec.angle_jitter_deg.to_radians() * std_normal.sample(rng);
    let dir = world_from_lidar.rotation * Vector3::new(beam.cos(), beam.sin(), 0.0);
    if let Some(hit) = scene.cast(&origin, &dir) {
        let reflectivity = scene.materials[hit.material].reflectivity;
        let cos_incidence = hit.normal.dot(&dir).abs();
        let dropout = spec.dropout + 0.3 * (1.0 - reflectivity).max(0.0);
        let r = hit.distance + noise.sigma_m(hit.distance) * std_normal.sample(rng);
        if cos_incidence > cos_max
            && rng.random::<f64>() >= dropout
            && r >= spec.range_min_m
            && r <= spec.range_max_m
        {
            let intensity = (47.0 * reflectivity * cos_incidence.sqrt())
                .round()
                .clamp(1.0, 63.0) as f32;
            return (r as f32, intensity);
        }
    }
    (0.0, 0.0)
}
