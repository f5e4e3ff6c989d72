//! Simulated V-board calibration sessions: a robot standing in a room, the board placed in
//! `poses` positions spread over the camera's view, per pose several scans of each LiDAR and
//! one image, plus the truth (mounting poses as built, board poses).

use std::collections::BTreeMap;

use nalgebra::{Point2, Point3, UnitQuaternion, Vector3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::camera::PinholeCamera;
use crate::geometry::{Pose3, PoseRecord};
use crate::lidar2d::LidarModel;
use crate::rig::Rig;
use crate::session::{BoardPoseTruth, LidarTruth, PoseData, VBoardTruth};
use crate::sim::camera::{CameraProfile, RenderOptions, render};
use crate::sim::lidar::simulate_scan;
use crate::sim::scene::Scene;
use crate::vboard::{VBoard, Wing};

/// Which range noise the simulated LiDARs have.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum NoiseLevel {
    /// What real units typically show (design.md section 8).
    #[default]
    Typical,
    /// The datasheet's bound (1% of distance for the A-series): worst-case runs.
    Datasheet,
}

impl NoiseLevel {
    /// The range noise of `spec` at this level.
    pub fn of(self, spec: &crate::lidar2d::ModelSpec) -> crate::lidar2d::RangeNoise {
        match self {
            NoiseLevel::Typical => spec.typical_noise,
            NoiseLevel::Datasheet => spec.datasheet_noise,
        }
    }
}

/// Options of a simulated session.
#[derive(Debug, Clone, PartialEq)]
pub struct VBoardSessionConfig {
    /// Number of board poses. Default 15.
    pub poses: usize,
    /// Scans per LiDAR per pose. Default 30 (about 5.5 s of a stationary board at 5.5 Hz).
    pub scans_per_pose: usize,
    pub seed: u64,
    pub lidar_noise: NoiseLevel,
    /// Replaces every LiDAR's model in the rig (A2, A3, S1 runs). Default: the rig's.
    pub lidar_model: Option<LidarModel>,
    /// Image noise, 8-bit grey levels. Default 2.
    pub image_noise_sigma: f64,
    /// Mount the sensors off their nominal poses (by up to about a degree and a centimetre),
    /// as a real robot is built. Default true.
    pub perturb_mounting: bool,
    /// Closest and farthest board distance from the camera, metres. Default 1.3-2.7.
    pub range_m: (f64, f64),
    /// What the camera does to light, in the session's images and a log's frames (the
    /// realistic camera's go into logs as JPEG at quality 85). Default realistic.
    pub camera_profile: CameraProfile,
}

impl VBoardSessionConfig {
    pub fn new(poses: usize, seed: u64) -> Self {
        VBoardSessionConfig {
            poses,
            scans_per_pose: 30,
            seed,
            lidar_noise: NoiseLevel::Typical,
            lidar_model: None,
            image_noise_sigma: 2.0,
            perturb_mounting: true,
            range_m: (1.3, 2.7),
            camera_profile: CameraProfile::Realistic,
        }
    }
}

/// Errors of the session simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("the rig has no camera")]
    NoCamera,
    #[error("camera `{0}` has no intrinsics in the rig: the simulator needs them to render")]
    NoIntrinsics(String),
    #[error("the rig has no [vboard] table")]
    NoBoard,
    #[error("the rig has no [[lidar2d]]")]
    NoLidar,
    #[error(
        "could not place the board so that the camera sees all of it in pose {pose}: move the camera or shrink the board"
    )]
    CannotPlace { pose: usize },
}

/// A simulated session in memory.
#[derive(Debug, Clone)]
pub struct SimulatedSession {
    pub camera: String,
    pub lidars: Vec<String>,
    pub poses: Vec<PoseData>,
    pub truth: VBoardTruth,
}

fn small_rotation(rng: &mut impl Rng, roll_pitch_deg: f64, yaw_deg: f64) -> UnitQuaternion<f64> {
    let mut u = |m: f64| rng.random_range(-m..=m).to_radians();
    UnitQuaternion::from_scaled_axis(Vector3::new(
        u(roll_pitch_deg),
        u(roll_pitch_deg),
        u(yaw_deg),
    ))
}

fn perturbed(nominal: &Pose3, rng: &mut impl Rng, rot_deg: (f64, f64), trans_m: f64) -> Pose3 {
    let dq = small_rotation(rng, rot_deg.0, rot_deg.1);
    let dt = Vector3::new(
        rng.random_range(-trans_m..=trans_m),
        rng.random_range(-trans_m..=trans_m),
        rng.random_range(-trans_m..=trans_m),
    );
    Pose3::from_parts(
        (nominal.translation.vector + dt).into(),
        dq * nominal.rotation,
    )
}

/// Whether the whole board is in the image, `margin_px` from the border.
fn board_visible(
    board: &VBoard,
    cam: &PinholeCamera,
    camera_from_board: &Pose3,
    margin_px: f64,
) -> bool {
    Wing::BOTH.iter().all(|&w| {
        board.wing_corners().iter().all(|c| {
            let p = camera_from_board * board.board_point(w, c);
            p.z > 0.3
                && cam
                    .project(&p)
                    .is_some_and(|uv| cam.contains(&uv, margin_px))
        })
    })
}

/// The robot as built, the board as built and where it stands in each pose: what a session
/// and a log of the same seed share (see [`crate::sim::vboard_log`]).
#[derive(Debug, Clone)]
pub struct VBoardPlan {
    pub camera: String,
    pub cam: PinholeCamera,
    pub base_from_camera: Pose3,
    /// Name, model, true `base_from_lidar` of each LiDAR.
    pub lidars: Vec<(String, LidarModel, Pose3)>,
    pub board: VBoard,
    /// `base_from_board` of each pose.
    pub board_poses: Vec<Pose3>,
    pub truth: VBoardTruth,
}

/// Builds the robot and places the board for `config.seed`; returns the plan and the random
/// stream, to go on with (the session renders from it, so its bytes do not depend on how the
/// plan is split out).
pub fn plan_vboard_session(
    rig: &Rig,
    config: &VBoardSessionConfig,
) -> Result<(VBoardPlan, ChaCha8Rng), SimError> {
    let cam_spec = rig.cameras.first().ok_or(SimError::NoCamera)?;
    let cam = cam_spec
        .model()
        .ok_or_else(|| SimError::NoIntrinsics(cam_spec.name.clone()))?;
    let nominal_board = rig.vboard.clone().ok_or(SimError::NoBoard)?;
    if rig.lidars.is_empty() {
        return Err(SimError::NoLidar);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);

    // The robot as built.
    let (cam_rot, lidar_rot, trans) = if config.perturb_mounting {
        ((1.0, 1.0), (0.6, 1.5), 0.01)
    } else {
        ((0.0, 0.0), (0.0, 0.0), 0.0)
    };
    let base_from_camera = perturbed(&cam_spec.base_from_camera(), &mut rng, cam_rot, trans);
    let lidars: Vec<(String, LidarModel, Pose3)> = rig
        .lidars
        .iter()
        .map(|l| {
            (
                l.name.clone(),
                config.lidar_model.unwrap_or(l.model),
                perturbed(&l.base_from_lidar(), &mut rng, lidar_rot, trans),
            )
        })
        .collect();
    let mut board = nominal_board.clone();
    if config.perturb_mounting {
        board.opening_angle_deg += rng.random_range(-2.0..=2.0);
    }

    // Board poses: a Latin hypercube over distance and bearing, so that any count spreads.
    let n = config.poses;
    let mut range_bins: Vec<usize> = (0..n).collect();
    let mut bearing_bins: Vec<usize> = (0..n).collect();
    range_bins.shuffle(&mut rng);
    bearing_bins.shuffle(&mut rng);
    let camera_ground = Point2::new(
        base_from_camera.translation.x,
        base_from_camera.translation.y,
    );
    let camera_from_base = base_from_camera.inverse();
    let mut board_poses = Vec::with_capacity(n);
    for i in 0..n {
        let mut placed = None;
        for attempt in 0..400 {
            // After many misses, leave the bins: visibility matters more than the spread.
            let (rf, bf) = if attempt < 200 {
                (
                    (range_bins[i] as f64 + rng.random::<f64>()) / n as f64,
                    (bearing_bins[i] as f64 + rng.random::<f64>()) / n as f64,
                )
            } else {
                (rng.random::<f64>(), rng.random::<f64>())
            };
            let range = config.range_m.0 + rf * (config.range_m.1 - config.range_m.0);
            let bearing = (-24.0 + 48.0 * bf).to_radians();
            let at = camera_ground + range * nalgebra::Vector2::new(bearing.cos(), bearing.sin());
            // The fold faces the robot, turned by up to 20 degrees either way.
            let yaw =
                bearing + std::f64::consts::PI + rng.random_range(-20.0f64..=20.0).to_radians();
            let base_from_board = Pose3::new(Vector3::new(at.x, at.y, 0.0), Vector3::z() * yaw);
            if board_visible(&board, &cam, &(camera_from_base * base_from_board), 12.0) {
                placed = Some(base_from_board);
                break;
            }
        }
        board_poses.push(placed.ok_or(SimError::CannotPlace { pose: i })?);
    }

    let truth = VBoardTruth {
        seed: config.seed,
        camera: cam_spec.name.clone(),
        intrinsics: cam.intrinsics,
        base_from_camera: PoseRecord::from(&base_from_camera),
        board: board.clone(),
        lidars: lidars
            .iter()
            .map(|(name, model, base_from_lidar)| LidarTruth {
                name: name.clone(),
                model: *model,
                base_from_lidar: PoseRecord::from(base_from_lidar),
                camera_from_lidar: PoseRecord::from(&(camera_from_base * base_from_lidar)),
            })
            .collect(),
        poses: board_poses
            .iter()
            .enumerate()
            .map(|(index, p)| BoardPoseTruth {
                index,
                base_from_board: PoseRecord::from(p),
            })
            .collect(),
    };
    Ok((
        VBoardPlan {
            camera: cam_spec.name.clone(),
            cam,
            base_from_camera,
            lidars,
            board,
            board_poses,
            truth,
        },
        rng,
    ))
}

/// Simulates a session for `rig` (its first camera, all its LiDARs, its V-board).
pub fn simulate_vboard_session(
    rig: &Rig,
    config: &VBoardSessionConfig,
) -> Result<SimulatedSession, SimError> {
    let (plan, mut rng) = plan_vboard_session(rig, config)?;
    let render_options = RenderOptions {
        noise_sigma: config.image_noise_sigma,
        profile: config.camera_profile,
        ..RenderOptions::default()
    };
    let mut poses = Vec::with_capacity(plan.board_poses.len());
    for (index, base_from_board) in plan.board_poses.iter().enumerate() {
        let mut scene = Scene::room();
        scene.add_vboard(&plan.board, base_from_board);
        let options = RenderOptions {
            gain: rng.random_range(0.85..=1.1),
            ..render_options
        };
        let image = render(
            &scene,
            &plan.cam,
            &plan.base_from_camera,
            &options,
            &mut rng,
        );
        let mut scans = BTreeMap::new();
        for (name, model, base_from_lidar) in &plan.lidars {
            let spec = model.spec();
            let noise = config.lidar_noise.of(&spec);
            let list = (0..config.scans_per_pose)
                .map(|k| {
                    simulate_scan(
                        &scene,
                        &spec,
                        &noise,
                        base_from_lidar,
                        k as f64 / spec.scan_rate_hz,
                        &mut rng,
                    )
                })
                .collect();
            scans.insert(name.clone(), list);
        }
        poses.push(PoseData {
            index,
            image,
            scans,
        });
    }
    Ok(SimulatedSession {
        camera: plan.camera,
        lidars: plan.lidars.into_iter().map(|l| l.0).collect(),
        poses,
        truth: plan.truth,
    })
}

/// The true pixel of a scan-plane point (LiDAR frame, metres) for the camera of `truth`.
pub fn true_pixel(truth: &VBoardTruth, lidar: &str, p: &Point2<f64>) -> Option<Point2<f64>> {
    let lt = truth.lidars.iter().find(|l| l.name == lidar)?;
    let camera_from_lidar = lt.camera_from_lidar.to_pose().ok()?;
    let cam = PinholeCamera::new(u32::MAX, u32::MAX, truth.intrinsics);
    cam.project(&(camera_from_lidar * Point3::new(p.x, p.y, 0.0)))
}

/// The apex, the `[left, right]` ends and the heights `[fold, left edge, right edge]`.
pub type Crossings = (Point2<f64>, [Point2<f64>; 2], [f64; 3]);

/// Where a LiDAR's scan plane truly crosses the board of pose `pose`: the fold (the apex) and
/// each wing's slanted edge (`[left, right]` ends), in the LiDAR frame, plus the heights above
/// the board's foot at which the plane crosses them (`[fold, left edge, right edge]`).
pub fn true_crossings(truth: &VBoardTruth, lidar: &str, pose: usize) -> Option<Crossings> {
    let lt = truth.lidars.iter().find(|l| l.name == lidar)?;
    let base_from_lidar = lt.base_from_lidar.to_pose().ok()?;
    let base_from_board = truth.poses.get(pose)?.base_from_board.to_pose().ok()?;
    let lidar_from_board = base_from_lidar.inverse() * base_from_board;
    let board = &truth.board;
    // Intersect a board-frame segment a-b with the plane z = 0 of the LiDAR.
    let cross = |a: Point3<f64>, b: Point3<f64>| -> Option<(Point2<f64>, f64)> {
        let (pa, pb) = (lidar_from_board * a, lidar_from_board * b);
        let t = pa.z / (pa.z - pb.z);
        if !t.is_finite() {
            return None;
        }
        let p = pa + (pb - pa) * t;
        Some((Point2::new(p.x, p.y), a.z + (b.z - a.z) * t))
    };
    let (apex, z_fold) = cross(Point3::origin(), Point3::new(0.0, 0.0, board.fold_height_m))?;
    let corners = board.wing_corners();
    let mut ends = [Point2::origin(); 2];
    let mut z = [z_fold, 0.0, 0.0];
    for wing in Wing::BOTH {
        let (e, ze) = cross(
            board.board_point(wing, &corners[1]),
            board.board_point(wing, &corners[2]),
        )?;
        ends[wing.index()] = e;
        z[1 + wing.index()] = ze;
    }
    Some((apex, ends, z))
}
