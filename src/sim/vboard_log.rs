//! A simulated V-board calibration log: the robot stands still while a person carries the board
//! from pose to pose (the poses of [`crate::sim::vboard`] for the same seed), setting it down
//! for 2-4 s at each. Written as an MCAP log with the topics `sim drive` and `record` use:
//!
//! - `/<lidar>/scan` (`sensor_msgs/msg/LaserScan`): clockwise revolutions at the model's rate,
//!   each ray cast at its own time against the board where it is at that time;
//! - `/<camera>/image_raw/compressed` (`sensor_msgs/msg/CompressedImage`: JPEG at quality 85
//!   from the session's camera profile when realistic, the default; PNG when linear) at `fps`:
//!   a frame whose exposure sees the board move is the average of sub-frames over the exposure
//!   in linear light (motion blur), one in which it stands still is sharp;
//! - `/tf_static` (the rig);
//! - `/sim/truth` (JSON, once): [`VBoardLogTruth`], the session truth (the robot and board as
//!   built, the board poses) and when the board stood still at each pose.
//!
//! The person is not in the scene: only the board moves (lifted a few centimetres and turned
//! on the way), so scans and frames while it moves show only the board moving.

use std::path::Path;

use image::RgbImage;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::geometry::Pose3;
use crate::lidar2d::LaserScan;
use crate::log::convert::{nanos, rig_static_transforms, scan_to_msg};
use crate::log::mcap_log::{LogError, LogWriter};
use crate::rig::Rig;
use crate::session::VBoardTruth;
use crate::sim::Scene;
use crate::sim::camera::{RenderOptions, render};
use crate::sim::lidar::{RevolutionPlan, measure_ray};
use crate::sim::vboard::{SimError, VBoardPlan, VBoardSessionConfig, plan_vboard_session};

/// The `format` of the `/sim/truth` message of a V-board log.
pub const LOG_TRUTH_FORMAT: &str = "lidarcam-vboard-log-truth";
/// The topic of the truth message.
pub const TRUTH_TOPIC: &str = "/sim/truth";

/// Options of a simulated log.
#[derive(Debug, Clone, PartialEq)]
pub struct VBoardLogConfig {
    /// Poses, seed, noise, mounting: as for a session (`scans_per_pose` is not used: the
    /// still time decides how many scans a pose gets).
    pub session: VBoardSessionConfig,
    /// Camera frames per second. Default 5.
    pub fps: f64,
    /// Exposure time of a frame, seconds. Default 0.04.
    pub exposure_s: f64,
    /// Sub-frames averaged over the exposure of a frame that sees the board move. Default 4.
    pub blur_subframes: usize,
    /// How long the board stands still at each pose, drawn uniformly, seconds. Default 2-4.
    pub still_s: (f64, f64),
    /// The carrier's walking speed, m/s. Default 0.8.
    pub walking_speed_mps: f64,
    /// Log time of the start (seconds since the Unix epoch); fixed so logs are reproducible.
    pub start_time_s: f64,
}

impl VBoardLogConfig {
    pub fn new(poses: usize, seed: u64) -> Self {
        VBoardLogConfig {
            session: VBoardSessionConfig::new(poses, seed),
            fps: 5.0,
            exposure_s: 0.04,
            blur_subframes: 4,
            still_s: (2.0, 4.0),
            walking_speed_mps: 0.8,
            start_time_s: 1_800_000_000.0,
        }
    }
}

/// When the board stood still at one pose (log time, seconds).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StillTruth {
    pub pose: usize,
    pub start_s: f64,
    pub end_s: f64,
}

/// The `/sim/truth` message of a V-board log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VBoardLogTruth {
    pub format: String,
    pub session: VBoardTruth,
    pub still: Vec<StillTruth>,
}

impl VBoardLogTruth {
    /// Parses a truth message; `None` if it is not a V-board log's (e.g. a drive's truth).
    pub fn parse(data: &[u8]) -> Option<Result<VBoardLogTruth, serde_json::Error>> {
        let value: serde_json::Value = serde_json::from_slice(data).ok()?;
        (value.get("format")?.as_str()? == LOG_TRUTH_FORMAT).then(|| serde_json::from_value(value))
    }
}

/// What a simulated log holds.
#[derive(Debug, Clone, Serialize)]
pub struct VBoardLogReport {
    pub seconds: f64,
    pub poses: usize,
    pub images: u64,
    pub images_blurred: u64,
    pub scans: Vec<(String, u64)>,
    pub still: Vec<StillTruth>,
}

/// One stretch of the board's path.
#[derive(Debug, Clone, Copy)]
enum Stretch {
    Still {
        pose: usize,
        start: f64,
        end: f64,
    },
    Carried {
        from: Pose3,
        to: Pose3,
        start: f64,
        end: f64,
    },
}

impl Stretch {
    fn end(&self) -> f64 {
        match self {
            Stretch::Still { end, .. } | Stretch::Carried { end, .. } => *end,
        }
    }
}

/// The board's path: carried in, still at each pose, carried to the next, carried out.
struct BoardPath {
    stretches: Vec<Stretch>,
    poses: Vec<Pose3>,
}

impl BoardPath {
    fn new(plan: &VBoardPlan, config: &VBoardLogConfig, rng: &mut ChaCha8Rng) -> BoardPath {
        // In and out from half a metre beside the first and last poses, turned away.
        let aside = |p: &Pose3, sign: f64| {
            Pose3::from_parts(
                Translation3::from(p.translation.vector + Vector3::new(0.3, sign * 0.6, 0.0)),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), sign * 0.5) * p.rotation,
            )
        };
        let poses = plan.board_poses.clone();
        let carry_time = |a: &Pose3, b: &Pose3| {
            // Picking up and setting down take about a second; then walking.
            1.0 + (b.translation.vector - a.translation.vector).norm() / config.walking_speed_mps
        };
        let mut stretches = Vec::new();
        let mut t = 0.0;
        let mut previous = aside(&poses[0], 1.0);
        for (pose, p) in poses.iter().enumerate() {
            let d = carry_time(&previous, p);
            stretches.push(Stretch::Carried {
                from: previous,
                to: *p,
                start: t,
                end: t + d,
            });
            t += d;
            let still = rng.random_range(config.still_s.0..=config.still_s.1);
            stretches.push(Stretch::Still {
                pose,
                start: t,
                end: t + still,
            });
            t += still;
            previous = *p;
        }
        let last = *poses.last().expect("at least one pose");
        let out = aside(&last, -1.0);
        stretches.push(Stretch::Carried {
            from: last,
            to: out,
            start: t,
            end: t + carry_time(&last, &out),
        });
        BoardPath { stretches, poses }
    }

    fn duration(&self) -> f64 {
        self.stretches.last().map_or(0.0, Stretch::end)
    }

    fn stretch(&self, t: f64) -> &Stretch {
        self.stretches
            .iter()
            .find(|s| t < s.end())
            .unwrap_or_else(|| self.stretches.last().expect("a path"))
    }

    /// `base_from_board` at `t` (seconds from the start).
    fn at(&self, t: f64) -> Pose3 {
        match *self.stretch(t) {
            Stretch::Still { pose, .. } => self.poses[pose],
            Stretch::Carried {
                from,
                to,
                start,
                end,
            } => {
                let s = ((t - start) / (end - start)).clamp(0.0, 1.0);
                // Minimum-jerk profile: a person starts and stops smoothly.
                let w = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s);
                // Lifted a few centimetres on the way, as the board moves (not before).
                let lift = 0.04 * (std::f64::consts::PI * w).sin();
                let p = from.translation.vector.lerp(&to.translation.vector, w)
                    + Vector3::new(0.0, 0.0, lift);
                Pose3::from_parts(Translation3::from(p), from.rotation.slerp(&to.rotation, w))
            }
        }
    }

    /// The pose the board stands still at over the whole of `[a, b]`, if it does.
    fn still_over(&self, a: f64, b: f64) -> Option<usize> {
        match (self.stretch(a), self.stretch(b)) {
            (Stretch::Still { pose: p, .. }, Stretch::Still { pose: q, .. }) if p == q => Some(*p),
            _ => None,
        }
    }
}

/// The room with the board at `base_from_board` (the robot's base is the world: it stands
/// still).
struct MovingBoardScene {
    scene: Scene,
    room_polygons: usize,
    room_materials: usize,
    board: crate::vboard::VBoard,
    at: Option<Pose3>,
}

impl MovingBoardScene {
    fn new(board: &crate::vboard::VBoard) -> Self {
        let scene = Scene::room();
        MovingBoardScene {
            room_polygons: scene.polygons.len(),
            room_materials: scene.materials.len(),
            scene,
            board: board.clone(),
            at: None,
        }
    }

    fn with_board_at(&mut self, base_from_board: &Pose3) -> &Scene {
        if self.at.as_ref() != Some(base_from_board) {
            self.scene.polygons.truncate(self.room_polygons);
            self.scene.materials.truncate(self.room_materials);
            self.scene.add_vboard(&self.board, base_from_board);
            self.at = Some(*base_from_board);
        }
        &self.scene
    }
}

/// One revolution starting at `start` (path time), each ray against the board where it is
/// then; clockwise, as the driver reports (`ranges[0]` measured last, `stamp` its time).
/// Like [`crate::sim::lidar::simulate_revolution`], whose scene cannot change during a
/// revolution.
#[allow(clippy::too_many_arguments)]
fn revolution(
    scene: &mut MovingBoardScene,
    path: &BoardPath,
    spec: &crate::lidar2d::ModelSpec,
    noise: &crate::lidar2d::RangeNoise,
    base_from_lidar: &Pose3,
    start: f64,
    t0: f64,
    rng: &mut ChaCha8Rng,
) -> LaserScan {
    let plan = RevolutionPlan::new(spec, rng);
    let (count, dt) = (plan.count, plan.dt);
    let mut ranges = vec![0.0f32; count];
    let mut intensities = vec![0.0f32; count];
    for k in 0..count {
        let i = count - 1 - k;
        let board = path.at(start + k as f64 * dt);
        (ranges[i], intensities[i]) = measure_ray(
            scene.with_board_at(&board),
            spec,
            noise,
            base_from_lidar,
            plan.angle(i),
            rng,
        );
    }
    LaserScan {
        stamp: t0 + start + (count - 1) as f64 * dt,
        angle_min: plan.angle_min,
        angle_increment: plan.increment,
        time_increment: -dt,
        range_min: spec.range_min_m,
        range_max: spec.range_max_m,
        ranges,
        intensities,
    }
}

fn add_noise(sum: &[f32], sigma: f64, rng: &mut ChaCha8Rng, w: u32, h: u32) -> RgbImage {
    let noise = Normal::new(0.0, sigma.max(1e-12)).expect("finite sigma");
    let data = sum
        .iter()
        .map(|&v| {
            let n = if sigma > 0.0 { noise.sample(rng) } else { 0.0 };
            (v as f64 + n).round().clamp(0.0, 255.0) as u8
        })
        .collect();
    RgbImage::from_raw(w, h, data).expect("buffer of the image's size")
}

/// Simulates the log and writes it to `out`.
pub fn simulate_vboard_log(
    rig: &Rig,
    config: &VBoardLogConfig,
    out: &Path,
) -> Result<VBoardLogReport, VBoardLogError> {
    if config.session.poses == 0 {
        return Err(VBoardLogError::NoPoses);
    }
    let (plan, mut rng) = plan_vboard_session(rig, &config.session)?;
    let path = BoardPath::new(&plan, config, &mut rng);
    let t0 = config.start_time_s;
    let duration = path.duration();

    // Scans first (they are small), then written interleaved with the frames by time.
    let mut scans: Vec<(u64, String, crate::log::msgs::LaserScanMsg)> = Vec::new();
    let mut scan_counts = Vec::new();
    let mut scene = MovingBoardScene::new(&plan.board);
    for (name, model, base_from_lidar) in &plan.lidars {
        let spec = model.spec();
        let noise = config.session.lidar_noise.of(&spec);
        let mut start = rng.random::<f64>() / spec.scan_rate_hz;
        let mut count = 0u64;
        while start + 1.0 / spec.scan_rate_hz <= duration {
            let scan = revolution(
                &mut scene,
                &path,
                &spec,
                &noise,
                base_from_lidar,
                start,
                t0,
                &mut rng,
            );
            start = scan.stamp - t0 + scan.time_increment.abs();
            scans.push((
                nanos(scan.stamp),
                format!("/{name}/scan"),
                scan_to_msg(&scan, name),
            ));
            count += 1;
        }
        scan_counts.push((name.clone(), count));
    }
    scans.sort_by_key(|s| s.0);

    let mut log = LogWriter::create_atomic(out)?;
    let (tf, _) = rig_static_transforms(rig, t0);
    log.write("/tf_static", nanos(t0), &tf)?;
    let still: Vec<StillTruth> = path
        .stretches
        .iter()
        .filter_map(|s| match *s {
            Stretch::Still { pose, start, end } => Some(StillTruth {
                pose,
                start_s: t0 + start,
                end_s: t0 + end,
            }),
            Stretch::Carried { .. } => None,
        })
        .collect();
    let truth = VBoardLogTruth {
        format: LOG_TRUTH_FORMAT.into(),
        session: plan.truth.clone(),
        still: still.clone(),
    };
    log.write_json(
        TRUTH_TOPIC,
        nanos(t0),
        &serde_json::to_value(&truth).expect("truth serialises"),
    )?;

    let cam = &plan.cam;
    let (w, h) = (cam.width, cam.height);
    let frame_id = rig
        .cameras
        .first()
        .map(|c| c.frame_id())
        .unwrap_or_default();
    let topic = format!("/{}/image_raw/compressed", plan.camera);
    // Exposure gain per pose (auto exposure settles while the board stands), as in a session.
    let gains: Vec<f64> = (0..plan.board_poses.len())
        .map(|_| rng.random_range(0.85..=1.1))
        .collect();
    // A still board renders the same at every frame but for the noise: render it once
    // (as a session's image, 16 samples a pixel), add fresh noise per frame. The realistic
    // camera's noise comes after its curve, so adding it to the noiseless render is exact.
    let mut still_renders: Vec<Option<Vec<f32>>> = vec![None; plan.board_poses.len()];
    let profile = config.session.camera_profile;
    let curve = profile.tone_curve();
    let sharp = RenderOptions {
        noise_sigma: 0.0,
        profile,
        ..RenderOptions::default()
    };
    let sub = RenderOptions {
        samples_per_side: 1,
        noise_sigma: 0.0,
        profile,
        ..RenderOptions::default()
    };
    let sigma = config.session.image_noise_sigma;
    let (mut images, mut blurred) = (0u64, 0u64);
    let mut next_scan = 0;
    let mut frame = 0u64;
    let mut last_pose = 0usize;
    loop {
        let t = frame as f64 / config.fps;
        if t > duration {
            break;
        }
        while next_scan < scans.len() && scans[next_scan].0 <= nanos(t0 + t) {
            let (stamp, topic, msg) = &scans[next_scan];
            log.write(topic, *stamp, msg)?;
            next_scan += 1;
        }
        let (a, b) = (t - 0.5 * config.exposure_s, t + 0.5 * config.exposure_s);
        let image = match path.still_over(a.max(0.0), b) {
            Some(pose) => {
                last_pose = pose;
                let sum = still_renders[pose].get_or_insert_with(|| {
                    let options = RenderOptions {
                        gain: gains[pose],
                        ..sharp
                    };
                    let s = scene.with_board_at(&path.poses[pose]);
                    render(s, cam, &plan.base_from_camera, &options, &mut rng)
                        .into_raw()
                        .into_iter()
                        .map(f32::from)
                        .collect()
                });
                add_noise(sum, sigma, &mut rng, w, h)
            }
            None => {
                if let Stretch::Still { pose, .. } = path.stretch(a.max(0.0)) {
                    last_pose = *pose;
                }
                // Motion blur sums light: the sub-frames are averaged in linear light,
                // then encoded by the camera's curve.
                let n = config.blur_subframes.max(1);
                let mut sum = vec![0f32; (w * h * 3) as usize];
                for m in 0..n {
                    let ts = a + (m as f64 + 0.5) / n as f64 * config.exposure_s;
                    let options = RenderOptions {
                        gain: gains[last_pose],
                        ..sub
                    };
                    let s = scene.with_board_at(&path.at(ts.max(0.0)));
                    let img = render(s, cam, &plan.base_from_camera, &options, &mut rng);
                    for (acc, v) in sum.iter_mut().zip(img.as_raw()) {
                        *acc += curve.decode(*v as f64 / 255.0) as f32 / n as f32;
                    }
                }
                for v in &mut sum {
                    *v = 255.0 * curve.encode(*v as f64) as f32;
                }
                blurred += 1;
                add_noise(&sum, sigma, &mut rng, w, h)
            }
        };
        let msg = profile
            .frame_msg(&image, t0 + t, &frame_id)
            .map_err(|e| LogError::Io {
                path: out.to_path_buf(),
                source: std::io::Error::other(e),
            })?;
        log.write(&topic, nanos(t0 + t), &msg)?;
        images += 1;
        frame += 1;
    }
    for (stamp, topic, msg) in &scans[next_scan..] {
        log.write(topic, *stamp, msg)?;
    }
    log.finish()?;
    Ok(VBoardLogReport {
        seconds: duration,
        poses: plan.board_poses.len(),
        images,
        images_blurred: blurred,
        scans: scan_counts,
        still,
    })
}

/// Errors of the log simulator.
#[derive(Debug, thiserror::Error)]
pub enum VBoardLogError {
    #[error("--poses must be at least 1")]
    NoPoses,
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Log(#[from] LogError),
}
