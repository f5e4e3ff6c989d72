//! Single-shot 3D LiDAR to camera calibration with a checkerboard (design.md section 7).
//!
//! Per shot: detect the board in the camera image; project the cloud to an intensity image
//! and detect the board there; place both grids on the board (a complete grid has one
//! placement; a partial one is placed by the square colours around it, else by the rig's
//! nominal extrinsic); fit the board plane to the points around the LiDAR grid (RANSAC, then
//! least squares); lift the LiDAR corners onto it along their rays; match them to the virtual
//! lattice of the camera's corners with a KD-tree (kiddo), marking the missing ones; then fit
//! the printed pattern to the board points' intensities and take every matched corner from
//! the fitted board ([`LidarCorners::Fitted`], the default) or keep the lifted detections
//! ([`LidarCorners::Lifted`], the paper's way). All shots then solve one EPnP + LM problem:
//! the LiDAR and the camera are rigidly mounted, so every shot constrains the same extrinsic.
//!
//! Not for: camera intrinsics (see [`crate::calib::intrinsics`]).

use std::collections::HashMap;

use image::{ImageBuffer, Luma, RgbImage};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, Point2, Point3};
use rand::SeedableRng;

use crate::calib::homography;
use crate::calib::pnp::{PnpError, refine_pose, reprojection_errors, solve_pnp};
use crate::camera::PinholeCamera;
use crate::checkerboard::{
    BoardSpec, DetectError, DetectOptions, Detection, Placement, detect_checkerboard,
};
use crate::geometry::{Pose3, rms, rotation_error_deg};
use crate::lidar3d::board::{
    BoardPoseFit, PatternFit, Plane, PlaneFrame, RayPoint, Rigid2, fit_board_pose, fit_pattern,
};
use crate::lidar3d::panel::{PanelError, PanelFit, fit_panel};
use crate::lidar3d::{FiringPattern, Lidar3dModel, SphericalProjection, intensity_image};
use crate::pointcloud::PointCloud;
use crate::rig::CheckerboardSpec;

/// A grey image with values in [0, 1].
pub type GrayF32 = ImageBuffer<Luma<f32>, Vec<f32>>;

/// Where the LiDAR's 3D corners come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum LidarCorners {
    /// From the printed pattern fitted to the board points' intensities (all points vote).
    Fitted,
    /// The corners detected in the intensity image, lifted onto the board plane one by one.
    Lifted,
    /// From the board's pose fitted to its panel's outline in the rings (no corner is seen in
    /// the LiDAR: for rings too sparse to resolve the squares, as a VLP-16's; see
    /// [`crate::lidar3d::panel`]). Needs the rig's nominal poses to know where to look.
    Panel,
}

/// How a grid was placed on the board.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PlacementCue {
    /// The grid is complete, or its seen edges leave one placement.
    Unique,
    /// The colours of the squares and margin around a partial grid.
    SquareColours,
    /// The rig's nominal extrinsic chose among equally good placements.
    NominalExtrinsic,
}

/// Options of the calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckerboardOptions {
    /// The intensity image's projection (default: the LiDAR model's).
    pub projection: SphericalProjection,
    pub lidar_corners: LidarCorners,
    /// A LiDAR corner matches a lattice point within this many squares. Default 0.3.
    pub match_tolerance_squares: f64,
    /// Seed of the plane RANSAC (results are deterministic).
    pub seed: u64,
    /// The LiDAR's firing pattern, for [`LidarCorners::Panel`] (its azimuth step and beams).
    pub firing: Option<FiringPattern>,
}

impl CheckerboardOptions {
    pub fn new(projection: SphericalProjection) -> Self {
        CheckerboardOptions {
            projection,
            lidar_corners: LidarCorners::Fitted,
            match_tolerance_squares: 0.3,
            seed: 7,
            firing: None,
        }
    }

    /// The options for a LiDAR model: its projection and firing pattern, and the panel's
    /// outline for a model whose rings cannot resolve the squares.
    pub fn for_model(model: Lidar3dModel) -> Self {
        let mut o = Self::new(model.default_projection());
        o.firing = model.firing();
        if model.sparse_rings() {
            o.lidar_corners = LidarCorners::Panel;
        }
        o
    }
}

/// Errors of the calibration; each says which shot and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum CheckerboardError {
    #[error("shot {shot}: no checkerboard in the camera image: {source}")]
    CameraDetection { shot: usize, source: DetectError },
    #[error("shot {shot}: no checkerboard in the LiDAR intensity image: {source}")]
    LidarDetection { shot: usize, source: DetectError },
    #[error(
        "shot {shot}: the {modality} grid fits no placement on a {cols}x{rows} board (wrong board size in the rig?)"
    )]
    NoPlacement {
        shot: usize,
        modality: &'static str,
        cols: usize,
        rows: usize,
    },
    #[error(
        "shot {shot}: the {modality} sees only part of the board and {count} placements fit it equally well; show the whole board, or give the rig nominal poses of both sensors"
    )]
    Ambiguous {
        shot: usize,
        modality: &'static str,
        count: usize,
    },
    #[error(
        "shot {shot}: only {points} cloud points near the board's place in the intensity image; no board plane"
    )]
    NoBoardPlane { shot: usize, points: usize },
    #[error(
        "shot {shot}: the board in the cloud has {measured_mm:.1} mm squares, the rig says {expected_mm:.1} mm"
    )]
    WrongSquareSize {
        shot: usize,
        measured_mm: f64,
        expected_mm: f64,
    },
    #[error(
        "{}only {matched} corners are matched between the camera and the LiDAR (at least 4 are needed)",
        shot.map(|s| format!("shot {s}: ")).unwrap_or_default()
    )]
    TooFewMatches { shot: Option<usize>, matched: usize },
    #[error("solving the pose: {0}")]
    Pnp(#[from] PnpError),
    #[error("shot {shot}: the board's panel in the cloud: {source}")]
    Panel { shot: usize, source: PanelError },
    #[error(
        "shot {shot}: the board is found by its panel near where the camera puts it, which needs the rig's nominal poses: give [lidar3d] base_from_lidar (and the camera's base_from_camera)"
    )]
    PanelNeedsNominal { shot: usize },
    #[error(
        "shot {shot}: --lidar-corners panel needs a spinning LiDAR model (its rings and azimuth step)"
    )]
    PanelNeedsRings { shot: usize },
    #[error(
        "shot {shot}: the best extrinsic found is {rotation_deg:.1} degrees and {translation_m:.2} m from the rig's nominal mounting; the board was probably misread (partial board?), or the nominal poses in the rig are wrong"
    )]
    FarFromNominal {
        shot: usize,
        rotation_deg: f64,
        translation_m: f64,
    },
}

/// One matched corner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    /// Board indices (i along the long side).
    pub board: (usize, usize),
    pub lidar_xyz: Point3<f64>,
    pub pixel: Point2<f64>,
}

/// What one shot yielded.
#[derive(Debug, Clone)]
pub struct ShotAnalysis {
    pub camera_corners: usize,
    pub lidar_corners: usize,
    /// Camera lattice points with a LiDAR corner detected at their place.
    pub matched: usize,
    /// The correspondences used in the fit: the matched corners, or with a fitted board pose
    /// every camera corner (the LiDAR side then comes from the rigid board's pose).
    pub correspondences: Vec<Correspondence>,
    /// Camera lattice points without a LiDAR corner detected.
    pub missing: Vec<(usize, usize)>,
    /// LiDAR corners that matched no lattice point (dropped).
    pub unmatched_lidar: usize,
    pub camera_cue: PlacementCue,
    pub lidar_cue: PlacementCue,
    pub plane: Plane,
    pub board_points: usize,
    /// Square size measured in the cloud, metres.
    pub measured_square_m: f64,
    pub pattern: Option<PatternFit>,
    /// The board's pose fitted to all its points (the fitted corners come from it).
    pub board_pose: Option<BoardPoseFit>,
    /// The board's pose from its panel ([`LidarCorners::Panel`]; the LiDAR then detects no
    /// corner: `lidar_corners` and `matched` are 0, `measured_square_m` is NaN).
    pub panel: Option<PanelFit>,
    /// The correspondences under the other placements of the camera's grid that its image
    /// cannot tell apart (a symmetric board); [`solve`] picks the one the other shots agree
    /// with.
    pub alternatives: Vec<Vec<Correspondence>>,
    pub lidar_method: LidarCorners,
}

fn board_spec(board: &CheckerboardSpec) -> BoardSpec {
    BoardSpec {
        inner_cols: board.inner_cols,
        inner_rows: board.inner_rows,
        square_m: board.square_m,
    }
}

/// Bilinear sample, `None` outside.
fn sample(image: &GrayF32, p: &Point2<f64>) -> Option<f64> {
    let (w, h) = (image.width() as f64, image.height() as f64);
    if !(p.x >= 0.0 && p.y >= 0.0 && p.x <= w - 1.0 && p.y <= h - 1.0) {
        return None;
    }
    let (x0, y0) = (p.x.floor() as u32, p.y.floor() as u32);
    let (x1, y1) = (
        (x0 + 1).min(image.width() - 1),
        (y0 + 1).min(image.height() - 1),
    );
    let (fx, fy) = (p.x - x0 as f64, p.y - y0 as f64);
    let g = |x, y| image.get_pixel(x, y)[0] as f64;
    Some(
        g(x0, y0) * (1.0 - fx) * (1.0 - fy)
            + g(x1, y0) * fx * (1.0 - fy)
            + g(x0, y1) * (1.0 - fx) * fy
            + g(x1, y1) * fx * fy,
    )
}

/// Board coordinates (metres) to pixels, fitted to a placed detection's corners.
fn board_homography(det: &Detection, placement: &Placement, square: f64) -> Option<Matrix3<f64>> {
    let (src, dst): (Vec<Point2<f64>>, Vec<Point2<f64>>) = det
        .corners
        .iter()
        .map(|c| {
            let (i, j) = placement.map(c.grid);
            (Point2::new(i as f64 * square, j as f64 * square), c.pixel)
        })
        .unzip();
    homography::dlt(&src, &dst).ok()
}

/// Scores placements of a partial grid by the colours the image shows where each placement
/// predicts squares and margin that the grid does not cover: +1 for every agreement, -1 for
/// every disagreement. Squares inside the detected grid agree equally for every placement
/// (they share the parity), so only the surroundings tell placements apart.
fn colour_scores(
    image: &GrayF32,
    det: &Detection,
    placements: &[Placement],
    board: &CheckerboardSpec,
) -> Vec<i64> {
    let s = board.square_m;
    let threshold = 0.5 * (det.light_level + det.dark_level);
    let (nc, nr) = (board.inner_cols as i32, board.inner_rows as i32);
    placements
        .iter()
        .map(|p| {
            let Some(h) = board_homography(det, p, s) else {
                return i64::MIN;
            };
            let covered: std::collections::HashSet<(i32, i32)> =
                det.corners.iter().map(|c| p.map(c.grid)).collect();
            // Mean of a few samples around a board point (robust to pixel noise).
            let look = |x: f64, y: f64, r: f64| -> Option<f64> {
                let mut acc = 0.0;
                for (dx, dy) in [(0.0, 0.0), (r, 0.0), (-r, 0.0), (0.0, r), (0.0, -r)] {
                    acc += sample(image, &homography::apply(&h, &Point2::new(x + dx, y + dy)))?;
                }
                Some(acc / 5.0)
            };
            let mut score = 0i64;
            let mut vote = |value: Option<f64>, dark: bool| {
                if let Some(v) = value {
                    score += if (v < threshold) == dark { 1 } else { -1 };
                }
            };
            for b in -1..nr {
                for a in -1..nc {
                    // A square inside the grid (all four corners detected) says nothing.
                    let inside = [(a, b), (a + 1, b), (a, b + 1), (a + 1, b + 1)]
                        .iter()
                        .all(|q| covered.contains(q));
                    if inside {
                        continue;
                    }
                    let (x, y) = ((a as f64 + 0.5) * s, (b as f64 + 0.5) * s);
                    vote(look(x, y, 0.2 * s), (a + b) % 2 == 0);
                }
            }
            // The margin is light all round.
            if board.margin_m >= 0.01 {
                let m = board.margin_m;
                let r = 0.2 * m;
                for a in -1..nc {
                    let x = (a as f64 + 0.5) * s;
                    vote(look(x, -s - 0.5 * m, r), false);
                    vote(look(x, nr as f64 * s + 0.5 * m, r), false);
                }
                for b in -1..nr {
                    let y = (b as f64 + 0.5) * s;
                    vote(look(-s - 0.5 * m, y, r), false);
                    vote(look(nc as f64 * s + 0.5 * m, y, r), false);
                }
            }
            score
        })
        .collect()
}

/// The placements of a detection, best first, and the cue that ordered them: one when it
/// is unique or the colours decide, all of the best-scoring ones otherwise.
fn rank_placements(
    image: &GrayF32,
    det: &Detection,
    board: &CheckerboardSpec,
) -> (Vec<Placement>, PlacementCue) {
    let candidates = det.placements(&board_spec(board));
    if candidates.len() <= 1 {
        return (candidates, PlacementCue::Unique);
    }
    let scores = colour_scores(image, det, &candidates, board);
    let mut order: Vec<usize> = (0..candidates.len()).collect();
    order.sort_by_key(|&k| std::cmp::Reverse(scores[k]));
    let best = scores[order[0]];
    let second = scores[order[1]];
    // A clear win: at least three more agreeing samples than the runner-up.
    if best >= second + 3 {
        (vec![candidates[order[0]]], PlacementCue::SquareColours)
    } else {
        let tied: Vec<Placement> = order
            .iter()
            .filter(|&&k| scores[k] + 3 > best)
            .map(|&k| candidates[k])
            .collect();
        (tied, PlacementCue::NominalExtrinsic)
    }
}

/// The LiDAR side of a shot under one placement.
struct LidarBoard {
    /// Board index -> 3D corner (fitted or lifted).
    corners: HashMap<(i32, i32), Point3<f64>>,
    /// Board index -> lifted detection, in board coordinates measured through the rigid fit
    /// (for the lattice matching).
    detected_board_xy: Vec<((i32, i32), Point2<f64>)>,
    plane: Plane,
    board_points: usize,
    measured_square_m: f64,
    pattern: Option<PatternFit>,
    pose_fit: Option<BoardPoseFit>,
}

#[allow(clippy::too_many_arguments)]
fn lidar_board(
    shot: usize,
    cloud: &PointCloud,
    det: &Detection,
    placement: &Placement,
    board: &CheckerboardSpec,
    projection: &SphericalProjection,
    method: LidarCorners,
    seed: u64,
) -> Result<LidarBoard, CheckerboardError> {
    let s = board.square_m;
    let h = board_homography(det, placement, s)
        .ok_or(CheckerboardError::NoBoardPlane { shot, points: 0 })?;
    let h_inv = h
        .try_inverse()
        .ok_or(CheckerboardError::NoBoardPlane { shot, points: 0 })?;
    // Points whose pixel lies within the detected grid grown by one square: surely board.
    let (mut i0, mut i1, mut j0, mut j1) = (i32::MAX, i32::MIN, i32::MAX, i32::MIN);
    for c in &det.corners {
        let (i, j) = placement.map(c.grid);
        (i0, i1, j0, j1) = (i0.min(i), i1.max(i), j0.min(j), j1.max(j));
    }
    let near_grid = |b: &Point2<f64>| {
        b.x > (i0 as f64 - 0.9) * s
            && b.x < (i1 as f64 + 0.9) * s
            && b.y > (j0 as f64 - 0.9) * s
            && b.y < (j1 as f64 + 0.9) * s
    };
    let intensities = cloud.intensity.as_deref();
    let mut candidates = Vec::new();
    for (k, p) in cloud.points.iter().enumerate() {
        if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            continue;
        }
        if let Some(uv) = projection.pixel_of(&p.coords) {
            let b = homography::apply(&h_inv, &uv);
            if near_grid(&b) {
                candidates.push(k);
            }
        }
    }
    let pts: Vec<Point3<f64>> = candidates.iter().map(|&k| cloud.points[k]).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (plane, inliers) = Plane::ransac(&pts, 0.05, 300, &mut rng)
        .filter(|(_, inl)| inl.len() >= 30)
        .ok_or(CheckerboardError::NoBoardPlane {
            shot,
            points: pts.len(),
        })?;
    // Lift the detected corners along their rays.
    let mut lifted: Vec<((i32, i32), Point3<f64>)> = Vec::new();
    for c in &det.corners {
        if let Some(p) = plane.intersect_ray(&projection.ray_of(&c.pixel)) {
            lifted.push((placement.map(c.grid), p));
        }
    }
    if lifted.len() < 4 {
        return Err(CheckerboardError::NoBoardPlane {
            shot,
            points: inliers.len(),
        });
    }
    let centre = lifted
        .iter()
        .fold(nalgebra::Vector3::zeros(), |a, (_, p)| a + p.coords)
        / lifted.len() as f64;
    let frame = PlaneFrame::new(&plane, &Point3::from(centre), &nalgebra::Vector3::y())
        .or_else(|| PlaneFrame::new(&plane, &Point3::from(centre), &nalgebra::Vector3::z()))
        .ok_or(CheckerboardError::NoBoardPlane {
            shot,
            points: inliers.len(),
        })?;
    let board_xy: Vec<Point2<f64>> = lifted
        .iter()
        .map(|((i, j), _)| Point2::new(*i as f64 * s, *j as f64 * s))
        .collect();
    let plane_xy: Vec<Point2<f64>> = lifted.iter().map(|(_, p)| frame.to_2d(p)).collect();
    let (rigid, scale) =
        Rigid2::fit(&board_xy, &plane_xy).ok_or(CheckerboardError::NoBoardPlane {
            shot,
            points: inliers.len(),
        })?;
    let measured_square_m = s * scale;
    if (scale - 1.0).abs() > 0.1 {
        return Err(CheckerboardError::WrongSquareSize {
            shot,
            measured_mm: measured_square_m * 1e3,
            expected_mm: s * 1e3,
        });
    }
    let detected_board_xy = lifted
        .iter()
        .zip(&plane_xy)
        .map(|((idx, _), q)| (*idx, rigid.inverse_apply(q)))
        .collect();
    // Every board point, lifted along its own ray (removes the range noise in-plane).
    let (mut on_plane, mut values) = (Vec::new(), Vec::new());
    if let Some(intensity) = intensities {
        for &k in &candidates {
            let p = &cloud.points[k];
            if plane.distance(p).abs() > 0.06 {
                continue;
            }
            if let Some(q) = plane.intersect_ray(&p.coords) {
                on_plane.push(frame.to_2d(&q));
                values.push(intensity[k] as f64);
            }
        }
    }
    // The pattern fit covers the whole board: take points from the full board outline too.
    let pattern = if let (LidarCorners::Fitted, Some(intensity)) = (method, intensities) {
        let (x0, x1) = (
            -s - board.margin_m,
            board.inner_cols as f64 * s + board.margin_m,
        );
        let (y0, y1) = (
            -s - board.margin_m,
            board.inner_rows as f64 * s + board.margin_m,
        );
        let (mut all_xy, mut all_v) = (Vec::new(), Vec::new());
        for (k, p) in cloud.points.iter().enumerate() {
            if plane.distance(p).abs() > 0.06 || !p.x.is_finite() {
                continue;
            }
            if let Some(q) = plane.intersect_ray(&p.coords) {
                let xy = frame.to_2d(&q);
                let b = rigid.inverse_apply(&xy);
                if b.x > x0 && b.x < x1 && b.y > y0 && b.y < y1 {
                    all_xy.push(xy);
                    all_v.push(intensity[k] as f64);
                }
            }
        }
        fit_pattern(
            &all_xy,
            &all_v,
            &rigid,
            s,
            board.inner_cols,
            board.inner_rows,
        )
    } else {
        None
    };
    // The full board pose from every board point (ranges and intensities), started from
    // the plane and the in-plane fit.
    let board_pose = match (&pattern, intensities) {
        (Some(fit), Some(intensity)) if method == LidarCorners::Fitted => {
            let origin = frame.to_3d(&fit.board_to_plane.apply(&Point2::origin()));
            let (c, sn) = (
                fit.board_to_plane.angle.cos(),
                fit.board_to_plane.angle.sin(),
            );
            let bx = frame.e1 * c + frame.e2 * sn;
            let by = -frame.e1 * sn + frame.e2 * c;
            let rotation = nalgebra::Rotation3::from_basis_unchecked(&[bx, by, bx.cross(&by)]);
            let initial = Pose3::from_parts(
                nalgebra::Translation3::from(origin.coords),
                nalgebra::UnitQuaternion::from_rotation_matrix(&rotation),
            );
            let pad = board.margin_m + 0.02;
            let rays: Vec<RayPoint> = cloud
                .points
                .iter()
                .enumerate()
                .filter_map(|(k, p)| {
                    let uv = projection.pixel_of(&p.coords)?;
                    let b = homography::apply(&h_inv, &uv);
                    let inside = b.x > -s - pad
                        && b.x < board.inner_cols as f64 * s + pad
                        && b.y > -s - pad
                        && b.y < board.inner_rows as f64 * s + pad;
                    let range = p.coords.norm();
                    (inside && range > 0.0).then(|| RayPoint {
                        direction: nalgebra::Unit::new_unchecked(p.coords / range),
                        range,
                        intensity: intensity[k] as f64,
                    })
                })
                .collect();
            fit_board_pose(
                &rays,
                &initial,
                fit,
                s,
                board.inner_cols,
                board.inner_rows,
                board.margin_m,
            )
        }
        _ => None,
    };
    let mut corners = HashMap::new();
    match board_pose {
        Some(fit) => {
            for j in 0..board.inner_rows as i32 {
                for i in 0..board.inner_cols as i32 {
                    let b = Point3::new(i as f64 * s, j as f64 * s, 0.0);
                    corners.insert((i, j), fit.lidar_from_board * b);
                }
            }
        }
        None => {
            for (idx, p) in &lifted {
                corners.insert(*idx, *p);
            }
        }
    }
    Ok(LidarBoard {
        corners,
        detected_board_xy,
        plane,
        board_points: on_plane.len(),
        measured_square_m,
        pattern,
        pose_fit: board_pose,
    })
}

/// Matches the LiDAR's detected corners (in board coordinates, through the rigid fit) to the
/// camera's virtual lattice with a KD-tree: a lattice point is matched when a LiDAR corner
/// lies within `tolerance` of it and claims the same board index; the others are missing.
fn match_lattice(
    camera: &HashMap<(i32, i32), Point2<f64>>,
    lidar: &LidarBoard,
    square: f64,
    tolerance: f64,
) -> LatticeMatch {
    let mut lattice: Vec<(i32, i32)> = camera.keys().copied().collect();
    lattice.sort_by_key(|&(i, j)| (j, i));
    let points: Vec<[f64; 2]> = lattice
        .iter()
        .map(|&(i, j)| [i as f64 * square, j as f64 * square])
        .collect();
    let mut matched: HashMap<(i32, i32), ()> = HashMap::new();
    let mut unmatched = 0;
    let limit = (tolerance * square).powi(2);
    if let Ok(tree) = ImmutableKdTree::<f64, 2>::new_from_slice(&points) {
        for (idx, xy) in &lidar.detected_board_xy {
            let nn = tree
                .query(&[xy.x, xy.y])
                .nearest_one::<SquaredEuclidean<f64>>()
                .execute();
            let hit = lattice[nn.item as usize];
            if nn.distance <= limit && hit == *idx {
                matched.insert(hit, ());
            } else {
                unmatched += 1;
            }
        }
    } else {
        unmatched = lidar.detected_board_xy.len();
    }
    // With a fitted board pose every lattice point has its LiDAR position (the board is
    // rigid); lifted corners exist only where the LiDAR detected one.
    let mut correspondences = Vec::new();
    let mut missing = Vec::new();
    let mut matched_count = 0;
    for idx in &lattice {
        let is_matched = matched.contains_key(idx);
        matched_count += usize::from(is_matched);
        if !is_matched {
            missing.push((idx.0 as usize, idx.1 as usize));
        }
        if (is_matched || lidar.pose_fit.is_some())
            && let Some(p) = lidar.corners.get(idx)
        {
            correspondences.push(Correspondence {
                board: (idx.0 as usize, idx.1 as usize),
                lidar_xyz: *p,
                pixel: camera[idx],
            });
        }
    }
    LatticeMatch {
        correspondences,
        matched: matched_count,
        missing,
        unmatched_lidar: unmatched,
    }
}

/// The outcome of matching a shot's LiDAR corners to the camera's lattice.
struct LatticeMatch {
    correspondences: Vec<Correspondence>,
    matched: usize,
    missing: Vec<(usize, usize)>,
    unmatched_lidar: usize,
}

/// Analyses one shot: detections, placements, plane, lattice matching, LiDAR corners.
/// `nominal` (the rig's nominal camera_from_lidar) chooses among placements that the image
/// cannot tell apart.
#[allow(clippy::too_many_arguments)]
pub fn analyse_shot(
    shot: usize,
    cam: &PinholeCamera,
    board: &CheckerboardSpec,
    image: &GrayF32,
    cloud: &PointCloud,
    nominal: Option<&Pose3>,
    options: &CheckerboardOptions,
) -> Result<ShotAnalysis, CheckerboardError> {
    let spec = board_spec(board);
    let cam_det = detect_checkerboard(image, &spec, &DetectOptions::camera())
        .map_err(|source| CheckerboardError::CameraDetection { shot, source })?;
    if options.lidar_corners == LidarCorners::Panel {
        return panel_shot(shot, cam, board, image, cloud, &cam_det, nominal, options);
    }
    let intensity = intensity_image(cloud, &options.projection);
    let lidar_det = detect_checkerboard(&intensity.image, &spec, &DetectOptions::lidar_intensity())
        .map_err(|source| CheckerboardError::LidarDetection { shot, source })?;
    let (cam_places, camera_cue) = rank_placements(image, &cam_det, board);
    let (lidar_places, lidar_cue) = rank_placements(&intensity.image, &lidar_det, board);
    for (places, modality, det) in [
        (&cam_places, "camera", &cam_det),
        (&lidar_places, "LiDAR", &lidar_det),
    ] {
        if places.is_empty() {
            let _ = det;
            return Err(CheckerboardError::NoPlacement {
                shot,
                modality,
                cols: board.inner_cols,
                rows: board.inner_rows,
            });
        }
    }
    let ambiguous = cam_places.len() > 1 || lidar_places.len() > 1;
    if ambiguous && nominal.is_none() {
        let (modality, count) = if cam_places.len() > 1 {
            ("camera", cam_places.len())
        } else {
            ("LiDAR", lidar_places.len())
        };
        return Err(CheckerboardError::Ambiguous {
            shot,
            modality,
            count,
        });
    }
    let ctx = ShotContext {
        shot,
        cam,
        board,
        cloud,
        cam_det: &cam_det,
        lidar_det: &lidar_det,
        nominal,
        options,
    };
    let (mut best, mut last_error) = ctx.best_of(&cam_places, &lidar_places);
    let mut cues = (camera_cue, lidar_cue);
    if ambiguous {
        cues = (
            if cam_places.len() > 1 {
                PlacementCue::NominalExtrinsic
            } else {
                camera_cue
            },
            if lidar_places.len() > 1 {
                PlacementCue::NominalExtrinsic
            } else {
                lidar_cue
            },
        );
    }
    // With a nominal extrinsic, a result far from it means a placement went wrong (the
    // colours around a small partial grid can mislead): try every placement and keep the
    // one nearest nominal.
    if nominal.is_some() && best.as_ref().is_none_or(|b| b.distance > 1.0) {
        let all_cam = cam_det.placements(&spec);
        let all_lidar = lidar_det.placements(&spec);
        if all_cam.len() > cam_places.len() || all_lidar.len() > lidar_places.len() {
            let (wide, err) = ctx.best_of(&all_cam, &all_lidar);
            if wide
                .as_ref()
                .is_some_and(|w| best.as_ref().is_none_or(|b| w.distance < b.distance))
            {
                best = wide;
                cues = (
                    PlacementCue::NominalExtrinsic,
                    PlacementCue::NominalExtrinsic,
                );
            }
            last_error = last_error.or(err);
        }
    }
    match best {
        Some(b) if b.distance > 1.0 => Err(CheckerboardError::FarFromNominal {
            shot,
            rotation_deg: b.gap.0,
            translation_m: b.gap.1,
        }),
        Some(b) => {
            let mut a = b.analysis;
            (a.camera_cue, a.lidar_cue) = cues;
            Ok(a)
        }
        None => Err(last_error.unwrap_or(CheckerboardError::NoBoardPlane { shot, points: 0 })),
    }
}

/// A shot whose LiDAR side is the board's panel: for each placement of the camera's grid,
/// the camera's board pose through the nominal extrinsic says where the panel is; the panel
/// fit there gives the board's pose in the LiDAR frame, and every camera corner its LiDAR
/// position. The placement nearest the nominal extrinsic is chosen; the others the image
/// cannot tell apart are kept as alternatives for the joint solve.
#[allow(clippy::too_many_arguments)]
fn panel_shot(
    shot: usize,
    cam: &PinholeCamera,
    board: &CheckerboardSpec,
    image: &GrayF32,
    cloud: &PointCloud,
    cam_det: &Detection,
    nominal: Option<&Pose3>,
    options: &CheckerboardOptions,
) -> Result<ShotAnalysis, CheckerboardError> {
    let firing = options
        .firing
        .ok_or(CheckerboardError::PanelNeedsRings { shot })?;
    let nominal = nominal.ok_or(CheckerboardError::PanelNeedsNominal { shot })?;
    let (places, camera_cue) = rank_placements(image, cam_det, board);
    if places.is_empty() {
        return Err(CheckerboardError::NoPlacement {
            shot,
            modality: "camera",
            cols: board.inner_cols,
            rows: board.inner_rows,
        });
    }
    let s = board.square_m;
    // (distance from nominal in tolerances, (degrees, metres) from it, correspondences, fit)
    type Tried = (f64, (f64, f64), Vec<Correspondence>, PanelFit);
    let mut tried: Vec<Tried> = Vec::new();
    let mut last_error = None;
    for placement in &places {
        let placed: Vec<((i32, i32), Point2<f64>)> = cam_det
            .corners
            .iter()
            .map(|c| (placement.map(c.grid), c.pixel))
            .collect();
        let object: Vec<Point3<f64>> = placed
            .iter()
            .map(|((i, j), _)| Point3::new(*i as f64 * s, *j as f64 * s, 0.0))
            .collect();
        let pixels: Vec<Point2<f64>> = placed.iter().map(|(_, uv)| *uv).collect();
        let camera_from_board = match solve_pnp(cam, &object, &pixels) {
            Ok(sol) => sol.camera_from_object,
            Err(e) => {
                last_error = Some(e.into());
                continue;
            }
        };
        let predicted = nominal.inverse() * camera_from_board;
        let fit = match fit_panel(
            cloud,
            &predicted,
            board.panel_outline(),
            &firing,
            options.seed,
        ) {
            Ok(f) => f,
            Err(source) => {
                last_error = Some(CheckerboardError::Panel { shot, source });
                continue;
            }
        };
        let extrinsic = camera_from_board * fit.lidar_from_board.inverse();
        let rot = rotation_error_deg(&extrinsic.rotation, &nominal.rotation);
        let trans = (extrinsic.translation.vector - nominal.translation.vector).norm();
        let correspondences = placed
            .iter()
            .zip(&object)
            .map(|(((i, j), uv), b)| Correspondence {
                board: (*i as usize, *j as usize),
                lidar_xyz: fit.lidar_from_board * b,
                pixel: *uv,
            })
            .collect();
        tried.push((
            (rot / 20.0).max(trans / 0.25),
            (rot, trans),
            correspondences,
            fit,
        ));
    }
    tried.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut tried = tried.into_iter();
    let Some((distance, gap, correspondences, fit)) = tried.next() else {
        return Err(last_error.unwrap_or(CheckerboardError::NoBoardPlane { shot, points: 0 }));
    };
    if distance > 1.0 {
        return Err(CheckerboardError::FarFromNominal {
            shot,
            rotation_deg: gap.0,
            translation_m: gap.1,
        });
    }
    Ok(ShotAnalysis {
        camera_corners: cam_det.corners.len(),
        lidar_corners: 0,
        matched: 0,
        correspondences,
        missing: Vec::new(),
        unmatched_lidar: 0,
        camera_cue: if places.len() > 1 {
            PlacementCue::NominalExtrinsic
        } else {
            camera_cue
        },
        lidar_cue: PlacementCue::Unique,
        plane: fit.plane,
        board_points: fit.plane_points,
        measured_square_m: f64::NAN,
        pattern: None,
        board_pose: None,
        panel: Some(fit),
        alternatives: tried.filter(|t| t.0 <= 1.0).map(|(_, _, c, _)| c).collect(),
        lidar_method: LidarCorners::Panel,
    })
}

/// One pair of placements tried: its analysis, and how far its extrinsic is from nominal
/// (in tolerances: 1 is 20 degrees or 25 cm; 0 without a nominal) in degrees and metres.
struct Candidate {
    distance: f64,
    gap: (f64, f64),
    analysis: ShotAnalysis,
}

/// What every placement trial of a shot shares.
struct ShotContext<'a> {
    shot: usize,
    cam: &'a PinholeCamera,
    board: &'a CheckerboardSpec,
    cloud: &'a PointCloud,
    cam_det: &'a Detection,
    lidar_det: &'a Detection,
    nominal: Option<&'a Pose3>,
    options: &'a CheckerboardOptions,
}

impl ShotContext<'_> {
    /// Tries every pair of placements; returns the best analysis with its distance to the
    /// nominal extrinsic (in units of the tolerance: 20 degrees or 25 cm; 0 without a
    /// nominal), and the last error met.
    fn best_of(
        &self,
        cam_places: &[Placement],
        lidar_places: &[Placement],
    ) -> (Option<Candidate>, Option<CheckerboardError>) {
        let mut best: Option<Candidate> = None;
        let mut last_error = None;
        for lp in lidar_places {
            let lidar = match lidar_board(
                self.shot,
                self.cloud,
                self.lidar_det,
                lp,
                self.board,
                &self.options.projection,
                self.options.lidar_corners,
                self.options.seed,
            ) {
                Ok(l) => l,
                Err(e) => {
                    last_error = Some(e);
                    continue;
                }
            };
            for cp in cam_places {
                let camera: HashMap<(i32, i32), Point2<f64>> = self
                    .cam_det
                    .corners
                    .iter()
                    .map(|c| (cp.map(c.grid), c.pixel))
                    .collect();
                let LatticeMatch {
                    correspondences,
                    matched,
                    missing,
                    unmatched_lidar,
                } = match_lattice(
                    &camera,
                    &lidar,
                    self.board.square_m,
                    self.options.match_tolerance_squares,
                );
                if matched < 4 {
                    last_error = Some(CheckerboardError::TooFewMatches {
                        shot: Some(self.shot),
                        matched,
                    });
                    continue;
                }
                let mut gap = (0.0, 0.0);
                let distance = match self.nominal {
                    Some(nominal) => {
                        let object: Vec<_> = correspondences.iter().map(|c| c.lidar_xyz).collect();
                        let pixels: Vec<_> = correspondences.iter().map(|c| c.pixel).collect();
                        match solve_pnp(self.cam, &object, &pixels) {
                            Ok(sol) => {
                                let p = sol.camera_from_object;
                                let rot = rotation_error_deg(&p.rotation, &nominal.rotation);
                                let trans =
                                    (p.translation.vector - nominal.translation.vector).norm();
                                gap = (rot, trans);
                                (rot / 20.0).max(trans / 0.25)
                            }
                            Err(e) => {
                                last_error = Some(e.into());
                                continue;
                            }
                        }
                    }
                    None => 0.0,
                };
                let analysis = ShotAnalysis {
                    camera_corners: self.cam_det.corners.len(),
                    lidar_corners: self.lidar_det.corners.len(),
                    matched,
                    correspondences,
                    missing,
                    unmatched_lidar,
                    camera_cue: PlacementCue::Unique,
                    lidar_cue: PlacementCue::Unique,
                    plane: lidar.plane,
                    board_points: lidar.board_points,
                    measured_square_m: lidar.measured_square_m,
                    pattern: lidar.pattern,
                    board_pose: lidar.pose_fit,
                    panel: None,
                    alternatives: Vec::new(),
                    lidar_method: if lidar.pose_fit.is_some() {
                        self.options.lidar_corners
                    } else {
                        LidarCorners::Lifted
                    },
                };
                if best.as_ref().is_none_or(|b| distance < b.distance) {
                    best = Some(Candidate {
                        distance,
                        gap,
                        analysis,
                    });
                }
            }
        }
        (best, last_error)
    }
}

/// A shot left out of the joint solve, and why.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DroppedShot {
    pub shot: usize,
    pub reason: String,
}

/// The calibration over all shots.
#[derive(Debug, Clone)]
pub struct CheckerboardCalibration {
    pub camera_from_lidar: Pose3,
    /// Per shot given (dropped ones too): (mean, RMS) reprojection error of its
    /// correspondences under the final extrinsic, pixels.
    pub per_shot_px: Vec<(f64, f64)>,
    pub mean_px: f64,
    pub rms_px: f64,
    pub corners_used: usize,
    /// The shots in the solve, by index.
    pub shots_used: Vec<usize>,
    /// Shots whose board fit disagreed with the others, left out.
    pub dropped: Vec<DroppedShot>,
    /// One-sigma uncertainty of the extrinsic, from a jackknife over the shots (leave one
    /// out): rotation about the camera's x, y, z (degrees) and translation along them
    /// (metres). `None` with fewer than 3 shots.
    pub sigma_rotation_deg: Option<[f64; 3]>,
    pub sigma_translation_m: Option<[f64; 3]>,
}

/// A shot is inconsistent when its RMS is this many times the median shot's, and above
/// [`INCONSISTENT_MIN_PX`]: corner detections are good to a fraction of a pixel, so a shot
/// far above the rest has a misread board (a wrong panel edge, a misplaced grid).
const INCONSISTENT_FACTOR: f64 = 3.0;
const INCONSISTENT_MIN_PX: f64 = 2.0;

/// The chosen correspondence sets of the `used` shots.
fn sets<'a>(chosen: &[&'a [Correspondence]], used: &[usize]) -> Vec<&'a [Correspondence]> {
    used.iter().map(|&k| chosen[k]).collect()
}

/// Solves one extrinsic from the chosen correspondences of `used` shots.
fn solve_joint(
    cam: &PinholeCamera,
    sets: &[&[Correspondence]],
    start: Option<&Pose3>,
) -> Result<Pose3, CheckerboardError> {
    let all: Vec<&Correspondence> = sets.iter().flat_map(|s| s.iter()).collect();
    if all.len() < 4 {
        return Err(CheckerboardError::TooFewMatches {
            shot: None,
            matched: all.len(),
        });
    }
    let object: Vec<Point3<f64>> = all.iter().map(|c| c.lidar_xyz).collect();
    let pixels: Vec<Point2<f64>> = all.iter().map(|c| c.pixel).collect();
    if let Some(start) = start
        && let Ok(sol) = refine_pose(cam, &object, &pixels, start)
    {
        return Ok(sol.camera_from_object);
    }
    Ok(solve_pnp(cam, &object, &pixels)?.camera_from_object)
}

/// Chooses, for every shot, which of its placements (its correspondences, then its
/// alternatives) to use: the labelling under which all shots agree on one extrinsic.
///
/// A single shot cannot tell its placements apart (each is one rigid board, and a pose
/// absorbs the shift between them), but two shots of different orientations can: only the
/// right placements put the same corners at the same place. So the shots are added one at a
/// time, each with the placement that keeps the joint fit best, once from each placement of
/// the first shot; the labelling with the lower final RMS is then improved by single changes
/// while any lowers the joint RMS.
fn choose_placements(
    cam: &PinholeCamera,
    shots: &[ShotAnalysis],
) -> Result<(Vec<usize>, Pose3), CheckerboardError> {
    let options = |k: usize| -> Vec<&[Correspondence]> {
        std::iter::once(shots[k].correspondences.as_slice())
            .chain(shots[k].alternatives.iter().map(Vec::as_slice))
            .collect()
    };
    let joint_rms = |sets: &[&[Correspondence]], pose: &Pose3| -> f64 {
        let all: Vec<Correspondence> = sets.iter().flat_map(|s| s.to_vec()).collect();
        shot_errors(cam, pose, &all).1
    };
    // Most corners first: the best-constrained shots set the labelling.
    let mut order: Vec<usize> = (0..shots.len()).collect();
    order.sort_by_key(|&k| std::cmp::Reverse(shots[k].correspondences.len()));
    let mut best: Option<(f64, Vec<usize>, Pose3)> = None;
    for first in 0..options(order[0]).len() {
        let mut choice = vec![0usize; shots.len()];
        choice[order[0]] = first;
        let mut sets: Vec<&[Correspondence]> = vec![options(order[0])[first]];
        let mut pose = solve_joint(cam, &sets, None)?;
        for &k in &order[1..] {
            let mut pick: Option<(f64, usize, Pose3)> = None;
            for (c, set) in options(k).into_iter().enumerate() {
                let mut trial = sets.clone();
                trial.push(set);
                let p = solve_joint(cam, &trial, Some(&pose))?;
                let e = joint_rms(&trial, &p);
                if pick.as_ref().is_none_or(|b| e < b.0) {
                    pick = Some((e, c, p));
                }
            }
            let (_, c, p) = pick.expect("every shot has a placement");
            choice[k] = c;
            sets.push(options(k)[c]);
            pose = p;
        }
        let e = joint_rms(&sets, &pose);
        if best.as_ref().is_none_or(|b| e < b.0) {
            best = Some((e, choice, pose));
        }
    }
    // Then single changes while any lowers the joint RMS (the greedy order can lock in an
    // early mistake).
    let (mut e, mut choice, mut pose) = best.expect("the first shot has a placement");
    let solve_with = |choice: &[usize], start: &Pose3| -> Result<(f64, Pose3), CheckerboardError> {
        let sets: Vec<&[Correspondence]> =
            (0..shots.len()).map(|k| options(k)[choice[k]]).collect();
        let p = solve_joint(cam, &sets, Some(start))?;
        Ok((joint_rms(&sets, &p), p))
    };
    for _ in 0..shots.len() {
        let mut improved = false;
        for k in 0..shots.len() {
            for c in 0..options(k).len() {
                if c == choice[k] {
                    continue;
                }
                let mut trial = choice.clone();
                trial[k] = c;
                let (te, tp) = solve_with(&trial, &pose)?;
                if te < e - 1e-9 {
                    (e, choice, pose) = (te, trial, tp);
                    improved = true;
                }
            }
        }
        if !improved {
            break;
        }
    }
    Ok((choice, pose))
}

fn shot_errors(cam: &PinholeCamera, pose: &Pose3, set: &[Correspondence]) -> (f64, f64) {
    let object: Vec<_> = set.iter().map(|c| c.lidar_xyz).collect();
    let pixels: Vec<_> = set.iter().map(|c| c.pixel).collect();
    let e = reprojection_errors(cam, pose, &object, &pixels);
    let mean = e.iter().sum::<f64>() / e.len().max(1) as f64;
    (mean, rms(e.iter().copied()))
}

/// Solves the extrinsic from the shots' correspondences jointly (EPnP, then LM): every shot
/// constrains the same rigid mounting. With several shots it then
/// - picks, for shots whose camera grid has several placements the image cannot tell apart,
///   the labelling under which all shots agree ([`choose_placements`]);
/// - drops a shot whose RMS is more than 3 times the median shot's (and above 2 px), worst
///   first, re-solving each time, and says which and why;
/// - gives each axis's one-sigma uncertainty by a jackknife over the shots, which counts the
///   errors shared by a shot's corners (its board fit) as the one error they are.
pub fn solve(
    cam: &PinholeCamera,
    shots: &[ShotAnalysis],
) -> Result<CheckerboardCalibration, CheckerboardError> {
    let mut chosen: Vec<&[Correspondence]> =
        shots.iter().map(|s| s.correspondences.as_slice()).collect();
    let mut used: Vec<usize> = (0..shots.len()).collect();
    let mut dropped = Vec::new();
    let mut pose = solve_joint(cam, &sets(&chosen, &used), None)?;
    if shots.len() > 1 && shots.iter().any(|s| !s.alternatives.is_empty()) {
        let (choice, p) = choose_placements(cam, shots)?;
        for (k, &c) in choice.iter().enumerate() {
            chosen[k] = if c == 0 {
                &shots[k].correspondences
            } else {
                &shots[k].alternatives[c - 1]
            };
        }
        pose = p;
    }
    while used.len() >= 3 {
        let rms_of: Vec<(usize, f64)> = used
            .iter()
            .map(|&k| (k, shot_errors(cam, &pose, chosen[k]).1))
            .collect();
        let mut sorted: Vec<f64> = rms_of.iter().map(|r| r.1).collect();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        let (worst, worst_rms) = rms_of
            .iter()
            .copied()
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .expect("at least 3 shots");
        if worst_rms <= (INCONSISTENT_FACTOR * median).max(INCONSISTENT_MIN_PX) {
            break;
        }
        dropped.push(DroppedShot {
            shot: worst,
            reason: format!(
                "its corners reproject with {worst_rms:.2} px RMS under the joint extrinsic, {:.1} times the median shot's {median:.2} px: its board fit disagrees with the other shots",
                worst_rms / median.max(1e-12)
            ),
        });
        used.retain(|&k| k != worst);
        pose = solve_joint(cam, &sets(&chosen, &used), Some(&pose))?;
    }
    let (sigma_rotation_deg, sigma_translation_m) = if used.len() >= 3 {
        let n = used.len() as f64;
        let mut rot = Vec::new();
        let mut trans = Vec::new();
        for &leave in &used {
            let rest: Vec<usize> = used.iter().copied().filter(|&k| k != leave).collect();
            let p = solve_joint(cam, &sets(&chosen, &rest), Some(&pose))?;
            rot.push((p.rotation * pose.rotation.inverse()).scaled_axis());
            trans.push(p.translation.vector - pose.translation.vector);
        }
        let spread = |v: &[nalgebra::Vector3<f64>]| -> [f64; 3] {
            let mean = v.iter().sum::<nalgebra::Vector3<f64>>() / n;
            let mut out = [0.0; 3];
            for (a, o) in out.iter_mut().enumerate() {
                let ss: f64 = v.iter().map(|x| (x[a] - mean[a]).powi(2)).sum();
                *o = ((n - 1.0) / n * ss).sqrt();
            }
            out
        };
        let r = spread(&rot);
        (
            Some([r[0].to_degrees(), r[1].to_degrees(), r[2].to_degrees()]),
            Some(spread(&trans)),
        )
    } else {
        (None, None)
    };
    let per_shot_px = (0..shots.len())
        .map(|k| shot_errors(cam, &pose, chosen[k]))
        .collect();
    let all: Vec<Correspondence> = used.iter().flat_map(|&k| chosen[k].to_vec()).collect();
    let object: Vec<Point3<f64>> = all.iter().map(|c| c.lidar_xyz).collect();
    let pixels: Vec<Point2<f64>> = all.iter().map(|c| c.pixel).collect();
    let e = reprojection_errors(cam, &pose, &object, &pixels);
    Ok(CheckerboardCalibration {
        camera_from_lidar: pose,
        per_shot_px,
        mean_px: e.iter().sum::<f64>() / e.len().max(1) as f64,
        rms_px: rms(e.iter().copied()),
        corners_used: all.len(),
        shots_used: used,
        dropped,
        sigma_rotation_deg,
        sigma_translation_m,
    })
}

/// The cloud's points that the camera sees, painted with the image's colours under the
/// extrinsic (nearest pixel). Points behind the camera or outside the image are left out.
pub fn colour_cloud(
    cloud: &PointCloud,
    image: &RgbImage,
    cam: &PinholeCamera,
    camera_from_lidar: &Pose3,
) -> PointCloud {
    let mut out = PointCloud::default();
    let mut rgb = Vec::new();
    let mut intensity = cloud.intensity.as_ref().map(|_| Vec::new());
    for (k, p) in cloud.points.iter().enumerate() {
        let pc = camera_from_lidar * p;
        let Some(uv) = cam.project(&pc) else {
            continue;
        };
        if !cam.contains(&uv, 0.0) {
            continue;
        }
        let (u, v) = (uv.x.round() as u32, uv.y.round() as u32);
        if u >= image.width() || v >= image.height() {
            continue;
        }
        out.points.push(*p);
        rgb.push(image.get_pixel(u, v).0);
        if let (Some(dst), Some(src)) = (intensity.as_mut(), cloud.intensity.as_ref()) {
            dst.push(src[k]);
        }
    }
    out.rgb = Some(rgb);
    out.intensity = intensity;
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fewer_than_four_correspondences_are_refused() {
        let cam = crate::sim::checkerboard::checkerboard_camera();
        let c = |i: usize| Correspondence {
            board: (i, 0),
            lidar_xyz: Point3::new(2.0, 0.05 * i as f64, 0.0),
            pixel: Point2::new(900.0 + 10.0 * i as f64, 600.0),
        };
        let shot = |n: usize| ShotAnalysis {
            camera_corners: n,
            lidar_corners: n,
            matched: n,
            correspondences: (0..n).map(c).collect(),
            missing: Vec::new(),
            unmatched_lidar: 0,
            camera_cue: PlacementCue::Unique,
            lidar_cue: PlacementCue::Unique,
            plane: Plane {
                normal: nalgebra::Unit::new_normalize(nalgebra::Vector3::x()),
                offset: 2.0,
            },
            board_points: 0,
            measured_square_m: 0.05,
            pattern: None,
            board_pose: None,
            panel: None,
            alternatives: Vec::new(),
            lidar_method: LidarCorners::Lifted,
        };
        let err = solve(&cam, &[shot(3)]).unwrap_err();
        assert!(
            matches!(err, CheckerboardError::TooFewMatches { matched: 3, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("at least 4"));
        assert!(matches!(
            solve(&cam, &[]),
            Err(CheckerboardError::TooFewMatches { matched: 0, .. })
        ));
    }
}
