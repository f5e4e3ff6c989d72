//! A simulated drive: the robot travels past known objects in a room, and every sensor of the
//! rig records as it would on the real robot. Written as an MCAP log with the same topics as
//! `lidarcam record`, plus odometry and the ground truth.
//!
//! Topics:
//! - `/<lidar>/scan` or the LiDAR's `topic` (`sensor_msgs/msg/LaserScan`): clockwise
//!   revolutions, each ray cast from the pose at its own time (the driver's convention:
//!   `ranges[0]` measured last);
//! - `/<camera>/image_raw/compressed` or the compressed one of the camera's `topic`
//!   (`sensor_msgs/msg/CompressedImage`: JPEG at quality 85 from the realistic camera, the
//!   default; PNG from the linear one);
//! - `/odom` or the base's `odom_topic` (`nav_msgs/msg/Odometry`, 50 Hz): wheel odometry with
//!   scale and heading drift;
//! - `/tf` (odom to base_link, from the odometry) and `/tf_static` (the rig);
//! - `/sim/ground_truth/odom` (`nav_msgs/msg/Odometry`): the true pose;
//! - `/sim/truth` (JSON, once): the objects with their true sizes and poses, the seed.

use std::path::Path;

use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::geometry::Pose3;
use crate::log::convert::{
    BASE_FRAME, nanos, odometry_msg, rig_static_transforms, scan_to_msg, transform_of,
};
use crate::log::mcap_log::{LogError, LogWriter};
use crate::log::msgs::{Header, TfMessage, Time, TransformStampedMsg};
use crate::rig::Rig;
use crate::sim::camera::{CameraProfile, RenderOptions, render};
use crate::sim::lidar::{Spin, simulate_revolution};
use crate::sim::{Material, Scene};

/// Kinds of objects placed along the path (the paper's kinds).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObjectKind {
    Cone,
    Box,
    Ball,
    Cabinet,
}

/// One object with its true pose and size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimObject {
    pub id: usize,
    pub kind: ObjectKind,
    /// Centre of the footprint on the floor, world frame (metres).
    pub position: [f64; 2],
    pub yaw_rad: f64,
    /// Footprint width (across the robot's view) and depth, and height, metres.
    pub width_m: f64,
    pub depth_m: f64,
    pub height_m: f64,
    pub rgb: [u8; 3],
}

/// How to drive.
#[derive(Debug, Clone)]
pub struct DriveConfig {
    pub seconds: f64,
    pub seed: u64,
    pub speed_mps: f64,
    pub camera_fps: f64,
    pub odom_hz: f64,
    /// Log time of the start (seconds since the Unix epoch); fixed so logs are reproducible.
    pub start_time_s: f64,
    /// Anti-aliasing of the camera (samples per pixel side).
    pub samples_per_side: usize,
    /// What the camera does after the lens, and how its frames are stored (realistic: JPEG
    /// at quality 85; linear: PNG). Default realistic.
    pub camera_profile: CameraProfile,
}

impl DriveConfig {
    pub fn new(seconds: f64, seed: u64) -> Self {
        DriveConfig {
            seconds,
            seed,
            speed_mps: 0.25,
            camera_fps: 5.0,
            odom_hz: 50.0,
            start_time_s: 1_800_000_000.0,
            samples_per_side: 2,
            camera_profile: CameraProfile::Realistic,
        }
    }
}

/// What a drive produced.
#[derive(Debug, Clone, Serialize)]
pub struct DriveReport {
    pub seconds: f64,
    pub scans: Vec<(String, u64)>,
    pub images: u64,
    pub odometry: u64,
    pub objects: Vec<SimObject>,
    pub path_length_m: f64,
}

/// The true trajectory: forward at constant speed with a gentle weave (heading within about
/// 15 degrees of +x, the path within about 0.2 m of the x axis), sampled finely and
/// interpolated (the closed form of the position has no elementary integral).
pub struct Trajectory {
    step_s: f64,
    poses: Vec<(f64, f64, f64)>, // x, y, yaw
    speed: f64,
}

impl Trajectory {
    fn yaw_rate(t: f64) -> f64 {
        0.1 * (std::f64::consts::TAU * t / 16.0).cos()
    }

    pub fn new(seconds: f64, speed: f64, start: (f64, f64, f64)) -> Trajectory {
        let step_s = 1e-3;
        let n = (seconds / step_s).ceil() as usize + 2;
        let mut poses = Vec::with_capacity(n);
        let (mut x, mut y, mut yaw) = start;
        for i in 0..n {
            poses.push((x, y, yaw));
            let t = i as f64 * step_s;
            // Midpoint rule: heading at the middle of the step.
            let mid = yaw + 0.5 * step_s * Self::yaw_rate(t);
            x += speed * step_s * mid.cos();
            y += speed * step_s * mid.sin();
            yaw += step_s * Self::yaw_rate(t + 0.5 * step_s);
        }
        Trajectory {
            step_s,
            poses,
            speed,
        }
    }

    /// `(x, y, yaw)` at `t` seconds from the start.
    pub fn at(&self, t: f64) -> (f64, f64, f64) {
        let f = (t / self.step_s).clamp(0.0, (self.poses.len() - 2) as f64);
        let i = f.floor() as usize;
        let w = f - i as f64;
        let (a, b) = (self.poses[i], self.poses[i + 1]);
        (
            a.0 + w * (b.0 - a.0),
            a.1 + w * (b.1 - a.1),
            a.2 + w * (b.2 - a.2),
        )
    }

    pub fn world_from_base(&self, t: f64) -> Pose3 {
        let (x, y, yaw) = self.at(t);
        Pose3::from_parts(
            Translation3::new(x, y, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
        )
    }

    /// Linear and angular velocity at `t`.
    pub fn velocity(&self, t: f64) -> (f64, f64) {
        (self.speed, Self::yaw_rate(t))
    }
}

/// The rig as a perfect V-board calibration would leave it: every LiDAR's homography and 6-DoF
/// extrinsic to the first camera computed from the rig's own poses (which are the truth when
/// the rig drives the simulator). For tests that isolate the map from calibration errors.
pub fn exactly_calibrated_rig(rig: &Rig) -> Rig {
    let mut out = rig.clone();
    let Some(cam) = rig.cameras.first() else {
        return out;
    };
    let Some(model) = cam.model() else {
        return out;
    };
    let camera_from_base = cam.base_from_camera().inverse();
    for l in &mut out.lidars {
        let camera_from_lidar = camera_from_base * l.base_from_lidar();
        let r = camera_from_lidar.rotation.to_rotation_matrix();
        let t = camera_from_lidar.translation.vector;
        let m = nalgebra::Matrix3::from_columns(&[
            r.matrix().column(0).into_owned(),
            r.matrix().column(1).into_owned(),
            t,
        ]);
        let h = model.k_matrix() * m;
        let h = h / h[(2, 2)];
        l.calibration = Some(crate::rig::LidarCalibration {
            camera: cam.name.clone(),
            homography: crate::calib::homography::to_row_major(&h),
            homography_pixels: "ideal".into(),
            camera_from_lidar: Some(crate::geometry::PoseRecord::from(&camera_from_lidar)),
            poses_used: 0,
            heldout_rms_px: 0.0,
        });
    }
    out
}

/// Where the drive starts (world frame: x, y, yaw).
pub const DRIVE_START: (f64, f64, f64) = (-2.5, 0.0, 0.0);

/// The drive's world: a long room with objects on both sides of the path of `trajectory` over
/// `seconds`, the first 2.6 m ahead of the start (where the camera sees it), then one every
/// 1.0-1.3 m of path, each 0.8-1.4 m to the side, all before the last 0.8 m of the path so the
/// robot drives past every one; at least three.
pub fn drive_scene(seed: u64, trajectory: &Trajectory, seconds: f64) -> (Scene, Vec<SimObject>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_d21e);
    let path_length_m = seconds * trajectory.speed;
    // Cabinets are taller than the upper scan plane (both LiDARs hit them); cones, boxes and
    // balls are lower (only the lower one does).
    let kinds = [
        ObjectKind::Cabinet,
        ObjectKind::Cone,
        ObjectKind::Box,
        ObjectKind::Ball,
    ];
    let palette: [[u8; 3]; 6] = [
        [230, 120, 30],
        [40, 120, 220],
        [200, 40, 50],
        [60, 170, 80],
        [220, 200, 40],
        [150, 80, 170],
    ];
    // Along the path first, so that the room can be sized to hold it all.
    let mut placements = Vec::new();
    let mut along = 2.6;
    let mut side = if rng.random::<bool>() { 1.0 } else { -1.0 };
    while along < path_length_m - 0.8 || placements.len() < 3 {
        let (px, py, heading) = trajectory.at(along / trajectory.speed);
        let offset = side * rng.random_range(0.8..1.4);
        let (x, y) = (px - heading.sin() * offset, py + heading.cos() * offset);
        placements.push((x, y, heading));
        side = -side;
        along += rng.random_range(1.0..1.3);
    }
    let (mut lo, mut hi) = (
        [DRIVE_START.0, DRIVE_START.1],
        [DRIVE_START.0, DRIVE_START.1],
    );
    let mut t = 0.0;
    while t <= seconds {
        let (x, y, _) = trajectory.at(t);
        lo = [lo[0].min(x), lo[1].min(y)];
        hi = [hi[0].max(x), hi[1].max(y)];
        t += 0.5;
    }
    for &(x, y, _) in &placements {
        lo = [lo[0].min(x), lo[1].min(y)];
        hi = [hi[0].max(x), hi[1].max(y)];
    }
    let mut scene = Scene::bare_room(
        lo[0] - 1.0,
        (hi[0] + 3.5).max(5.5),
        (lo[1] - 1.6).min(-3.0),
        (hi[1] + 1.6).max(3.0),
    );
    let mut objects = Vec::new();
    for (id, &(x, y, heading)) in placements.iter().enumerate() {
        let kind = kinds[id % kinds.len()];
        let yaw = heading + rng.random_range(-0.5..0.5);
        let rgb = palette[rng.random_range(0..palette.len())];
        let m = scene.add_material(Material::from_rgb8(rgb, 0.75));
        let c = Point3::new(x, y, 0.0);
        let (w, d, h) = match kind {
            ObjectKind::Cone => {
                let (r, h) = (0.15, 0.45);
                scene.add_cone(c, r, h, 12, m);
                (2.0 * r, 2.0 * r, h)
            }
            ObjectKind::Box => {
                let size = Vector3::new(0.3, 0.4, 0.35);
                scene.add_box(c, size, yaw, m);
                (size.y, size.x, size.z)
            }
            ObjectKind::Ball => {
                let r = 0.2;
                scene.add_ball(c, r, 6, 10, m);
                (2.0 * r, 2.0 * r, 2.0 * r)
            }
            ObjectKind::Cabinet => {
                let size = Vector3::new(0.4, 0.6, 1.1);
                scene.add_box(c, size, yaw, m);
                (size.y, size.x, size.z)
            }
        };
        objects.push(SimObject {
            id,
            kind,
            position: [x, y],
            yaw_rad: if matches!(kind, ObjectKind::Box | ObjectKind::Cabinet) {
                yaw
            } else {
                0.0
            },
            width_m: w,
            depth_m: d,
            height_m: h,
            rgb,
        });
    }
    (scene, objects)
}

/// Simulates the drive and writes the log to `out`.
pub fn simulate_drive(
    rig: &Rig,
    config: &DriveConfig,
    out: &Path,
) -> Result<DriveReport, LogError> {
    let path_length = config.seconds * config.speed_mps;
    let start = DRIVE_START;
    let trajectory = Trajectory::new(config.seconds + 1.0, config.speed_mps, start);
    let (scene, objects) = drive_scene(config.seed, &trajectory, config.seconds);
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let t0 = config.start_time_s;
    let mut log = LogWriter::create_atomic(out)?;

    let (tf, _) = rig_static_transforms(rig, t0);
    log.write("/tf_static", nanos(t0), &tf)?;
    log.write_json(
        "/sim/truth",
        nanos(t0),
        &serde_json::json!({
            "seed": config.seed,
            "objects": objects,
            "start_pose": {"x": start.0, "y": start.1, "yaw": start.2},
            "frame": "odom (the world: the robot starts at start_pose)",
        }),
    )?;

    // Per LiDAR: its pose on the base, the next revolution's start time.
    struct LidarState {
        name: String,
        topic: String,
        base_from_lidar: Pose3,
        spec: crate::lidar2d::ModelSpec,
        next_start: f64,
        count: u64,
    }
    let mut lidars: Vec<LidarState> = rig
        .lidars
        .iter()
        .filter_map(|l| {
            let pose = l.base_from_lidar.to_pose().ok()?;
            Some(LidarState {
                name: l.name.clone(),
                topic: l.topic(),
                base_from_lidar: pose,
                spec: l.model.spec(),
                next_start: rng.random::<f64>() / l.model.spec().scan_rate_hz,
                count: 0,
            })
        })
        .collect();
    let camera = rig.cameras.first().and_then(|c| {
        let model = c.model()?;
        let pose = c.base_from_camera.to_pose().ok()?;
        Some((c.topics().compressed, c.frame_id(), model, pose))
    });
    let odom_topic = rig.odom_topic();
    let render_options = RenderOptions {
        samples_per_side: config.samples_per_side,
        profile: config.camera_profile,
        ..RenderOptions::default()
    };

    // Wheel odometry: integrate the true velocities with a scale error and heading noise.
    let std_normal = Normal::new(0.0, 1.0).expect("unit normal");
    let scale = 1.0 + 0.01 * std_normal.sample(&mut rng);
    let yaw_bias = 0.002 * std_normal.sample(&mut rng);
    let (mut ox, mut oy, mut oyaw) = start;
    let dt = 1.0 / config.odom_hz;
    let steps = (config.seconds * config.odom_hz).round() as usize;
    let mut next_frame = 0.0;
    let (mut images, mut odometry) = (0u64, 0u64);
    for k in 0..=steps {
        let t = k as f64 * dt;
        // LiDAR revolutions that ended by now.
        for l in &mut lidars {
            loop {
                let period = 1.0 / l.spec.scan_rate_hz;
                if l.next_start + period > t {
                    break;
                }
                let base_from_lidar = l.base_from_lidar;
                let pose_at = |s: f64| trajectory.world_from_base(s - t0) * base_from_lidar;
                let scan = simulate_revolution(
                    &scene,
                    &l.spec,
                    &l.spec.typical_noise,
                    &pose_at,
                    t0 + l.next_start,
                    Spin::Clockwise,
                    &mut rng,
                );
                let end = t0 + l.next_start + scan.time_increment.abs() * scan.ranges.len() as f64;
                l.next_start = end - t0;
                log.write(&l.topic, nanos(scan.stamp), &scan_to_msg(&scan, &l.name))?;
                l.count += 1;
            }
        }
        // Camera frames.
        if let Some((topic, frame_id, model, base_from_camera)) = &camera
            && t + 1e-9 >= next_frame
        {
            next_frame += 1.0 / config.camera_fps;
            let world_from_camera = trajectory.world_from_base(t) * base_from_camera;
            let image = render(&scene, model, &world_from_camera, &render_options, &mut rng);
            let msg = config
                .camera_profile
                .frame_msg(&image, t0 + t, frame_id)
                .map_err(|e| LogError::Io {
                    path: out.to_path_buf(),
                    source: std::io::Error::other(e),
                })?;
            log.write(topic, nanos(t0 + t), &msg)?;
            images += 1;
        }
        // Odometry and its transform.
        let (v, w) = trajectory.velocity(t);
        let (v_odo, w_odo) = (
            v * scale,
            w + yaw_bias + 0.005 * std_normal.sample(&mut rng),
        );
        if k > 0 {
            let mid = oyaw + 0.5 * dt * w_odo;
            ox += v_odo * dt * mid.cos();
            oy += v_odo * dt * mid.sin();
            oyaw += w_odo * dt;
        }
        let odom_pose = Pose3::from_parts(
            Translation3::new(ox, oy, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), oyaw),
        );
        let var = [1e-4, 1e-4, 1e6, 1e6, 1e6, 1e-3];
        log.write(
            &odom_topic,
            nanos(t0 + t),
            &odometry_msg(t0 + t, &odom_pose, v_odo, w_odo, var, [1e-4; 6]),
        )?;
        let truth = trajectory.world_from_base(t);
        log.write(
            "/sim/ground_truth/odom",
            nanos(t0 + t),
            &odometry_msg(t0 + t, &truth, v, w, [0.0; 6], [0.0; 6]),
        )?;
        let tf = TfMessage {
            transforms: vec![TransformStampedMsg {
                header: Header {
                    stamp: Time::from_secs_f64(t0 + t),
                    frame_id: "odom".into(),
                },
                child_frame_id: BASE_FRAME.into(),
                transform: transform_of(&odom_pose),
            }],
        };
        log.write("/tf", nanos(t0 + t), &tf)?;
        odometry += 1;
    }
    log.finish()?;
    Ok(DriveReport {
        seconds: config.seconds,
        scans: lidars.iter().map(|l| (l.name.clone(), l.count)).collect(),
        images,
        odometry,
        objects,
        path_length_m: path_length,
    })
}
