//! Single-shot checkerboard scenes for 3D LiDAR to camera calibration, and checkerboard views
//! for camera intrinsics, with their ground truth.
//!
//! The scene: a room with furniture, a printed checkerboard (default 10 x 7 squares of 50 mm,
//! 30 mm light margin) on a pole stand 2-3 m ahead, optionally a pole in front hiding about
//! 30% of its area, or the board slid to the edge of the camera's view (20-40% of its corners
//! outside). The rig: a 1920x1200 camera with
//! distortion and a 3D LiDAR a few centimetres away, both with a random error of up to 2
//! degrees and 2 cm about their nominal mounting, so the extrinsic is unknown to the solver.
//!
//! Frames: the world is `base_link`; the board frame is that of [`crate::checkerboard`]
//! (corner (i, j) at (i s, j s, 0), z pointing away from the viewer).
//!
//! Not for: V-board sessions (see [`crate::sim::vboard`]).

use std::path::Path;

use image::RgbImage;
use nalgebra::{Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::camera::{Intrinsics, LensModel, PinholeCamera};
use crate::geometry::{Pose3, PoseRecord};
use crate::lidar3d::{Lidar3dModel, SphericalProjection};
use crate::pointcloud::PointCloud;
use crate::rig::{CameraSpec, CheckerboardSpec, Lidar3dSpec, Rig};
use crate::sim::camera::{CameraProfile, RenderOptions, render};
use crate::sim::lidar3d::{simulate_cloud, small_rotation};
use crate::sim::{Material, Scene};

/// Options of a simulated single shot.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckerboardSimConfig {
    pub model: Lidar3dModel,
    /// Seed of the rig (the sensors' true mounting) and, for shot 0, of the scene.
    pub seed: u64,
    /// Shot number: shots of one seed share the rig, with the board elsewhere each time, so
    /// several of them calibrate one extrinsic jointly. Default 0.
    pub shot: u64,
    /// LiDAR integration time, seconds (frames merged). Default 1.
    pub duration_s: f64,
    /// Put a pole in front of the board hiding about 30% of it.
    pub occluded: bool,
    /// Slide the board past the edge of the camera's view, 20-40% of its corners outside: up
    /// for the Avia (whose field is taller than the camera's), sideways for a spinning LiDAR.
    pub at_border: bool,
    pub board: CheckerboardSpec,
    /// Camera noise, 8-bit grey levels. Default 2.
    pub image_noise_sigma: f64,
    /// Camera supersampling per pixel side. Default 4.
    pub samples_per_side: usize,
    /// What the camera does after the lens. Default realistic.
    pub camera_profile: CameraProfile,
    /// Range of the board's distance from the camera, metres. Default 2 to 3.
    pub distance_m: (f64, f64),
    /// The camera's lens, when `camera` is not given ([`checkerboard_camera_with`]). Default
    /// plumb_bob, [`checkerboard_camera`].
    pub lens: LensModel,
    /// Another camera instead of [`checkerboard_camera`] at its random pose: its model,
    /// its true pose and its nominal pose on the base (to compare calibrations of one camera).
    pub camera: Option<(PinholeCamera, Pose3, Pose3)>,
    /// The 3D LiDAR's nominal mounting (default 10 cm ahead of the axle, 90 cm up); the true
    /// one is up to 2 cm and 2 degrees off it.
    pub lidar_nominal: Option<Pose3>,
    /// The board's turn about its normal, degrees: its size drawn from this range, its sign
    /// at random. Default (`None`) up to 9.7 either way; a board for a sparse LiDAR is turned
    /// 20 to 45 so that its rings cut every edge of the panel.
    pub roll_deg: Option<(f64, f64)>,
    /// Place the board anew until no furniture hides any part of it from either sensor.
    /// Default false (the recorded figures' shots).
    pub clear_view: bool,
}

impl CheckerboardSimConfig {
    pub fn new(model: Lidar3dModel, seed: u64) -> Self {
        CheckerboardSimConfig {
            model,
            seed,
            shot: 0,
            duration_s: 1.0,
            occluded: false,
            at_border: false,
            board: CheckerboardSpec::default(),
            image_noise_sigma: 2.0,
            samples_per_side: 4,
            camera_profile: CameraProfile::Realistic,
            distance_m: (2.0, 3.0),
            lens: LensModel::PlumbBob,
            camera: None,
            lidar_nominal: None,
            roll_deg: None,
            clear_view: false,
        }
    }

    /// A session for a sparse spinning LiDAR as users shoot it: a 6 x 8 inner-corner board of
    /// 100 mm squares (20 mm printed margin) on a 1000 x 800 mm panel, the print 10 mm off
    /// the panel's centre, 2.5 to 6 m away, turned 20 to 45 degrees about its normal.
    pub fn panel_session(model: Lidar3dModel, seed: u64) -> Self {
        let mut c = Self::new(model, seed);
        c.board = CheckerboardSpec {
            inner_cols: 8,
            inner_rows: 6,
            square_m: 0.1,
            margin_m: 0.02,
            board_width_m: Some(1.0),
            board_height_m: Some(0.8),
            pattern_offset_m: [0.01, 0.0],
        };
        c.distance_m = (2.5, 6.0);
        c.roll_deg = Some((20.0, 45.0));
        c.clear_view = true;
        c
    }
}

/// One board corner's truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthCorner {
    /// Board indices: corner (i, j) is at (i s, j s) on the board.
    pub i: usize,
    pub j: usize,
    /// Position in the LiDAR frame, metres.
    pub lidar_xyz: [f64; 3],
    /// Position in the camera image (distorted pixels).
    pub camera_px: [f64; 2],
    /// Whether the camera sees the corner and the four squares around it (in the image, not
    /// hidden by the occluder).
    pub camera_visible: bool,
    /// The same for the LiDAR (inside its field of view, not hidden).
    pub lidar_visible: bool,
}

/// Everything known about a simulated shot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckerboardTruth {
    pub model: Lidar3dModel,
    pub seed: u64,
    #[serde(default)]
    pub shot: u64,
    pub occluded: bool,
    pub at_border: bool,
    pub board: CheckerboardSpec,
    pub camera_from_lidar: PoseRecord,
    pub base_from_camera: PoseRecord,
    pub base_from_lidar: PoseRecord,
    pub base_from_board: PoseRecord,
    pub intrinsics: Intrinsics,
    #[serde(rename = "corner")]
    pub corners: Vec<TruthCorner>,
}

impl CheckerboardTruth {
    pub fn camera_from_lidar(&self) -> Pose3 {
        self.camera_from_lidar.to_pose().expect("written unit")
    }

    /// Reads `truth.toml`.
    pub fn load(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
    }
}

/// A simulated shot: the rig (extrinsic unknown), the camera image, the cloud, the truth.
#[derive(Debug, Clone)]
pub struct CheckerboardShot {
    pub rig: Rig,
    pub image: RgbImage,
    pub cloud: PointCloud,
    pub truth: CheckerboardTruth,
    /// The scene, for held-out checks against truth.
    pub scene: Scene,
}

/// The camera of the checkerboard rig: 1920x1200, about 78 degrees across, with distortion.
pub fn checkerboard_camera() -> PinholeCamera {
    PinholeCamera::new(
        1920,
        1200,
        Intrinsics::plumb_bob(
            1185.0,
            1185.0,
            962.3,
            597.8,
            [-0.12, 0.05, 0.0005, -0.0003, 0.0],
        ),
    )
}

/// A 1920x1200 camera of each lens model: plumb_bob is [`checkerboard_camera`]; the
/// rational-polynomial lens has the same K and a stronger barrel; the equidistant one is a
/// fisheye about 150 degrees across the diagonal (f 640 px, Kannala-Brandt coefficients of
/// the size calibrated wide-angle lenses show).
pub fn checkerboard_camera_with(lens: LensModel) -> PinholeCamera {
    let cam = checkerboard_camera();
    let i = &cam.intrinsics;
    let (f, d): (f64, &[f64]) = match lens {
        LensModel::PlumbBob => return cam,
        LensModel::RationalPolynomial => (
            i.fx,
            &[-0.35, 0.12, 0.0005, -0.0003, -0.01, -0.2, 0.05, 0.002],
        ),
        LensModel::Equidistant => (640.0, &[-0.013, 0.0031, -0.0012, 0.0002]),
    };
    let intrinsics = Intrinsics::with_model(f, f, i.cx, i.cy, lens, d)
        .expect("the coefficients above fit their models");
    PinholeCamera::new(cam.width, cam.height, intrinsics)
}

/// Camera looking along base +x (optical z forward, x right, y down).
fn forward_camera_rotation() -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
        0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
    )))
}

/// The board facing the rig: board x to the viewer's right (base -y), y down (base -z), z
/// away (base +x).
fn facing_board_rotation() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
        0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
    ))
}

fn nominal_lidar() -> Pose3 {
    Pose3::from_parts(
        Translation3::new(0.10, 0.0, 0.90),
        UnitQuaternion::identity(),
    )
}

fn nominal_camera() -> Pose3 {
    Pose3::from_parts(
        Translation3::new(0.12, -0.08, 0.84),
        forward_camera_rotation(),
    )
}

fn perturbed(nominal: &Pose3, rng: &mut impl Rng) -> Pose3 {
    let dt = Vector3::new(
        rng.random_range(-0.02..0.02),
        rng.random_range(-0.02..0.02),
        rng.random_range(-0.02..0.02),
    );
    let dr = small_rotation(2f64.to_radians(), rng);
    Pose3::from_parts(
        Translation3::from(nominal.translation.vector + dt),
        UnitQuaternion::from_rotation_matrix(&dr) * nominal.rotation,
    )
}

/// The room with some furniture around the board's area; its far wall at `far_wall_x`
/// (5.5 m, or beyond the farthest board).
fn room(far_wall_x: f64, rng: &mut impl Rng) -> Scene {
    let mut s = Scene::bare_room(-2.5, far_wall_x, -3.5, 3.5);
    let cabinet = s.add_material(Material::plain([0.35, 0.25, 0.18], 0.35));
    let carton = s.add_material(Material::plain([0.6, 0.5, 0.35], 0.55));
    let grey = s.add_material(Material::plain([0.3, 0.32, 0.35], 0.25));
    s.add_box(
        Point3::new(rng.random_range(3.5..4.5), rng.random_range(1.2..2.5), 0.0),
        Vector3::new(0.6, 1.0, 1.6),
        rng.random_range(-0.3..0.3),
        cabinet,
    );
    s.add_box(
        Point3::new(
            rng.random_range(2.0..3.5),
            rng.random_range(-2.4..-1.2),
            0.0,
        ),
        Vector3::new(0.5, 0.4, 0.45),
        rng.random_range(-0.6..0.6),
        carton,
    );
    s.add_box(
        Point3::new(rng.random_range(4.5..5.2), rng.random_range(-1.5..0.5), 0.0),
        Vector3::new(0.4, 0.8, 0.75),
        0.0,
        grey,
    );
    s
}

/// The board's dark squares: matte black print, low LiDAR reflectivity.
const DARK_ALBEDO: [f64; 3] = [0.06, 0.06, 0.065];
const DARK_REFLECTIVITY: f64 = 0.06;

fn light_material() -> Material {
    Material::plain([0.86, 0.86, 0.84], 0.85)
}

/// Board pose: centre 2-3 m ahead of the camera, turned by up to 30 degrees about the
/// vertical, 15 about the horizontal and 10 about its normal.
fn board_pose(
    board: &CheckerboardSpec,
    camera: &Pose3,
    distance_m: (f64, f64),
    roll_deg: Option<(f64, f64)>,
    rng: &mut impl Rng,
) -> Pose3 {
    let d = rng.random_range(distance_m.0..distance_m.1);
    let centre = Point3::new(
        camera.translation.x + d,
        camera.translation.y + rng.random_range(-0.12..0.12) * d,
        (camera.translation.z + rng.random_range(-0.08..0.08) * d).max(0.45),
    );
    let yaw = Rotation3::from_axis_angle(&Vector3::z_axis(), rng.random_range(-0.52..0.52));
    let pitch = Rotation3::from_axis_angle(&Vector3::y_axis(), rng.random_range(-0.26..0.26));
    let roll_rad = match roll_deg {
        None => rng.random_range(-0.17..0.17),
        Some((lo, hi)) => {
            let size = if hi > lo {
                rng.random_range(lo..hi)
            } else {
                lo
            };
            let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
            sign * size.to_radians()
        }
    };
    let roll = Rotation3::from_axis_angle(&Vector3::x_axis(), roll_rad);
    let r = yaw * pitch * roll * facing_board_rotation();
    let s = board.square_m;
    let local_centre = Vector3::new(
        (board.inner_cols - 1) as f64 * s / 2.0,
        (board.inner_rows - 1) as f64 * s / 2.0,
        0.0,
    );
    Pose3::from_parts(
        Translation3::from(centre.coords - r * local_centre),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// The board's outer corners (the panel's, or the print's margin), in board coordinates.
fn outline(board: &CheckerboardSpec) -> [Point3<f64>; 4] {
    let [x0, y0, x1, y1] = board.panel_outline();
    [
        Point3::new(x0, y0, 0.0),
        Point3::new(x1, y0, 0.0),
        Point3::new(x1, y1, 0.0),
        Point3::new(x0, y1, 0.0),
    ]
}

/// Whether a direction from the LiDAR is inside its field of view.
pub fn in_lidar_view(model: Lidar3dModel, dir: &Vector3<f64>) -> bool {
    let az = dir.y.atan2(dir.x);
    let el = dir.z.atan2(dir.x.hypot(dir.y));
    match model {
        Lidar3dModel::Avia => {
            (az / 35.2f64.to_radians()).powi(2) + (el / 38.6f64.to_radians()).powi(2) < 0.98
        }
        _ => {
            let (lo, hi) = model.elevation_range_deg();
            (lo.to_radians()..hi.to_radians()).contains(&el)
        }
    }
}

/// Whether `p` (world) and its neighbourhood on the board are seen unobstructed from `eye`.
fn sees(scene: &Scene, board_polygon: usize, eye: &Point3<f64>, points: &[Point3<f64>]) -> bool {
    points.iter().all(|p| {
        let dir = p - eye;
        scene
            .cast(eye, &dir)
            .is_some_and(|h| h.polygon == board_polygon && (h.distance - 1.0).abs() < 1e-6)
    })
}

/// Simulates one shot.
pub fn simulate_checkerboard(config: &CheckerboardSimConfig) -> CheckerboardShot {
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let (cam, base_from_camera, camera_nominal) = match config.camera {
        Some(c) => c,
        None => (
            checkerboard_camera_with(config.lens),
            perturbed(&nominal_camera(), &mut rng),
            nominal_camera(),
        ),
    };
    let lidar_nominal = config.lidar_nominal.unwrap_or_else(nominal_lidar);
    let base_from_lidar = perturbed(&lidar_nominal, &mut rng);
    if config.shot > 0 {
        // The same rig, a new scene.
        rng = ChaCha8Rng::seed_from_u64(
            config.seed ^ config.shot.wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
    }
    let board = config.board;
    let projection = config.model.default_projection();
    let camera_from_base = base_from_camera.inverse();
    let lidar_from_base = base_from_lidar.inverse();
    // Board pose: retried until the whole board is in both views (or, at the border, until
    // 20-40% of its corners leave one of the views).
    let (base_from_board, mut scene, board_polygon) = loop {
        let base_from_board = loop {
            let mut pose = board_pose(
                &board,
                &base_from_camera,
                config.distance_m,
                config.roll_deg,
                &mut rng,
            );
            let in_views = |pose: &Pose3| -> (bool, f64) {
                let all_in = outline(&board).iter().all(|c| {
                    // The panel stays clear of the floor.
                    if (pose * c).z < 0.1 {
                        return false;
                    }
                    let pc = camera_from_base * (pose * c);
                    let pl = lidar_from_base * (pose * c);
                    cam.project(&pc).is_some_and(|uv| cam.contains(&uv, 20.0))
                        && in_lidar_view(config.model, &pl.coords)
                        && projection.pixel_of(&pl.coords).is_some()
                });
                let n = board.inner_cols * board.inner_rows;
                let (mut out_cam, mut out_lidar) = (0, 0);
                for k in 0..n {
                    let c = Point3::new(
                        (k % board.inner_cols) as f64 * board.square_m,
                        (k / board.inner_cols) as f64 * board.square_m,
                        0.0,
                    );
                    let pc = camera_from_base * (pose * c);
                    let pl = lidar_from_base * (pose * c);
                    if !cam.project(&pc).is_some_and(|uv| cam.contains(&uv, 0.0)) {
                        out_cam += 1;
                    }
                    if !(in_lidar_view(config.model, &pl.coords)
                        && projection.pixel_of(&pl.coords).is_some())
                    {
                        out_lidar += 1;
                    }
                }
                let outside = out_cam.max(out_lidar);
                (all_in, outside as f64 / n as f64)
            };
            if config.at_border {
                // Slide until 20-40% of the corners are out of one view.
                let mut placed = None;
                for step in 0..400 {
                    let mut p = pose;
                    match config.model {
                        Lidar3dModel::Avia => p.translation.vector.z += step as f64 * 0.01,
                        _ => p.translation.vector.y += step as f64 * 0.01,
                    }
                    let (_, out) = in_views(&p);
                    if out >= 0.2 {
                        if out <= 0.4 {
                            placed = Some(p);
                        }
                        break;
                    }
                }
                if let Some(p) = placed {
                    break p;
                }
                continue;
            }
            if in_views(&pose).0 {
                pose.translation.vector.z = pose.translation.vector.z.max(0.0);
                break pose;
            }
        };

        // The far wall 1.5 m behind the farthest board (a board never stands in it).
        let far_wall = (config.distance_m.1 + 1.5).max(5.5);
        let mut scene = room(far_wall, &mut rng);
        let board_material = scene.add_checkerboard(
            &base_from_board,
            board.inner_cols,
            board.inner_rows,
            board.square_m,
            board.panel_outline(),
            light_material(),
            DARK_ALBEDO,
            DARK_REFLECTIVITY,
        );
        let board_polygon = scene.polygons.len() - 1;
        debug_assert_eq!(scene.polygons[board_polygon].material, board_material);
        // With a clear view asked for, furniture in front of the board sends it elsewhere.
        let hidden = config.clear_view && {
            let centre = outline(&board)
                .iter()
                .fold(Vector3::zeros(), |a, c| a + c.coords)
                / 4.0;
            let probes: Vec<Point3<f64>> = outline(&board)
                .iter()
                .map(|c| base_from_board * Point3::from(centre + (c.coords - centre) * 0.95))
                .chain([base_from_board * Point3::from(centre)])
                .collect();
            [&base_from_camera, &base_from_lidar].iter().any(|eye| {
                !sees(
                    &scene,
                    board_polygon,
                    &Point3::from(eye.translation.vector),
                    &probes,
                )
            })
        };
        if !hidden {
            break (base_from_board, scene, board_polygon);
        }
    };
    // The stand: a pole behind the board's centre down to a foot on the floor, far enough
    // behind that a board pitched 15 degrees forward does not meet it (a large turned panel
    // reaches further down than a small print).
    let stand = scene.add_material(Material::plain([0.2, 0.2, 0.22], 0.3));
    let pattern_centre = Point3::new(
        (board.inner_cols - 1) as f64 * board.square_m / 2.0,
        (board.inner_rows - 1) as f64 * board.square_m / 2.0,
        0.0,
    );
    let reach_down = outline(&board)
        .iter()
        .map(|c| (base_from_board * pattern_centre).z - (base_from_board * c).z)
        .fold(0.0, f64::max);
    // A panel's stand clamps to its back further behind (a print's pole stays at 10 cm).
    let behind = if board.has_panel() {
        0.12 + 0.27 * reach_down
    } else {
        (0.03 + 0.27 * reach_down).max(0.10)
    };
    let centre = base_from_board * (pattern_centre + Vector3::new(0.0, 0.0, behind));
    scene.add_box(
        Point3::new(centre.x, centre.y, 0.0),
        Vector3::new(0.04, 0.04, centre.z),
        0.0,
        stand,
    );
    scene.add_box(
        Point3::new(centre.x, centre.y, 0.0),
        Vector3::new(0.4, 0.4, 0.03),
        0.3,
        stand,
    );
    if config.occluded {
        // A 10 cm pole at 60% of the way to the board, on the line of sight to column 1.5:
        // it hides a strip about 30% of the board's width, top to bottom.
        let target = base_from_board
            * Point3::new(
                1.5 * board.square_m,
                (board.inner_rows - 1) as f64 * board.square_m / 2.0,
                0.0,
            );
        let eye = Point3::from(base_from_camera.translation.vector);
        let at = eye + (target - eye) * 0.6;
        let occluder = scene.add_material(Material::plain([0.55, 0.2, 0.15], 0.5));
        let yaw = (target.y - eye.y).atan2(target.x - eye.x);
        scene.add_box(
            Point3::new(at.x, at.y, 0.0),
            Vector3::new(0.1, 0.1, 2.0),
            yaw,
            occluder,
        );
    }

    // The image draws from its own generator, so that the camera profile (whose renders draw
    // different amounts) leaves the cloud's noise as it is: a shot's error depends much on
    // that draw, and profiles are compared on the same clouds.
    let mut image_rng = ChaCha8Rng::seed_from_u64(rng.random());
    let image = render(
        &scene,
        &cam,
        &base_from_camera,
        &RenderOptions {
            samples_per_side: config.samples_per_side,
            noise_sigma: config.image_noise_sigma,
            gain: 1.0,
            profile: config.camera_profile,
            adaptive: true,
        },
        &mut image_rng,
    );
    let cloud = simulate_cloud(
        &scene,
        &base_from_lidar,
        config.model,
        config.duration_s,
        &mut rng,
    );

    let camera_from_lidar = camera_from_base * base_from_lidar;
    let eye_cam = Point3::from(base_from_camera.translation.vector);
    let eye_lidar = Point3::from(base_from_lidar.translation.vector);
    let s = board.square_m;
    let corners = (0..board.inner_rows)
        .flat_map(|j| (0..board.inner_cols).map(move |i| (i, j)))
        .map(|(i, j)| {
            let local = Point3::new(i as f64 * s, j as f64 * s, 0.0);
            let around: Vec<Point3<f64>> = [(0.0, 0.0), (0.3, 0.3), (-0.3, 0.3), (0.3, -0.3)]
                .iter()
                .chain(&[(-0.3, -0.3)])
                .map(|(dx, dy)| base_from_board * (local + Vector3::new(dx * s, dy * s, 0.0)))
                .collect();
            let world = base_from_board * local;
            let pc = camera_from_base * world;
            let pl = lidar_from_base * world;
            let uv = cam.project(&pc);
            let camera_visible = around.iter().all(|p| {
                cam.project(&(camera_from_base * p))
                    .is_some_and(|uv| cam.contains(&uv, 2.0))
            }) && sees(&scene, board_polygon, &eye_cam, &around);
            let lidar_visible = around.iter().all(|p| {
                let q = lidar_from_base * p;
                in_lidar_view(config.model, &q.coords) && projection.pixel_of(&q.coords).is_some()
            }) && sees(&scene, board_polygon, &eye_lidar, &around);
            let uv = uv.unwrap_or(Point2::new(f64::NAN, f64::NAN));
            TruthCorner {
                i,
                j,
                lidar_xyz: [pl.x, pl.y, pl.z],
                camera_px: [uv.x, uv.y],
                camera_visible,
                lidar_visible,
            }
        })
        .collect();

    let truth = CheckerboardTruth {
        model: config.model,
        seed: config.seed,
        shot: config.shot,
        occluded: config.occluded,
        at_border: config.at_border,
        board,
        camera_from_lidar: PoseRecord::from(&camera_from_lidar),
        base_from_camera: PoseRecord::from(&base_from_camera),
        base_from_lidar: PoseRecord::from(&base_from_lidar),
        base_from_board: PoseRecord::from(&base_from_board),
        intrinsics: cam.intrinsics,
        corners,
    };
    let rig = Rig {
        name: "checkerboard-sim".into(),
        base: None,
        lidars: Vec::new(),
        cameras: vec![CameraSpec {
            name: "camera".into(),
            frame_id: Some("camera_optical_frame".into()),
            width: cam.width,
            height: cam.height,
            intrinsics: Some(cam.intrinsics),
            intrinsics_file: None,
            tone_curve: Some(config.camera_profile.tone_curve()),
            base_from_camera: PoseRecord::from(&camera_nominal),
            source: None,
            fps: None,
            latency_s: None,
            topic: None,
        }],
        lidar3d: Some(Lidar3dSpec {
            name: "lidar3d".into(),
            model: config.model,
            frame_id: None,
            base_from_lidar: Some(PoseRecord::from(&lidar_nominal)),
            topic: None,
            calibration: None,
        }),
        vboard: None,
        checkerboard: Some(board),
    };
    CheckerboardShot {
        rig,
        image,
        cloud,
        truth,
        scene,
    }
}

/// Writes a shot as `DIR/cloud.pcd`, `DIR/image.png`, `DIR/rig.toml`, `DIR/truth.toml`, and
/// `DIR/intensity.png` (the LiDAR intensity image, for looking at).
pub fn write_shot(shot: &CheckerboardShot, dir: &Path) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    crate::pointcloud::write_cloud(&dir.join("cloud.pcd"), &shot.cloud)
        .map_err(|e| e.to_string())?;
    let image_path = dir.join("image.png");
    crate::output_file::save_image(&shot.image, &image_path)
        .map_err(|e| format!("cannot write {}: {e}", image_path.display()))?;
    shot.rig
        .save(
            &dir.join("rig.toml"),
            "Simulated checkerboard rig (lidarcam sim checkerboard). The 3D LiDAR's extrinsic\nis unknown: calibrate it with `lidarcam calibrate checkerboard`.",
        )
        .map_err(|e| e.to_string())?;
    let truth = toml::to_string(&shot.truth).map_err(|e| e.to_string())?;
    let truth_path = dir.join("truth.toml");
    crate::output_file::write_atomic(
        &truth_path,
        format!("# Ground truth of a simulated checkerboard shot.\n\n{truth}"),
    )
    .map_err(|e| format!("cannot write {}: {e}", truth_path.display()))?;
    let projection: SphericalProjection = shot.truth.model.default_projection();
    let intensity = crate::lidar3d::intensity_image(&shot.cloud, &projection);
    let grey = image::ImageBuffer::from_fn(projection.width, projection.height, |x, y| {
        image::Luma([(intensity.image.get_pixel(x, y)[0] * 255.0).round() as u8])
    });
    let path = dir.join("intensity.png");
    crate::output_file::save_image(&grey, &path)
        .map_err(|e| format!("cannot write {}: {e}", path.display()))
}

/// What real photos add to `sim intrinsics` views (see [`crate::sim::photo`]). The default
/// adds no glare, hands or JPEG to the realistic camera's renders; photo-like sets are asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct PhotoOptions {
    /// A specular highlight over part of the board in every view (`--glare`).
    #[serde(default)]
    pub glare: bool,
    /// JPEG round trip at this quality, 1-100 (`--jpeg-quality Q`); the images are still
    /// written as PNG, holding the decoded JPEG's pixels.
    #[serde(default)]
    pub jpeg_quality: Option<u8>,
    /// Two hands holding the board by its edges in every view (`--hands`).
    #[serde(default)]
    pub hands: bool,
    /// What the camera does after the lens (`--camera`). Default realistic; a truth file
    /// without it was rendered linear.
    #[serde(default = "linear_camera")]
    pub camera: CameraProfile,
}

fn linear_camera() -> CameraProfile {
    CameraProfile::Linear
}

impl PhotoOptions {
    fn any(&self) -> bool {
        self.glare || self.hands || self.jpeg_quality.is_some()
    }
}

/// The truth of `sim intrinsics`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IntrinsicsTruth {
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
    pub board: CheckerboardSpec,
    /// The photo effects the views were rendered with.
    #[serde(default)]
    pub photo: PhotoOptions,
    #[serde(rename = "view")]
    pub views: Vec<IntrinsicsViewTruth>,
}

/// One view of `sim intrinsics`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IntrinsicsViewTruth {
    pub image: String,
    pub camera_from_board: PoseRecord,
}

/// Renders `views` images of the default board held in front of [`checkerboard_camera`] at
/// 0.6-1.3 m, tilted by 20-43 degrees, spread over the image (corners included, where the
/// distortion shows most). Close, tilted views are what pins the focal length down: at 1-3 m
/// this small board leaves about 0.3% of spread in f from 10 views.
pub fn simulate_intrinsics_views(views: usize, seed: u64) -> (Vec<RgbImage>, IntrinsicsTruth) {
    simulate_intrinsics_views_with(views, seed, &PhotoOptions::default(), LensModel::PlumbBob)
        .expect("no JPEG round trip, nothing to fail")
}

/// [`simulate_intrinsics_views`] with photo effects. The effects draw from their own RNG, so
/// a seed gives the same board poses with and without them. Fails only if the in-memory JPEG
/// round trip does.
pub fn simulate_intrinsics_views_with(
    views: usize,
    seed: u64,
    photo: &PhotoOptions,
    lens: LensModel,
) -> Result<(Vec<RgbImage>, IntrinsicsTruth), String> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut photo_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7068_6f74_6f5f_6678);
    let cam = checkerboard_camera_with(lens);
    let board = CheckerboardSpec::default();
    let base_from_camera = nominal_camera();
    let s = board.square_m;
    let local_centre = Vector3::new(
        (board.inner_cols - 1) as f64 * s / 2.0,
        (board.inner_rows - 1) as f64 * s / 2.0,
        0.0,
    );
    let mut images = Vec::with_capacity(views);
    let mut truths = Vec::with_capacity(views);
    for k in 0..views {
        let camera_from_board = loop {
            let target = Point2::new(
                rng.random_range(0.15..0.85) * cam.width as f64,
                rng.random_range(0.15..0.85) * cam.height as f64,
            );
            let Some(ray) = cam.ray(&target) else {
                continue;
            };
            let d = rng.random_range(0.6..1.3);
            let centre = Point3::from(ray.into_inner() * d);
            // Face the camera, then tilt about a random in-plane axis and spin.
            let axis_angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let axis = nalgebra::Unit::new_normalize(Vector3::new(
                axis_angle.cos(),
                axis_angle.sin(),
                0.0,
            ));
            let tilt = Rotation3::from_axis_angle(&axis, rng.random_range(0.35..0.75));
            let spin = Rotation3::from_axis_angle(&Vector3::z_axis(), rng.random_range(-0.3..0.3));
            let r = tilt * spin;
            let pose = Pose3::from_parts(
                Translation3::from(centre.coords - r * local_centre),
                UnitQuaternion::from_rotation_matrix(&r),
            );
            let visible = outline(&board).iter().all(|c| {
                let p = pose * c;
                p.z > 0.3 && cam.project(&p).is_some_and(|uv| cam.contains(&uv, 10.0))
            });
            if visible {
                break pose;
            }
        };
        let mut scene = Scene::bare_room(-2.5, 5.5, -3.5, 3.5);
        let base_from_board = base_from_camera * camera_from_board;
        scene.add_checkerboard(
            &base_from_board,
            board.inner_cols,
            board.inner_rows,
            s,
            board.print_outline(),
            light_material(),
            DARK_ALBEDO,
            DARK_REFLECTIVITY,
        );
        let options = RenderOptions {
            samples_per_side: 4,
            noise_sigma: 2.0,
            gain: rng.random_range(0.85..1.1),
            profile: photo.camera,
            adaptive: true,
        };
        let mut img = render(&scene, &cam, &base_from_camera, &options, &mut rng);
        if photo.any() {
            img = photo_effects(img, &cam, &camera_from_board, &board, photo, &mut photo_rng)?;
        }
        images.push(img);
        truths.push(IntrinsicsViewTruth {
            image: format!("images/{k:02}.png"),
            camera_from_board: PoseRecord::from(&camera_from_board),
        });
    }
    let truth = IntrinsicsTruth {
        seed,
        width: cam.width,
        height: cam.height,
        intrinsics: cam.intrinsics,
        board,
        photo: *photo,
        views: truths,
    };
    Ok((images, truth))
}

/// Glare over the board, two hands at its edges (a finger 18 mm wide, the thumb 3-11 cm past
/// the edge: past 8 cm it covers the outer squares of a corner), then the JPEG round trip.
fn photo_effects(
    mut img: RgbImage,
    cam: &PinholeCamera,
    camera_from_board: &Pose3,
    board: &CheckerboardSpec,
    photo: &PhotoOptions,
    rng: &mut ChaCha8Rng,
) -> Result<RgbImage, String> {
    use crate::sim::photo::{Glare, Hand, apply_rgb, jpeg_round_trip_rgb};
    let px = |x: f64, y: f64| {
        cam.project(&(camera_from_board * Point3::new(x, y, 0.0)))
            .map(|p| nalgebra::Vector2::new(p.x, p.y))
    };
    let o = outline(board);
    let quad = o.map(|c| px(c.x, c.y).unwrap_or_else(nalgebra::Vector2::zeros));
    let s = board.square_m;
    let (ci, cj) = (
        (board.inner_cols / 2) as f64 * s,
        (board.inner_rows / 2) as f64 * s,
    );
    let square_px = match (px(ci, cj), px(ci + s, cj), px(ci, cj + s)) {
        (Some(a), Some(b), Some(c)) => (b - a).norm().min((c - a).norm()),
        _ => 20.0,
    };
    // The board's outline in the image, densely (lens distortion bends its sides).
    let mut ring = Vec::new();
    for k in 0..4 {
        let (a, b) = (o[k], o[(k + 1) % 4]);
        for t in 0..32 {
            let q = a + (b - a) * (t as f64 / 32.0);
            ring.extend(px(q.x, q.y));
        }
    }
    let on_board = |u: u32, v: u32| {
        let (x, y) = (u as f64, v as f64);
        let mut inside = false;
        for k in 0..ring.len() {
            let (a, b) = (ring[k], ring[(k + 1) % ring.len()]);
            if (a.y > y) != (b.y > y) && x < a.x + (y - a.y) / (b.y - a.y) * (b.x - a.x) {
                inside = !inside;
            }
        }
        inside
    };
    let glare = Glare::random_on(rng, &quad, square_px);
    let mut hands = Vec::new();
    let first_side = rng.random_range(0..4usize);
    for k in 0..2 {
        let t = rng.random_range(0.2..0.8);
        let side = (first_side + 2 * k) % 4;
        let (a, b) = (o[side], o[(side + 1) % 4]);
        let edge = a + (b - a) * t;
        let centre = (o[0].coords + o[2].coords) / 2.0;
        let inward = (centre - edge.coords).normalize();
        let reach_m = rng.random_range(0.03..0.11);
        let along = (b - a).normalize();
        if let (Some(e), Some(i), Some(f), Some(r)) = (
            px(edge.x, edge.y),
            px(edge.x + 0.01 * inward.x, edge.y + 0.01 * inward.y),
            px(edge.x + 0.018 * along.x, edge.y + 0.018 * along.y),
            px(edge.x + reach_m * inward.x, edge.y + reach_m * inward.y),
        ) {
            hands.push(Hand::gripping(
                rng,
                e,
                i - e,
                (f - e).norm(),
                (r - e).norm(),
            ));
        }
    }
    apply_rgb(
        &mut img,
        photo.glare.then_some(&glare),
        on_board,
        if photo.hands { &hands } else { &[] },
    );
    match photo.jpeg_quality {
        Some(q) => jpeg_round_trip_rgb(&img, q),
        None => Ok(img),
    }
}

/// Writes `DIR/images/NN.png` and `DIR/truth.toml`.
pub fn write_intrinsics_views(
    images: &[RgbImage],
    truth: &IntrinsicsTruth,
    dir: &Path,
) -> Result<(), String> {
    let images_dir = dir.join("images");
    std::fs::create_dir_all(&images_dir)
        .map_err(|e| format!("cannot create {}: {e}", images_dir.display()))?;
    for (img, view) in images.iter().zip(&truth.views) {
        let path = dir.join(&view.image);
        crate::output_file::save_image(img, &path)
            .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
    }
    let text = toml::to_string(truth).map_err(|e| e.to_string())?;
    let path = dir.join("truth.toml");
    crate::output_file::write_atomic(
        &path,
        format!("# Ground truth of simulated intrinsics views.\n\n{text}"),
    )
    .map_err(|e| format!("cannot write {}: {e}", path.display()))
}

/// Held-out check of an estimated extrinsic against the truth: the cloud's points away from
/// the board (more than 0.5 m from its centre, so not used by the fit), in the camera's
/// view, projected with the estimate and with the truth (true intrinsics both times). Returns
/// the mean and RMS pixel distance and the number of points (at most 20 000, evenly taken).
pub fn heldout_errors(
    truth: &CheckerboardTruth,
    cam: &PinholeCamera,
    cloud: &PointCloud,
    estimate: &Pose3,
) -> Option<(f64, f64, usize)> {
    let true_pose = truth.camera_from_lidar();
    let lidar_from_base = truth.base_from_lidar.to_pose().ok()?.inverse();
    let board_pose = truth.base_from_board.to_pose().ok()?;
    let b = &truth.board;
    let centre = lidar_from_base
        * (board_pose
            * Point3::new(
                (b.inner_cols - 1) as f64 * b.square_m / 2.0,
                (b.inner_rows - 1) as f64 * b.square_m / 2.0,
                0.0,
            ));
    let step = (cloud.len() / 40_000).max(1);
    let mut errors = Vec::new();
    for p in cloud.points.iter().step_by(step) {
        if (p - centre).norm() < 0.5 || !p.coords.iter().all(|v| v.is_finite()) {
            continue;
        }
        let (Some(a), Some(e)) = (cam.project(&(true_pose * p)), cam.project(&(estimate * p)))
        else {
            continue;
        };
        if cam.contains(&a, 0.0) {
            errors.push((a - e).norm());
        }
        if errors.len() >= 20_000 {
            break;
        }
    }
    if errors.is_empty() {
        return None;
    }
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    Some((
        mean,
        crate::geometry::rms(errors.iter().copied()),
        errors.len(),
    ))
}
