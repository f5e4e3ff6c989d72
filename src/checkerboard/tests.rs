//! Detector tests against synthetic truth (see `test_support`). Every test compares with the
//! generating truth: corner pixels, board indices through the placements, visibility.

use nalgebra::{Isometry3, Point3, Vector2};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::test_support::*;
use super::*;

const BOARD: BoardSpec = BoardSpec {
    inner_cols: 9,
    inner_rows: 6,
    square_m: 0.05,
};

/// How a detection compares with the truth.
#[derive(Debug)]
struct Eval {
    /// The placement that maps local indices onto truth indices (None: inconsistent).
    truth_placement: Option<Placement>,
    /// Detected corners farther than 1 px from the truth corner of their mapped index.
    false_corners: usize,
    rms_px: f64,
    max_px: f64,
    /// Truth indices found.
    found: Vec<(i32, i32)>,
    /// Each found corner's error, detected minus truth.
    errors: Vec<((i32, i32), Vector2<f64>)>,
}

fn evaluate(det: &Detection, truth: &[((i32, i32), Vector2<f64>)]) -> Eval {
    // The placement is derived from the nearest truth corner of each detected corner; then
    // every corner is checked against the truth corner of its mapped index.
    let nearest = |p: &Vector2<f64>| {
        truth
            .iter()
            .min_by(|a, b| (a.1 - p).norm().total_cmp(&(b.1 - p).norm()))
            .map(|t| t.0)
            .unwrap()
    };
    let mut truth_placement = None;
    'combo: for swap_axes in [false, true] {
        for flip_i in [false, true] {
            for flip_j in [false, true] {
                let base = Placement {
                    swap_axes,
                    flip_i,
                    flip_j,
                    offset: (0, 0),
                };
                let mut votes: std::collections::HashMap<(i32, i32), usize> = Default::default();
                for c in &det.corners {
                    let t = nearest(&c.pixel.coords);
                    let m = base.map(c.grid);
                    *votes.entry((t.0 - m.0, t.1 - m.1)).or_default() += 1;
                }
                let (off, n) = votes.into_iter().max_by_key(|v| v.1).unwrap();
                if n * 2 > det.corners.len() {
                    truth_placement = Some(Placement {
                        offset: off,
                        ..base
                    });
                    break 'combo;
                }
            }
        }
    }
    let mut false_corners = 0;
    let mut sq = 0.0;
    let mut max_px: f64 = 0.0;
    let mut found = Vec::new();
    let mut errors = Vec::new();
    for c in &det.corners {
        let idx = truth_placement.map(|p| p.map(c.grid));
        match idx.and_then(|i| truth.iter().find(|t| t.0 == i)) {
            Some(t) => {
                let e = (t.1 - c.pixel.coords).norm();
                if e > 1.0 {
                    false_corners += 1;
                } else {
                    found.push(t.0);
                    errors.push((t.0, c.pixel.coords - t.1));
                }
                sq += e * e;
                max_px = max_px.max(e);
            }
            None => false_corners += 1,
        }
    }
    Eval {
        truth_placement,
        false_corners,
        rms_px: (sq / det.corners.len().max(1) as f64).sqrt(),
        max_px,
        found,
        errors,
    }
}

/// Truth corners that any detector should find: inside the image by a square, and no
/// occluder within 0.8 square of them.
fn clearly_visible(pb: &PlacedBoard, proj: &dyn Projector, occluders: &[Poly]) -> Vec<(i32, i32)> {
    let (w, h) = proj.size();
    pb.truth(proj)
        .into_iter()
        .filter(|(ij, p)| {
            let s = pb.square_px(proj, ij.0, ij.1);
            p.x > s
                && p.y > s
                && p.x < w as f64 - 1.0 - s
                && p.y < h as f64 - 1.0 - s
                && occluders.iter().all(|o| o.distance(p) > 0.8 * s)
        })
        .map(|t| t.0)
        .collect()
}

fn clutter(rng: &mut ChaCha8Rng, w: usize, h: usize, n: usize) -> Vec<Poly> {
    (0..n)
        .map(|k| {
            let cx = rng.random_range(0.0..w as f64);
            let cy = rng.random_range(0.0..h as f64);
            let value = rng.random_range(0.05..0.95);
            let angle = rng.random_range(0.0..std::f64::consts::PI);
            if k % 3 == 0 {
                // A line (thin long rectangle).
                Poly::rect(
                    cx,
                    cy,
                    rng.random_range(100.0..600.0),
                    rng.random_range(2.0..6.0),
                    angle,
                    value,
                )
            } else {
                Poly::rect(
                    cx,
                    cy,
                    rng.random_range(20.0..300.0),
                    rng.random_range(20.0..300.0),
                    angle,
                    value,
                )
            }
        })
        .collect()
}

fn camera_board_pose(
    rng: &mut ChaCha8Rng,
    cam: &DistortedPinhole,
    board: &BoardModel,
    dist: (f64, f64),
) -> Isometry3<f64> {
    loop {
        let pose = board_pose(rng, board, dist, (0.45, 0.3), 0.6, std::f64::consts::PI);
        let pb = PlacedBoard {
            board: *board,
            sensor_from_board: pose,
        };
        if board_inside(&pb, cam, 10.0) {
            return pose;
        }
    }
}

fn assert_no_false(e: &Eval, what: &str) {
    assert!(
        e.truth_placement.is_some(),
        "{what}: corners do not map onto the truth consistently: {e:?}"
    );
    assert_eq!(e.false_corners, 0, "{what}: false corners: {e:?}");
}

#[test]
fn camera_complete_boards_are_found_exactly() {
    let cam = DistortedPinhole::rig_camera();
    let board = BoardModel::paper(0.08, 0.85);
    let mut all_sq = 0.0;
    let mut all_n = 0;
    for seed in 1..=8u64 {
        let mut rng = rng(seed);
        let dist = if seed % 2 == 0 {
            (1.5, 2.5)
        } else {
            (2.5, 4.0)
        };
        let pose = camera_board_pose(&mut rng, &cam, &board, dist);
        let pb = PlacedBoard {
            board,
            sensor_from_board: pose,
        };
        let scene = CameraScene {
            boards: vec![pb],
            clutter: clutter(&mut rng, cam.w, cam.h, 25),
            textures: vec![(50, 50, 200, 12)],
            noise_sigma: 2.0 / 255.0,
            ..Default::default()
        };
        // Clutter must not cover the board: keep shapes away from it.
        let scene = without_clutter_on(scene, &pb, &cam);
        let img = render_camera(&cam, &scene, &mut rng);
        let truth = pb.truth(&cam);
        let det = detect_checkerboard(&img, &BOARD, &DetectOptions::camera())
            .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        let e = evaluate(&det, &truth);
        assert_no_false(&e, &format!("seed {seed}"));
        assert_eq!(det.corners.len(), 54, "seed {seed}: {e:?}");
        assert_eq!((det.cols, det.rows), (9, 6));
        let pl = det.placements(&BOARD);
        assert_eq!(
            pl,
            vec![e.truth_placement.unwrap()],
            "seed {seed}: placements {pl:?}"
        );
        assert!(e.rms_px < 0.1, "seed {seed}: rms {:.3} px", e.rms_px);
        eprintln!(
            "camera seed {seed}: rms {:.4} px, max {:.4} px, square ~{:.1} px",
            e.rms_px,
            e.max_px,
            pb.square_px(&cam, 4, 3)
        );
        all_sq += e.rms_px * e.rms_px * 54.0;
        all_n += 54;
    }
    eprintln!(
        "camera overall rms {:.4} px",
        (all_sq / all_n as f64).sqrt()
    );
}

/// Drops clutter shapes that would overlap the board (they would be occluders).
fn without_clutter_on(
    mut scene: CameraScene,
    pb: &PlacedBoard,
    proj: &dyn Projector,
) -> CameraScene {
    let outline: Vec<Vector2<f64>> = pb.truth(proj).iter().map(|t| t.1).collect();
    let s = pb.square_px(proj, 4, 3) * 2.5;
    scene
        .clutter
        .retain(|p| outline.iter().all(|q| p.distance(q) > s));
    scene
}

fn lidar_scene(seed: u64, dist: (f64, f64)) -> (Spherical, LidarScene, ChaCha8Rng) {
    let proj = Spherical::avia();
    let board = BoardModel::paper(0.1, 0.6);
    let mut rng = rng(seed);
    let pose = loop {
        let pose = board_pose(
            &mut rng,
            &board,
            dist,
            (0.35, 0.35),
            0.5,
            std::f64::consts::PI,
        );
        let pb = PlacedBoard {
            board,
            sensor_from_board: pose,
        };
        if board_inside(&pb, &proj, 5.0) {
            break pose;
        }
    };
    let boxes = vec![
        Poly::rect(100.0, 480.0, 120.0, 90.0, 0.0, 0.45),
        Poly::rect(520.0, 420.0, 80.0, 160.0, 0.1, 0.25),
    ];
    let scene = LidarScene {
        board: PlacedBoard {
            board,
            sensor_from_board: pose,
        },
        density: 0.5,
        beam_sigma_px: 0.7,
        noise_sigma: 0.05,
        boxes,
    };
    (proj, scene, rng)
}

#[test]
fn lidar_boards_are_found_without_false_corners() {
    let mut all_sq = 0.0;
    let mut all_n = 0;
    let mut missed = 0;
    for seed in 1..=8u64 {
        let (proj, scene, mut rng) = lidar_scene(seed, (1.5, 3.0));
        let img = render_lidar(&proj, &scene, &mut rng);
        let truth = scene.board.truth(&proj);
        let det = detect_checkerboard(&img, &BOARD, &DetectOptions::lidar_intensity())
            .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        let e = evaluate(&det, &truth);
        assert_no_false(&e, &format!("lidar seed {seed}"));
        assert!(det.placements(&BOARD).contains(&e.truth_placement.unwrap()));
        assert!(
            det.corners.len() >= 44,
            "seed {seed}: only {} corners",
            det.corners.len()
        );
        assert!(e.rms_px < 0.4, "seed {seed}: rms {:.3}", e.rms_px);
        eprintln!(
            "lidar seed {seed}: {} corners, rms {:.3} px, max {:.3} px, square ~{:.1} px, placements {}",
            det.corners.len(),
            e.rms_px,
            e.max_px,
            scene.board.square_px(&proj, 4, 3),
            det.placements(&BOARD).len()
        );
        missed += 54 - det.corners.len();
        all_sq += e.rms_px * e.rms_px * det.corners.len() as f64;
        all_n += det.corners.len();
    }
    eprintln!(
        "lidar overall rms {:.3} px, {missed} corners missed in 8 boards",
        (all_sq / all_n as f64).sqrt()
    );
}

/// Renders a camera scene with a board at a mild pose and the given occluders.
fn occluded_case(seed: u64, occluders: impl Fn(&PlacedBoard, &DistortedPinhole) -> Vec<Poly>) {
    let cam = DistortedPinhole::rig_camera();
    let board = BoardModel::paper(0.08, 0.85);
    let mut rng = rng(seed);
    let pose = loop {
        let pose = board_pose(&mut rng, &board, (1.8, 3.0), (0.3, 0.2), 0.4, 0.5);
        let pb = PlacedBoard {
            board,
            sensor_from_board: pose,
        };
        if board_inside(&pb, &cam, 10.0) {
            break pose;
        }
    };
    let pb = PlacedBoard {
        board,
        sensor_from_board: pose,
    };
    let occ = occluders(&pb, &cam);
    let scene = CameraScene {
        boards: vec![pb],
        clutter: clutter(&mut rng, cam.w, cam.h, 15),
        occluders: occ.clone(),
        noise_sigma: 2.0 / 255.0,
        ..Default::default()
    };
    let scene = without_clutter_on(scene, &pb, &cam);
    let img = render_camera(&cam, &scene, &mut rng);
    let truth = pb.truth(&cam);
    let det = detect_checkerboard(&img, &BOARD, &DetectOptions::camera())
        .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
    let e = evaluate(&det, &truth);
    assert_no_false(&e, &format!("occluded seed {seed}"));
    let pl = det.placements(&BOARD);
    assert!(
        pl.contains(&e.truth_placement.unwrap()),
        "seed {seed}: truth placement not among {pl:?}"
    );
    let want = clearly_visible(&pb, &cam, &occ);
    let missing: Vec<_> = want.iter().filter(|t| !e.found.contains(t)).collect();
    eprintln!(
        "occluded seed {seed}: {} corners, {} clearly visible, missing {:?}, {} placements, rms {:.3}",
        det.corners.len(),
        want.len(),
        missing,
        pl.len(),
        e.rms_px
    );
    assert!(
        missing.is_empty(),
        "seed {seed}: clearly visible corners missed: {missing:?}"
    );
}

/// Image polygon of the board's board-plane rectangle [x0, x1] x [y0, y1] (metres).
fn board_quad(
    pb: &PlacedBoard,
    proj: &dyn Projector,
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    value: f64,
) -> Poly {
    let p = |x: f64, y: f64| {
        proj.project(&(pb.sensor_from_board * Point3::new(x, y, 0.0)).coords)
            .unwrap()
    };
    Poly {
        pts: vec![p(x0, y0), p(x1, y0), p(x1, y1), p(x0, y1)],
        value,
    }
}

#[test]
fn pole_in_front_hides_columns() {
    for seed in 11..=14u64 {
        occluded_case(seed, |pb, cam| {
            // A vertical pole ~1.6 squares wide (about 30 % of the board area with its stand).
            let s = 0.05;
            let x = 3.0 * s + (seed % 3) as f64 * s;
            vec![board_quad(pb, cam, x, x + 0.08, -0.3, 0.6, 0.3)]
        });
    }
}

#[test]
fn box_across_a_corner() {
    for seed in 21..=24u64 {
        occluded_case(seed, |pb, cam| {
            // 30 % of the area: 5.5 of 10 columns x 3.8 of 7 rows, from alternating corners.
            let s = 0.05;
            let (x0, x1) = if seed % 2 == 0 {
                (-0.2, 4.5 * s)
            } else {
                (3.5 * s, 0.6)
            };
            let (y0, y1) = if seed % 4 < 2 {
                (-0.2, 2.8 * s)
            } else {
                (2.2 * s, 0.5)
            };
            vec![board_quad(pb, cam, x0, x1, y0, y1, 0.5)]
        });
    }
}

#[test]
fn board_cut_by_the_image_border() {
    let cam = DistortedPinhole::rig_camera();
    let board = BoardModel::paper(0.08, 0.85);
    for seed in 31..=36u64 {
        let mut rng = rng(seed);
        // Centre near an image edge so part of the board falls outside.
        let pose = loop {
            let pose = board_pose(
                &mut rng,
                &board,
                (1.8, 3.0),
                (0.85, 0.55),
                0.4,
                std::f64::consts::PI,
            );
            let pb = PlacedBoard {
                board,
                sensor_from_board: pose,
            };
            let inside = pb
                .truth(&cam)
                .iter()
                .filter(|t| t.1.x > 0.0 && t.1.y > 0.0 && t.1.x < 1919.0 && t.1.y < 1199.0)
                .count();
            if (15..=45).contains(&inside) {
                break pose;
            }
        };
        let pb = PlacedBoard {
            board,
            sensor_from_board: pose,
        };
        let scene = CameraScene {
            boards: vec![pb],
            noise_sigma: 2.0 / 255.0,
            ..Default::default()
        };
        let img = render_camera(&cam, &scene, &mut rng);
        let det = detect_checkerboard(&img, &BOARD, &DetectOptions::camera())
            .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        let e = evaluate(&det, &pb.truth(&cam));
        assert_no_false(&e, &format!("border seed {seed}"));
        let pl = det.placements(&BOARD);
        assert!(
            pl.contains(&e.truth_placement.unwrap()),
            "seed {seed}: truth placement not among {pl:?}"
        );
        let want = clearly_visible(&pb, &cam, &[]);
        let missing: Vec<_> = want.iter().filter(|t| !e.found.contains(t)).collect();
        eprintln!(
            "border seed {seed}: {} corners, {} placements, missing {missing:?}",
            det.corners.len(),
            pl.len()
        );
        assert!(missing.is_empty(), "seed {seed}: missed {missing:?}");
    }
}

#[test]
fn clutter_without_a_board_gives_no_board() {
    let cam = DistortedPinhole::rig_camera();
    for seed in 41..=46u64 {
        let mut rng = rng(seed);
        let mut boards = Vec::new();
        if seed % 2 == 0 {
            // A small pattern of the wrong size somewhere in the room.
            let small = BoardModel {
                cols: 4,
                rows: 3,
                ..BoardModel::paper(0.1, 0.8)
            };
            let pose = camera_board_pose(&mut rng, &cam, &small, (1.5, 3.0));
            boards.push(PlacedBoard {
                board: small,
                sensor_from_board: pose,
            });
        }
        let scene = CameraScene {
            boards,
            clutter: clutter(&mut rng, cam.w, cam.h, 60),
            textures: vec![(100, 600, 300, 10), (1400, 200, 300, 16)],
            noise_sigma: 2.0 / 255.0,
            ..Default::default()
        };
        let img = render_camera(&cam, &scene, &mut rng);
        let r = detect_checkerboard(&img, &BOARD, &DetectOptions::camera());
        eprintln!("clutter seed {seed}: {r:?}");
        assert!(r.is_err(), "seed {seed}: invented a board: {r:?}");
    }
}

#[test]
fn wrong_size_boards_are_refused() {
    let cam = DistortedPinhole::rig_camera();
    for (seed, cols, rows) in [
        (51u64, 7usize, 5usize),
        (52, 7, 5),
        (53, 11, 8),
        (54, 11, 8),
        (55, 8, 6),
        (56, 9, 5),
    ] {
        let mut rng = rng(seed);
        let board = BoardModel {
            cols,
            rows,
            ..BoardModel::paper(0.08, 0.85)
        };
        let pose = camera_board_pose(&mut rng, &cam, &board, (1.8, 3.0));
        let pb = PlacedBoard {
            board,
            sensor_from_board: pose,
        };
        let scene = CameraScene {
            boards: vec![pb],
            clutter: clutter(&mut rng, cam.w, cam.h, 10),
            noise_sigma: 2.0 / 255.0,
            ..Default::default()
        };
        let scene = without_clutter_on(scene, &pb, &cam);
        let img = render_camera(&cam, &scene, &mut rng);
        let r = detect_checkerboard(&img, &BOARD, &DetectOptions::camera());
        eprintln!("wrong size {cols}x{rows} seed {seed}: {r:?}");
        assert!(
            matches!(
                r,
                Err(DetectError::WrongSize { .. }) | Err(DetectError::NoBoard { .. })
            ),
            "{cols}x{rows}: {r:?}"
        );
    }
}

#[test]
fn the_real_board_wins_over_a_smaller_pattern() {
    let cam = DistortedPinhole::rig_camera();
    let board = BoardModel::paper(0.08, 0.85);
    let mut rng = rng(61);
    let small = BoardModel {
        cols: 5,
        rows: 4,
        ..BoardModel::paper(0.1, 0.8)
    };
    let (pb, ps) = loop {
        let pb = PlacedBoard {
            board,
            sensor_from_board: camera_board_pose(&mut rng, &cam, &board, (2.0, 3.5)),
        };
        let ps = PlacedBoard {
            board: small,
            sensor_from_board: camera_board_pose(&mut rng, &cam, &small, (1.5, 3.0)),
        };
        // Keep them apart in the image.
        let a = pb.truth(&cam)[27].1;
        let b = ps.truth(&cam)[7].1;
        if (a - b).norm() > 700.0 {
            break (pb, ps);
        }
    };
    let scene = CameraScene {
        boards: vec![ps, pb],
        noise_sigma: 2.0 / 255.0,
        ..Default::default()
    };
    let img = render_camera(&cam, &scene, &mut rng);
    let det = detect_checkerboard(&img, &BOARD, &DetectOptions::camera()).expect("board");
    let e = evaluate(&det, &pb.truth(&cam));
    assert_no_false(&e, "two patterns");
    assert_eq!(det.corners.len(), 54);
    assert_eq!(det.placements(&BOARD), vec![e.truth_placement.unwrap()]);
}

#[test]
fn placements_of_a_partial_grid_obey_parity_and_handedness() {
    // A hand-made 3x2 detection with no edges seen: every placement must map dark squares
    // onto dark squares and keep the grid right-handed, and all must be distinct.
    let corners = (0..2)
        .flat_map(|j| (0..3).map(move |i| (i, j)))
        .map(|(i, j)| DetectedCorner {
            grid: (i, j),
            pixel: Point2::new(10.0 * i as f64, 10.0 * j as f64),
            score: 10.0,
        })
        .collect();
    let det = Detection {
        corners,
        cols: 3,
        rows: 2,
        edges: EdgesSeen::default(),
        light_level: 0.8,
        dark_level: 0.1,
        downsample: 1,
    };
    let pl = det.placements(&BOARD);
    // Identity-like placements: offsets (a, b) with a + b even, 7 x 5 positions of which
    // half-ish are even; half turns likewise; quarter turns: 3 wide along j fits 4 offsets.
    assert!(!pl.is_empty());
    for p in &pl {
        let a = p.map((0, 0));
        let b = p.map((1, 0));
        let c = p.map((0, 1));
        let (du_i, dv_i) = ((b.0 - a.0) as f64, (b.1 - a.1) as f64);
        let (du_j, dv_j) = ((c.0 - a.0) as f64, (c.1 - a.1) as f64);
        assert!(du_i * dv_j - dv_i * du_j > 0.0, "{p:?} mirrors the grid");
        let sq = [(0, 0), (1, 0), (0, 1), (1, 1)].map(|q| p.map(q));
        let lo = (
            sq.iter().map(|q| q.0).min().unwrap(),
            sq.iter().map(|q| q.1).min().unwrap(),
        );
        assert_eq!(
            (lo.0 + lo.1).rem_euclid(2),
            0,
            "{p:?} maps a dark square onto a light one"
        );
        for c in &det.corners {
            let m = p.map(c.grid);
            assert!(m.0 >= 0 && m.0 < 9 && m.1 >= 0 && m.1 < 6);
        }
    }
    let unique: std::collections::HashSet<_> = pl.iter().collect();
    assert_eq!(unique.len(), pl.len());
    // With the -i and -j edges seen, the grid is pinned to the board origin or its mirror.
    let pinned = Detection {
        edges: EdgesSeen {
            min_i: true,
            min_j: true,
            ..Default::default()
        },
        ..det.clone()
    };
    let pp = pinned.placements(&BOARD);
    assert!(pp.len() < pl.len());
    assert!(pp.iter().all(|p| pl.contains(p)));
}

#[test]
fn odd_inputs_do_not_panic() {
    let opts = [DetectOptions::camera(), DetectOptions::lidar_intensity()];
    let mut rng = rng(71);
    let mut images: Vec<GrayF32> = vec![
        GrayF32::new(0, 0),
        GrayF32::new(1, 1),
        GrayF32::new(5, 7),
        GrayF32::new(16, 16),
        GrayF32::from_pixel(64, 48, image::Luma([0.5])),
        GrayF32::from_pixel(64, 48, image::Luma([f32::NAN])),
        GrayF32::from_pixel(33, 17, image::Luma([f32::INFINITY])),
        GrayF32::from_fn(40, 3000, |x, y| {
            image::Luma([((x * 7 + y * 3) % 11) as f32])
        }),
        GrayF32::from_fn(300, 200, |_, _| image::Luma([rng.random_range(0.0..1.0)])),
        GrayF32::from_fn(300, 200, |x, _| {
            image::Luma([if x % 2 == 0 { 1e30 } else { -1e30 }])
        }),
        GrayF32::from_fn(300, 200, |x, y| {
            image::Luma([(((x / 10) + (y / 10)) % 2) as f32 * 255.0])
        }),
    ];
    // A real board with NaN holes punched in it must still not panic.
    let cam = DistortedPinhole::new(640, 400, 500.0, [-0.1, 0.0, 0.0, 0.0, 0.0]);
    let board = BoardModel::paper(0.08, 0.85);
    let pb = PlacedBoard {
        board,
        sensor_from_board: board_pose(&mut rng, &board, (1.0, 1.2), (0.0, 0.0), 0.2, 0.3),
    };
    let mut img = render_camera(
        &cam,
        &CameraScene {
            boards: vec![pb],
            ..Default::default()
        },
        &mut rng,
    );
    for (k, p) in img.pixels_mut().enumerate() {
        if k % 37 == 0 {
            p.0[0] = f32::NAN;
        }
    }
    images.push(img);
    for img in &images {
        for o in &opts {
            let r = detect_checkerboard(img, &BOARD, o);
            if let Ok(d) = &r {
                // Whatever is returned must satisfy the documented invariants.
                assert!(
                    d.corners
                        .iter()
                        .all(|c| c.grid.0 >= 0 && (c.grid.0 as usize) < d.cols)
                );
                assert!(
                    d.corners
                        .iter()
                        .all(|c| c.pixel.x.is_finite() && c.pixel.y.is_finite())
                );
            }
        }
    }
    let bad = BoardSpec {
        inner_cols: 1,
        inner_rows: 6,
        square_m: 0.05,
    };
    assert!(matches!(
        detect_checkerboard(&images[4], &bad, &opts[0]),
        Err(DetectError::BadBoard { .. })
    ));
}

/// Timing by hand (not a timed test): `cargo test --release -- --ignored timing --nocapture`.
#[test]
#[ignore]
fn timing() {
    let cam = DistortedPinhole::rig_camera();
    let board = BoardModel::paper(0.08, 0.85);
    let mut rng = rng(3);
    let pb = PlacedBoard {
        board,
        sensor_from_board: camera_board_pose(&mut rng, &cam, &board, (2.0, 3.5)),
    };
    let scene = CameraScene {
        boards: vec![pb],
        clutter: clutter(&mut rng, cam.w, cam.h, 25),
        noise_sigma: 2.0 / 255.0,
        ..Default::default()
    };
    let scene = without_clutter_on(scene, &pb, &cam);
    let img = render_camera(&cam, &scene, &mut rng);
    let (proj, ls, mut lrng) = lidar_scene(3, (1.5, 3.0));
    let limg = render_lidar(&proj, &ls, &mut lrng);
    let empty = render_camera(
        &cam,
        &CameraScene {
            clutter: clutter(&mut rng, cam.w, cam.h, 40),
            noise_sigma: 2.0 / 255.0,
            ..Default::default()
        },
        &mut rng,
    );
    for (name, img, opts) in [
        ("camera 1920x1200", &img, DetectOptions::camera()),
        (
            "camera, no board (both passes)",
            &empty,
            DetectOptions::camera(),
        ),
        ("lidar 600x600", &limg, DetectOptions::lidar_intensity()),
    ] {
        let n = 10;
        let t = std::time::Instant::now();
        let mut found = 0;
        for _ in 0..n {
            found = detect_checkerboard(img, &BOARD, &opts)
                .map(|d| d.corners.len())
                .unwrap_or(0);
        }
        eprintln!(
            "{name}: {:.1} ms per call, {found} corners",
            t.elapsed().as_secs_f64() * 1e3 / n as f64
        );
    }
}

/// One truth corner of a simulator shot: (i, j), camera pixel if visible, LiDAR point if seen.
type FixtureCorner = (
    (i32, i32),
    Option<Vector2<f64>>,
    Option<nalgebra::Vector3<f64>>,
);

/// Truth corners of a `lidarcam sim checkerboard` shot, parsed from its `truth.toml` by hand
/// (only the `[[corner]]` fields are needed): (i, j), camera pixel if visible, LiDAR point.
fn fixture_truth(text: &str) -> Vec<FixtureCorner> {
    let nums = |s: &str| -> Vec<f64> {
        s.trim_matches(|c| c == '[' || c == ']' || c == ' ')
            .split(',')
            .filter_map(|x| x.trim().parse().ok())
            .collect()
    };
    let mut out = Vec::new();
    // The corner being read, with its camera_visible and lidar_visible flags.
    let mut cur: Option<(FixtureCorner, bool, bool)> = None;
    let flush = |cur: &mut Option<(FixtureCorner, bool, bool)>, out: &mut Vec<FixtureCorner>| {
        if let Some(((ij, cam, lid), cv, lv)) = cur.take() {
            out.push((ij, if cv { cam } else { None }, if lv { lid } else { None }));
        }
    };
    for line in text.lines() {
        let line = line.trim();
        if line == "[[corner]]" {
            flush(&mut cur, &mut out);
            cur = Some((((0, 0), None, None), false, false));
            continue;
        }
        let Some(c) = cur.as_mut() else { continue };
        let Some((k, v)) = line.split_once('=') else {
            continue;
        };
        let v = v.trim();
        match k.trim() {
            "i" => c.0.0.0 = v.parse().unwrap_or(0),
            "j" => c.0.0.1 = v.parse().unwrap_or(0),
            "camera_px" => {
                let n = nums(v);
                c.0.1 = (n.len() == 2).then(|| Vector2::new(n[0], n[1]));
            }
            "lidar_xyz" => {
                let n = nums(v);
                c.0.2 = (n.len() == 3).then(|| nalgebra::Vector3::new(n[0], n[1], n[2]));
            }
            "camera_visible" => c.1 = v == "true",
            "lidar_visible" => c.2 = v == "true",
            _ => {}
        }
    }
    flush(&mut cur, &mut out);
    out
}

/// The simulator's intensity-image projection (`lidar3d::SphericalProjection::pixel_of`):
/// azimuth from +x towards +y leftwards, elevation up, `half_az`/`half_el` degrees.
fn lidar_pixel(
    p: &nalgebra::Vector3<f64>,
    half_az_deg: f64,
    half_el_deg: f64,
    el_centre_deg: f64,
) -> Vector2<f64> {
    let (ha, he, ec) = (
        half_az_deg.to_radians(),
        half_el_deg.to_radians(),
        el_centre_deg.to_radians(),
    );
    let (az_step, el_step) = (2.0 * ha / 600.0, 2.0 * he / 600.0);
    let az = p.y.atan2(p.x);
    let el = p.z.atan2(p.x.hypot(p.y));
    Vector2::new((ha - az) / az_step - 0.5, (ec + he - el) / el_step - 0.5)
}

/// The simulator's sample shots, when present: `LIDARCAM_CHECKERBOARD_FIXTURES=DIR cargo test
/// --release -- --ignored fixtures --nocapture` (DIR holds one folder per shot).
#[test]
#[ignore]
fn simulator_fixtures() {
    let Ok(dir) = std::env::var("LIDARCAM_CHECKERBOARD_FIXTURES") else {
        eprintln!("LIDARCAM_CHECKERBOARD_FIXTURES not set");
        return;
    };
    let mut shots: Vec<_> = std::fs::read_dir(&dir)
        .expect("fixture dir")
        .flatten()
        .map(|e| e.path())
        .collect();
    shots.sort();
    for shot in shots {
        let Ok(text) = std::fs::read_to_string(shot.join("truth.toml")) else {
            continue;
        };
        let truth = fixture_truth(&text);
        let s128 = text.contains("model = \"spinning-");
        let (ha, he, ec) = if s128 {
            (45.0, 20.0, -5.0)
        } else {
            (35.2, 38.6, 0.0)
        };
        for (kind, file) in [
            (ImageKind::Camera, "image.png"),
            (ImageKind::LidarIntensity, "intensity.png"),
        ] {
            let img = image::open(shot.join(file)).expect("png");
            let gray = gray_f32(&img);
            let t0 = std::time::Instant::now();
            let r = detect_checkerboard(&gray, &BOARD, &DetectOptions::for_kind(kind));
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            let tr: Vec<((i32, i32), Vector2<f64>)> = truth
                .iter()
                .filter_map(|(ij, cam, lid)| match kind {
                    ImageKind::Camera => cam.map(|c| (*ij, c)),
                    ImageKind::LidarIntensity => lid.map(|p| (*ij, lidar_pixel(&p, ha, he, ec))),
                })
                .collect();
            match r {
                Ok(det) => {
                    let e = evaluate(&det, &tr);
                    let pl = det.placements(&BOARD);
                    eprintln!(
                        "{} {file}: {} corners of {} visible, rms {:.3} px, max {:.3} px, false {}, {} placements (truth among them: {}), {ms:.0} ms",
                        shot.file_name().unwrap().to_string_lossy(),
                        det.corners.len(),
                        tr.len(),
                        e.rms_px,
                        e.max_px,
                        e.false_corners,
                        pl.len(),
                        e.truth_placement.is_some_and(|p| pl.contains(&p))
                    );
                }
                Err(err) => eprintln!(
                    "{} {file}: {err} ({} visible, {ms:.0} ms)",
                    shot.file_name().unwrap().to_string_lossy(),
                    tr.len()
                ),
            }
        }
    }
}

/// Boards as printed and mounted: outer squares cut to half a square (as on OpenCV's sample
/// board), a thick dark frame round the pattern (with and without a white gap), a wide white
/// border, a larger grey panel; blurred and noisy. The full grid must be found, placed as the
/// truth, and refined to a fraction of a pixel; a half-turn-symmetric 7x5 board with a dark
/// frame gives exactly its two placements, the truth among them.
#[test]
fn boards_as_printed_are_found_whole_and_placed() {
    let cam = DistortedPinhole::rig_camera();
    let base = BoardModel::paper(0.08, 0.85);
    let cases = [
        (
            "cut outer squares, narrow margin, grey panel",
            BoardModel {
                outer_frac: 0.5,
                margin_m: 0.008,
                panel_m: 0.06,
                panel: 0.45,
                ..base
            },
        ),
        (
            "thick dark frame after a white gap",
            BoardModel {
                margin_m: 0.015,
                frame_m: 0.05,
                frame: 0.06,
                ..base
            },
        ),
        (
            "dark frame touching the squares, cut outer squares",
            BoardModel {
                outer_frac: 0.6,
                margin_m: 0.0,
                frame_m: 0.04,
                frame: 0.1,
                panel_m: 0.05,
                panel: 0.6,
                ..base
            },
        ),
        (
            "wide white border on a larger grey panel",
            BoardModel {
                margin_m: 0.12,
                panel_m: 0.1,
                panel: 0.35,
                ..base
            },
        ),
        (
            "7x5 board, dark frame, symmetric under a half turn",
            BoardModel {
                cols: 7,
                rows: 5,
                margin_m: 0.01,
                frame_m: 0.05,
                frame: 0.05,
                ..base
            },
        ),
    ];
    for (k, (what, board)) in cases.iter().enumerate() {
        for seed in [1u64, 2] {
            let seed = 300 + 10 * k as u64 + seed;
            let mut rng = rng(seed);
            let spec = BoardSpec {
                inner_cols: board.cols,
                inner_rows: board.rows,
                square_m: board.square_m,
            };
            let dist = if seed.is_multiple_of(2) {
                (1.4, 2.2)
            } else {
                (2.2, 3.2)
            };
            let pb = PlacedBoard {
                board: *board,
                sensor_from_board: camera_board_pose(&mut rng, &cam, board, dist),
            };
            let scene = CameraScene {
                boards: vec![pb],
                clutter: clutter(&mut rng, cam.w, cam.h, 20),
                noise_sigma: 3.0 / 255.0,
                blur_sigma: if seed.is_multiple_of(2) { 1.5 } else { 1.0 },
                ..Default::default()
            };
            let scene = without_clutter_on(scene, &pb, &cam);
            let img = render_camera(&cam, &scene, &mut rng);
            let truth = pb.truth(&cam);
            let what = format!("{what} (seed {seed})");
            let det = detect_checkerboard(&img, &spec, &DetectOptions::camera())
                .unwrap_or_else(|e| panic!("{what}: {e}"));
            let e = evaluate(&det, &truth);
            assert_no_false(&e, &what);
            assert_eq!(det.corners.len(), truth.len(), "{what}: {e:?}");
            let pl = det.placements(&spec);
            let symmetric = (board.cols + board.rows) % 2 == 0;
            assert_eq!(pl.len(), if symmetric { 2 } else { 1 }, "{what}: {pl:?}");
            assert!(pl.contains(&e.truth_placement.unwrap()), "{what}: {pl:?}");
            assert!(e.rms_px < 0.15, "{what}: rms {:.3} px", e.rms_px);
            eprintln!(
                "{what}: {} corners, rms {:.4} px, max {:.4} px",
                det.corners.len(),
                e.rms_px,
                e.max_px
            );
        }
    }
}

/// What a photo adds to a render, for [`photo_case`].
#[derive(Debug, Clone, Copy, PartialEq)]
struct PhotoEffects {
    glare: bool,
    jpeg_quality: Option<u8>,
    hands: usize,
    /// The sRGB tone curve on the light (a real camera's), instead of linear values.
    srgb: bool,
    /// No sensor noise (to isolate what another effect does).
    noiseless: bool,
}

const CLEAN: PhotoEffects = PhotoEffects {
    glare: false,
    jpeg_quality: None,
    hands: 0,
    srgb: false,
    noiseless: false,
};

/// Outcome of one photo-like render against the truth.
#[derive(Debug)]
struct PhotoOutcome {
    eval: Option<Eval>,
    /// Corners that must be found: a square inside the image, no glare clipping within a
    /// square of them, no hand within 0.8 square.
    must_find: Vec<(i32, i32)>,
    missed: Vec<(i32, i32)>,
    /// Corners under the glare (some clipping within a square) and those of them reported.
    under_glare: usize,
    reported_under_glare: usize,
}

/// A hand-held board at 0.9-2 m before the rig camera, mildly tilted, blurred by 1 px and
/// noisy, with the given effects (same pose and clutter for every effect set of one seed).
fn photo_case(seed: u64, fx: PhotoEffects) -> PhotoOutcome {
    let cam = DistortedPinhole::rig_camera();
    let board = BoardModel {
        margin_m: 0.03,
        ..BoardModel::paper(0.08, 0.85)
    };
    let mut rng = rng(seed);
    let pose = loop {
        let pose = board_pose(&mut rng, &board, (0.9, 2.0), (0.3, 0.2), 0.5, 0.6);
        let pb = PlacedBoard {
            board,
            sensor_from_board: pose,
        };
        if board_inside(&pb, &cam, 150.0) {
            break pose;
        }
    };
    let pb = PlacedBoard {
        board,
        sensor_from_board: pose,
    };
    let mut effects_rng = super::test_support::rng(seed ^ 0x9e37_79b9);
    let glare = glare_on(&mut effects_rng, &pb, &cam);
    let hands = hands_on(&mut effects_rng, &pb, &cam, 2, (0.03, 0.11));
    let scene = CameraScene {
        boards: vec![pb],
        clutter: clutter(&mut rng, cam.w, cam.h, 15),
        noise_sigma: if fx.noiseless { 0.0 } else { 2.0 / 255.0 },
        blur_sigma: 0.8,
        tone_curve: if fx.srgb {
            crate::camera::ToneCurve::Srgb
        } else {
            crate::camera::ToneCurve::Linear
        },
        glare: if fx.glare { vec![glare] } else { vec![] },
        hands: hands.iter().take(fx.hands).cloned().collect(),
        jpeg_quality: fx.jpeg_quality,
        ..Default::default()
    };
    let scene = without_clutter_on(scene, &pb, &cam);
    let img = render_camera(&cam, &scene, &mut rng);
    let truth = pb.truth(&cam);
    let (w, h) = (cam.w as f64, cam.h as f64);
    let clipped_near = |ij: (i32, i32), p: &Vector2<f64>| {
        if !fx.glare {
            return false;
        }
        let s = pb.square_px(&cam, ij.0, ij.1);
        (-4..=4).any(|a| {
            (-4..=4).any(|b| {
                let q = p + Vector2::new(a as f64, b as f64) * (s / 4.0);
                board.light + glare.at(q.x, q.y) >= 1.0
            })
        })
    };
    let mut must_find = Vec::new();
    let mut under = Vec::new();
    for (ij, p) in &truth {
        let s = pb.square_px(&cam, ij.0, ij.1);
        let hidden = scene.hands.iter().any(|hd| hd.near(p, 0.8 * s));
        let clipped = clipped_near(*ij, p);
        if clipped {
            under.push(*ij);
        }
        if !hidden && !clipped && p.x > s && p.y > s && p.x < w - 1.0 - s && p.y < h - 1.0 - s {
            must_find.push(*ij);
        }
    }
    let eval = detect_checkerboard(&img, &BOARD, &DetectOptions::camera())
        .ok()
        .map(|d| evaluate(&d, &truth));
    let missed = match &eval {
        Some(e) => must_find
            .iter()
            .filter(|t| !e.found.contains(t))
            .copied()
            .collect(),
        None => must_find.clone(),
    };
    let reported_under_glare = eval
        .as_ref()
        .map_or(0, |e| e.found.iter().filter(|t| under.contains(t)).count());
    PhotoOutcome {
        eval,
        must_find,
        missed,
        under_glare: under.len(),
        reported_under_glare,
    }
}

#[test]
#[ignore = "measurement: prints the detector's figures on photo-like renders"]
fn photo_effects_survey() {
    let sets = [
        ("clean", CLEAN),
        (
            "glare",
            PhotoEffects {
                glare: true,
                ..CLEAN
            },
        ),
        (
            "jpeg 75",
            PhotoEffects {
                jpeg_quality: Some(75),
                ..CLEAN
            },
        ),
        ("hands", PhotoEffects { hands: 2, ..CLEAN }),
        (
            "all",
            PhotoEffects {
                glare: true,
                jpeg_quality: Some(75),
                hands: 2,
                ..CLEAN
            },
        ),
    ];
    for (name, fx) in sets {
        let (mut found, mut sq, mut n, mut max, mut missed, mut must, mut falses) =
            (0, 0.0, 0usize, 0f64, 0, 0, 0);
        let (mut under, mut rep_under) = (0, 0);
        let seeds = 700..712u64;
        for seed in seeds.clone() {
            let o = photo_case(seed, fx);
            must += o.must_find.len();
            missed += o.missed.len();
            under += o.under_glare;
            rep_under += o.reported_under_glare;
            if let Some(e) = &o.eval {
                found += 1;
                sq += e.rms_px * e.rms_px * e.found.len() as f64;
                n += e.found.len();
                max = max.max(e.max_px);
                falses += e.false_corners;
            }
            eprintln!(
                "  {name} seed {seed}: {:?} missed {:?}",
                o.eval
                    .as_ref()
                    .map(|e| (e.found.len(), e.rms_px, e.max_px, e.false_corners)),
                o.missed
            );
        }
        eprintln!(
            "{name}: detected {found}/{}, corners {n}, rms {:.4} px, max {:.4} px, false {falses}, missed {missed}/{must}, under glare reported {rep_under}/{under}",
            seeds.count(),
            (sq / n.max(1) as f64).sqrt(),
            max
        );
    }
}

/// Summary of [`photo_case`] over seeds: corners found, their RMS and largest error (px).
fn photo_summary(seeds: std::ops::Range<u64>, fx: PhotoEffects, what: &str) -> (usize, f64, f64) {
    let (mut n, mut sq, mut max) = (0usize, 0.0, 0f64);
    for seed in seeds {
        let o = photo_case(seed, fx);
        let what = format!("{what} (seed {seed})");
        let e = o
            .eval
            .unwrap_or_else(|| panic!("{what}: no board; must find {:?}", o.must_find));
        assert_no_false(&e, &what);
        assert!(o.missed.is_empty(), "{what}: missed {:?}", o.missed);
        n += e.found.len();
        sq += e.rms_px * e.rms_px * e.found.len() as f64;
        max = max.max(e.max_px);
        eprintln!(
            "{what}: {} corners (must find {}), rms {:.4} px, max {:.4} px, under glare {} reported of {}",
            e.found.len(),
            o.must_find.len(),
            e.rms_px,
            e.max_px,
            o.reported_under_glare,
            o.under_glare
        );
    }
    (n, (sq / n.max(1) as f64).sqrt(), max)
}

/// A glare blob whose core clips to white: every corner with no clipping within a square of
/// it is found, none is more than 0.3 px off, and those under the core are dropped (a corner
/// reported under the glare is held to the same 0.3 px).
#[test]
fn glare_keeps_the_visible_corners_and_drops_the_washed_out_ones() {
    let glare = PhotoEffects {
        glare: true,
        ..CLEAN
    };
    let (n, rms, max) = photo_summary(700..706, glare, "glare");
    assert!(max <= 0.3, "largest corner error {max:.3} px");
    assert!(rms < 0.1, "rms {rms:.3} px");
    // The glare hides a real share of the board (else the test tests nothing).
    assert!(n < 6 * 54 * 9 / 10, "{n} corners found");
}

/// JPEG at quality 75 (8x8 blocking, ringing at the edges): the same boards as clean renders
/// are found whole, no false corner, and the RMS error within 1.5x the clean one.
#[test]
fn jpeg_artefacts_keep_corners_within_one_and_a_half_clean_errors() {
    let (n_clean, rms_clean, _) = photo_summary(700..704, CLEAN, "clean");
    let jpeg = PhotoEffects {
        jpeg_quality: Some(75),
        ..CLEAN
    };
    let (n, rms, max) = photo_summary(700..704, jpeg, "jpeg 75");
    assert_eq!(n, n_clean);
    assert!(
        rms <= 1.5 * rms_clean,
        "rms {rms:.4} px, clean {rms_clean:.4} px"
    );
    assert!(max < 0.3, "max {max:.3} px");
}

/// The sRGB tone curve a real camera applies moves no corner: on the same noiseless renders,
/// the corners found with the curve are those found in linear light to within 0.05 px on
/// average (a saddle's position is where its two edges cross, and a monotone curve keeps every
/// edge where it is), and every corner is still found.
#[test]
fn corners_are_unbiased_under_the_srgb_tone_curve() {
    let linear = PhotoEffects {
        noiseless: true,
        ..CLEAN
    };
    let srgb = PhotoEffects {
        srgb: true,
        ..linear
    };
    let mut shifts = Vec::new();
    for seed in 700..704 {
        let a = photo_case(seed, linear)
            .eval
            .expect("a board in linear light");
        let b = photo_case(seed, srgb)
            .eval
            .expect("a board through the curve");
        assert_eq!(a.found.len(), b.found.len(), "seed {seed}");
        for (ij, e) in &b.errors {
            let (_, e0) = a
                .errors
                .iter()
                .find(|(k, _)| k == ij)
                .expect("the same corner");
            shifts.push(e - e0);
        }
    }
    let n = shifts.len() as f64;
    let mean_shift = shifts.iter().map(|d| d.norm()).sum::<f64>() / n;
    let bias = shifts.iter().sum::<Vector2<f64>>() / n;
    eprintln!(
        "{} corners: mean shift {mean_shift:.4} px, mean vector {:.4} px",
        shifts.len(),
        bias.norm()
    );
    assert!(mean_shift < 0.05, "mean shift {mean_shift:.4} px");
    assert!(bias.norm() < 0.05, "bias {:.4} px", bias.norm());
}

/// Two hands holding the board by its edges (the thumb sometimes over an outer corner's
/// squares), then everything at once: glare, hands and JPEG 75.
#[test]
fn hands_and_all_photo_effects_give_no_mislocated_corner() {
    let hands = PhotoEffects { hands: 2, ..CLEAN };
    let (n, _, max) = photo_summary(706..709, hands, "hands");
    assert!(max < 0.3, "max {max:.3} px");
    assert!(n < 3 * 54, "the hands hide no corner: {n}");
    let all = PhotoEffects {
        glare: true,
        jpeg_quality: Some(75),
        hands: 2,
        ..CLEAN
    };
    let (_, rms, max) = photo_summary(706..709, all, "all");
    assert!(max <= 0.3, "max {max:.3} px");
    assert!(rms < 0.1, "rms {rms:.3} px");
}
