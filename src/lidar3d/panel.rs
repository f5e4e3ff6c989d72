//! A calibration board found by its panel's outline in the rings of a sparse spinning LiDAR.
//!
//! A VLP-16's rings are 2 degrees apart: 9-21 cm on a board 2.5-6 m away, more than a 100 mm
//! square, so its intensity image shows no checkerboard. What it does resolve is the panel
//! the print is mounted on: a plane, and on every ring that crosses it a run of returns whose
//! two ends lie on the panel's border. With the panel's size known, the board's pose follows:
//! the plane from all its points (RANSAC, then least squares), and its position and angle in
//! the plane from a rectangle fitted to the ring ends, as the common target-based LiDAR tools
//! do (the board tilted, about 45 degrees, so that rings cut all four edges).
//!
//! Two biases are removed on the way. A ring's last return lies inside the edge, by up to one
//! azimuth step: the end is pushed outward by the expected gap, `step / (N + 1)` for `N`
//! merged revolutions at random phases (estimated from the run's own spacing). Range noise
//! (1.5 cm) is removed from every point by lifting it along its ray onto the fitted plane.
//!
//! Where the board is to be looked for comes from the caller (the camera's view of the board
//! through the rig's nominal extrinsic): the search is a box around it, the panel's size grown
//! by a margin that covers a few degrees of error at the board's distance.
//!
//! Not for: LiDARs dense enough to see the squares (see [`crate::lidar3d::board`]).

use nalgebra::{DVector, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;

use crate::calib::lm;
use crate::geometry::Pose3;
use crate::lidar3d::FiringPattern;
use crate::lidar3d::board::{Plane, PlaneFrame};
use crate::pointcloud::PointCloud;

/// The board's pose from its panel, and how well the panel fitted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PanelFit {
    /// The board frame (corner (0, 0) of the pattern at the origin, z away from the sensor).
    pub lidar_from_board: Pose3,
    pub plane: Plane,
    /// Points on the panel's plane.
    pub plane_points: usize,
    /// Rings crossing the panel, and the ring ends the rectangle was fitted to.
    pub rings: usize,
    pub edge_points: usize,
    /// RMS distance of the ring ends from the fitted outline, metres.
    pub edge_rms_m: f64,
    /// RMS distance of the plane's points from it, metres.
    pub plane_rms_m: f64,
    /// Ring ends on each side of the panel: x0 (left in board x), x1, y0, y1.
    pub ends_per_side: [usize; 4],
}

/// Why the panel was not found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PanelError {
    #[error(
        "only {points} cloud points near where the camera puts the board (expected its panel there: are the rig's nominal poses and the board size right?)"
    )]
    TooFewPoints { points: usize },
    #[error(
        "no plane facing the sensor near where the camera puts the board ({points} points searched)"
    )]
    NoPlane { points: usize },
    #[error(
        "only {rings} rings cross the panel (at least 3 are needed); bring the board nearer or tilt it"
    )]
    TooFewRings { rings: usize },
    #[error(
        "the rings cut only {sides} of the panel's four edges; turn the board about its normal (about 45 degrees) so that every edge is cut"
    )]
    EdgesNotCut { sides: usize },
    #[error(
        "the panel's outline does not fit its ring ends ({rms_mm:.0} mm RMS, at most {limit_mm:.0} mm): wrong panel size in the rig, or the board touches something"
    )]
    OutlineMisfit { rms_mm: f64, limit_mm: f64 },
}

/// A fitted rectangle in the plane frame: centre and angle, the ring ends it kept, their
/// RMS distance from its outline and how many lie on each side.
#[derive(Debug, Clone)]
struct Rectangle {
    params: DVector<f64>,
    used: Vec<bool>,
    rms: f64,
    ends_per_side: [usize; 4],
}

impl Rectangle {
    /// A plane-frame point in the rectangle's own frame (centred, axis-aligned).
    fn local(x: &DVector<f64>, q: &Point2<f64>) -> (f64, f64) {
        let (c, s) = (x[2].cos(), x[2].sin());
        let d = q - Point2::new(x[0], x[1]);
        (c * d.x + s * d.y, -s * d.x + c * d.y)
    }

    /// The side (0: x = -hw, 1: x = +hw, 2: y = -hh, 3: y = +hh) nearest a point, and the
    /// point's offset from its line along the outward normal.
    fn nearest_side(x: &DVector<f64>, q: &Point2<f64>, hw: f64, hh: f64) -> (usize, f64) {
        let (u, v) = Self::local(x, q);
        [
            (0, -hw - u, v.abs() - hh),
            (1, u - hw, v.abs() - hh),
            (2, -hh - v, u.abs() - hw),
            (3, v - hh, u.abs() - hw),
        ]
        .iter()
        .map(|&(side, off, beyond)| (side, off, off.hypot(beyond.max(0.0))))
        .min_by(|a, b| a.2.total_cmp(&b.2))
        .map(|(side, off, _)| (side, off))
        .unwrap_or((0, 0.0))
    }

    /// Fits the rectangle to ring ends from `start`: ends assigned to their nearest side and
    /// reassigned after each solve; outliers (beyond 3 RMS, at least 3 cm) dropped once the
    /// assignment has settled.
    fn fit(ends: &[Point2<f64>], hw: f64, hh: f64, start: DVector<f64>) -> Rectangle {
        let mut params = start;
        let mut used = vec![true; ends.len()];
        let mut rms = f64::INFINITY;
        for round in 0..8 {
            let chosen: Vec<(usize, Point2<f64>)> = ends
                .iter()
                .zip(&used)
                .filter(|(_, u)| **u)
                .map(|(q, _)| (Self::nearest_side(&params, q, hw, hh).0, *q))
                .collect();
            if chosen.len() < 4 {
                break;
            }
            let residuals = |x: &DVector<f64>| {
                DVector::from_iterator(
                    chosen.len(),
                    chosen.iter().map(|(side, q)| {
                        let (u, v) = Self::local(x, q);
                        match side {
                            0 => -hw - u,
                            1 => u - hw,
                            2 => -hh - v,
                            _ => v - hh,
                        }
                    }),
                )
            };
            params = lm::minimize(&residuals, params.clone()).params;
            let r = residuals(&params);
            rms = (r.norm_squared() / r.len() as f64).sqrt();
            if round >= 1 {
                // A band that narrows to a robust one (the median absolute residual, as a
                // sigma): a ring cut short by something in front of the panel, or running on
                // onto the stand behind its edge, must not pull the outline.
                let all: Vec<f64> = ends
                    .iter()
                    .map(|q| Self::nearest_side(&params, q, hw, hh).1.abs())
                    .collect();
                let mut abs: Vec<f64> = all.clone();
                abs.sort_by(f64::total_cmp);
                let robust = (3.0 * 1.4826 * abs[abs.len() / 2]).max(0.03);
                let limit = match round {
                    1 => robust.max(0.12),
                    2 => robust.max(0.06),
                    _ => robust,
                };
                for (a, u) in all.iter().zip(used.iter_mut()) {
                    *u = *a < limit;
                }
            }
        }
        let mut ends_per_side = [0usize; 4];
        for (q, _) in ends.iter().zip(&used).filter(|(_, u)| **u) {
            ends_per_side[Self::nearest_side(&params, q, hw, hh).0] += 1;
        }
        Rectangle {
            params,
            used,
            rms,
            ends_per_side,
        }
    }

    /// How well the fit explains its ends: the RMS of those kept, with every dropped end
    /// counted as a 3 cm miss (so dropping half the ends is no way to a small RMS).
    fn score(&self) -> f64 {
        let kept = self.used.iter().filter(|&&u| u).count() as f64;
        let dropped = self.used.len() as f64 - kept;
        if !self.rms.is_finite() || kept == 0.0 {
            return f64::INFINITY;
        }
        ((self.rms.powi(2) * kept + 0.03f64.powi(2) * dropped) / (kept + dropped)).sqrt()
    }

    /// Whether a plane-frame point lies inside, grown by `pad`.
    fn contains(&self, q: &Point2<f64>, hw: f64, hh: f64, pad: f64) -> bool {
        let (u, v) = Self::local(&self.params, q);
        u.abs() <= hw + pad && v.abs() <= hh + pad
    }
}

/// The two ends of every ring's longest run of `points` (indices into the cloud), pushed
/// outward by the expected gap to the edge and lifted onto `plane`, in `frame`'s 2D
/// coordinates; and the number of rings with a run. `keep(q)` filters ends (the search box).
fn ring_ends(
    cloud: &PointCloud,
    points: &[usize],
    plane: &Plane,
    frame: &PlaneFrame,
    firing: &FiringPattern,
    az_ref: f64,
    keep: &dyn Fn(&Point3<f64>) -> bool,
) -> (usize, Vec<Point2<f64>>) {
    let elevations: Vec<f64> = firing
        .elevations_deg
        .iter()
        .map(|e| e.to_radians())
        .collect();
    // Rings: the cloud's ring field, else the nearest beam of the table.
    let ring_of = |k: usize, p: &Point3<f64>| -> usize {
        if let Some(r) = cloud.ring.as_ref() {
            return r[k] as usize;
        }
        let el = p.z.atan2(p.x.hypot(p.y));
        (0..elevations.len())
            .min_by(|&a, &b| {
                (elevations[a] - el)
                    .abs()
                    .total_cmp(&(elevations[b] - el).abs())
            })
            .unwrap_or(0)
    };
    // Azimuths relative to the panel's direction, so no run straddles the +-pi seam.
    let wrap = |a: f64| {
        let d = (a - az_ref).rem_euclid(std::f64::consts::TAU);
        if d > std::f64::consts::PI {
            d - std::f64::consts::TAU
        } else {
            d
        }
    };
    let mut by_ring: std::collections::BTreeMap<usize, Vec<(f64, Point3<f64>)>> =
        std::collections::BTreeMap::new();
    for &k in points {
        let p = cloud.points[k];
        by_ring
            .entry(ring_of(k, &p))
            .or_default()
            .push((wrap(p.y.atan2(p.x)), p));
    }
    let step = firing.azimuth_step();
    let mut ends = Vec::new();
    let mut rings = 0;
    for (_, mut hits) in by_ring {
        hits.sort_by(|a, b| a.0.total_cmp(&b.0));
        // The longest run without a gap of more than 3 steps (a dropout or two on dark
        // squares does not split it; something in front of the panel does).
        let mut best = (0usize, 0usize);
        let mut start = 0;
        for k in 1..=hits.len() {
            if k == hits.len() || hits[k].0 - hits[k - 1].0 > 3.0 * step {
                if k - start > best.1 - best.0 {
                    best = (start, k);
                }
                start = k;
            }
        }
        let run = &hits[best.0..best.1];
        if run.len() < 4 {
            continue;
        }
        rings += 1;
        let mut gaps: Vec<f64> = run.windows(2).map(|w| w[1].0 - w[0].0).collect();
        gaps.sort_by(f64::total_cmp);
        let median_gap = gaps[gaps.len() / 2].max(1e-9);
        let merged = (step / median_gap).round().clamp(1.0, 100.0);
        let push = step / (merged + 1.0);
        for (p, outward) in [(run[0].1, -push), (run[run.len() - 1].1, push)] {
            // The ray rotated about the sensor's axis by the expected gap, onto the plane.
            let dir = Rotation3::from_axis_angle(&Vector3::z_axis(), outward) * p.coords;
            if let Some(q) = plane.intersect_ray(&dir)
                && keep(&q)
            {
                ends.push(frame.to_2d(&q));
            }
        }
    }
    (rings, ends)
}

/// Finds the panel near `predicted` (the board frame's pose in the LiDAR frame, from the
/// camera) and fits the board's pose to it. `outline` is the panel's extent in board
/// coordinates (x0, y0, x1, y1), `firing` the LiDAR's firing pattern (its azimuth step and
/// beam elevations). Deterministic for a `seed`.
///
/// Two rounds: the first finds the plane (RANSAC in the search box) and the rectangle; the
/// second refits the plane to the points inside the rectangle only (the floor or a wall
/// within the RANSAC band near the panel's edge would tilt it) and the rectangle to the ring
/// runs inside it.
pub fn fit_panel(
    cloud: &PointCloud,
    predicted: &Pose3,
    outline: [f64; 4],
    firing: &FiringPattern,
    seed: u64,
) -> Result<PanelFit, PanelError> {
    let [x0, y0, x1, y1] = outline;
    let (hw, hh) = (0.5 * (x1 - x0), 0.5 * (y1 - y0));
    let panel_centre_board = Point3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0);
    let centre_guess = predicted * panel_centre_board;
    let distance = centre_guess.coords.norm();
    // A box around the predicted panel: 25 cm plus 4 degrees at its distance each way.
    let grow = 0.25 + 4f64.to_radians() * distance;
    let to_board = predicted.inverse();
    let in_box = |b: &Point3<f64>, g: f64| {
        b.x > x0 - g && b.x < x1 + g && b.y > y0 - g && b.y < y1 + g && b.z.abs() < g
    };
    let near: Vec<usize> = (0..cloud.points.len())
        .filter(|&k| {
            let p = &cloud.points[k];
            p.x.is_finite() && p.y.is_finite() && p.z.is_finite() && in_box(&(to_board * p), grow)
        })
        .collect();
    if near.len() < 30 {
        return Err(PanelError::TooFewPoints { points: near.len() });
    }
    let pts: Vec<Point3<f64>> = near.iter().map(|&k| cloud.points[k]).collect();
    // The plane: RANSAC over the points where the panel is predicted (its outline grown by
    // 10 cm plus 2 degrees at its distance), scored on those points only, so that a larger
    // surface elsewhere in the box (a wall, a cabinet's face) cannot win.
    let core_grow = 0.10 + 2f64.to_radians() * distance;
    let core: Vec<Point3<f64>> = pts
        .iter()
        .copied()
        .filter(|p| in_box(&(to_board * p), core_grow))
        .collect();
    if core.len() < 30 {
        return Err(PanelError::TooFewPoints { points: core.len() });
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let predicted_normal = predicted.rotation * Vector3::z();
    let facing = |plane: &Plane| plane.normal.dot(&-predicted_normal) > 30f64.to_radians().cos();
    let (plane, inliers) = Plane::ransac(&core, 0.04, 400, &mut rng)
        .filter(|(plane, inl)| inl.len() >= 30 && facing(plane))
        .ok_or(PanelError::NoPlane { points: core.len() })?;
    let _ = inliers;
    let mut plane = plane;
    // Every point of the box within the plane's band is a candidate panel point.
    let inliers: Vec<usize> = (0..pts.len())
        .filter(|&i| plane.distance(&pts[i]).abs() < 0.04)
        .collect();
    let mut on_plane: Vec<usize> = inliers.iter().map(|&i| near[i]).collect();
    let az_ref = centre_guess.y.atan2(centre_guess.x);
    // Ring ends count only near where the panel is predicted: a run on the stand's foot or
    // another surface within the plane's band elsewhere in the box is not the panel's.
    let keep = |q: &Point3<f64>| in_box(&(to_board * q), core_grow);
    let mut rectangle: Option<Rectangle> = None;
    let mut frame = PlaneFrame::new(&plane, &centre_guess, &(predicted.rotation * Vector3::x()))
        .ok_or(PanelError::NoPlane { points: pts.len() })?;
    let mut rings = 0;
    for round in 0..2 {
        if let Some(rect) = &rectangle {
            // Round 2: the points inside the rectangle (2 cm in), the plane refitted to them.
            let inside: Vec<usize> = on_plane
                .iter()
                .copied()
                .filter(|&k| {
                    plane
                        .intersect_ray(&cloud.points[k].coords)
                        .is_some_and(|q| rect.contains(&frame.to_2d(&q), hw, hh, -0.02))
                })
                .collect();
            let chosen: Vec<Point3<f64>> = inside.iter().map(|&k| cloud.points[k]).collect();
            let refit = Plane::fit(&chosen).ok_or(PanelError::NoPlane {
                points: chosen.len(),
            })?;
            // The points of the panel: within the band of the refitted plane, inside the
            // rectangle grown by 5 cm (the ring ends lie just inside its edges).
            let band = 0.04;
            let old_frame = frame;
            let old_rect = rect.clone();
            plane = refit;
            on_plane = near
                .iter()
                .copied()
                .filter(|&k| {
                    let p = &cloud.points[k];
                    plane.distance(p).abs() < band
                        && plane
                            .intersect_ray(&p.coords)
                            .is_some_and(|q| old_rect.contains(&old_frame.to_2d(&q), hw, hh, 0.05))
                })
                .collect();
            // The old rectangle's centre and axis carried into the new plane's frame.
            let centre3 = old_frame.to_3d(&Point2::new(old_rect.params[0], old_rect.params[1]));
            let (c, s) = (old_rect.params[2].cos(), old_rect.params[2].sin());
            let axis = old_frame.e1 * c + old_frame.e2 * s;
            frame = PlaneFrame::new(&plane, &centre3, &axis)
                .ok_or(PanelError::NoPlane { points: pts.len() })?;
        }
        let (r, ends) = ring_ends(cloud, &on_plane, &plane, &frame, firing, az_ref, &keep);
        rings = r;
        if rings < 3 {
            return Err(PanelError::TooFewRings { rings });
        }
        rectangle = Some(match round {
            // Several starts (the ends' centroid and the predicted centre, the predicted angle
            // and up to 17 degrees either way): a wrong assignment of ends to sides near a
            // corner is a local minimum; the fit whose ends lie closest wins.
            0 => {
                let centroid = ends
                    .iter()
                    .fold(Vector3::zeros(), |a, e| a + e.coords.push(0.0))
                    / ends.len().max(1) as f64;
                let mut best: Option<Rectangle> = None;
                for (cx, cy) in [(centroid.x, centroid.y), (0.0, 0.0)] {
                    for angle in [0.0, -0.15, 0.15, -0.3, 0.3] {
                        let r = Rectangle::fit(
                            &ends,
                            hw,
                            hh,
                            DVector::from_column_slice(&[cx, cy, angle]),
                        );
                        if best.as_ref().is_none_or(|b| r.score() < b.score()) {
                            best = Some(r);
                        }
                    }
                }
                best.expect("starts tried")
            }
            // The frame was built on the previous rectangle's centre and axis.
            _ => Rectangle::fit(&ends, hw, hh, DVector::from_column_slice(&[0.0, 0.0, 0.0])),
        });
    }
    let rect = rectangle.expect("two rounds ran");
    // Every edge must be cut by a ring (one end fixes an edge's line, given the others).
    let cut = rect.ends_per_side.iter().filter(|&&n| n >= 1).count();
    if cut < 4 {
        return Err(PanelError::EdgesNotCut { sides: cut });
    }
    // Ring ends fit a right panel to a few millimetres (the range noise is lifted out, the
    // azimuth step corrected); 15 mm is a misread edge or a wrong size.
    let limit = 0.015;
    if rect.rms.is_nan() || rect.rms > limit {
        return Err(PanelError::OutlineMisfit {
            rms_mm: rect.rms * 1e3,
            limit_mm: limit * 1e3,
        });
    }
    let plane_rms_m = (on_plane
        .iter()
        .map(|&k| plane.distance(&cloud.points[k]).powi(2))
        .sum::<f64>()
        / on_plane.len().max(1) as f64)
        .sqrt();
    // The board frame: x along the rectangle's angle, z away from the sensor (PlaneFrame's
    // (e1, e2) has a board's handedness seen from the front, so this is a rotation).
    let (c, s) = (rect.params[2].cos(), rect.params[2].sin());
    let bx = frame.e1 * c + frame.e2 * s;
    let by = -frame.e1 * s + frame.e2 * c;
    let rotation = Rotation3::from_basis_unchecked(&[bx, by, bx.cross(&by)]);
    let centre = frame.to_3d(&Point2::new(rect.params[0], rect.params[1]));
    let origin = centre.coords - bx * panel_centre_board.x - by * panel_centre_board.y;
    Ok(PanelFit {
        lidar_from_board: Pose3::from_parts(
            Translation3::from(origin),
            UnitQuaternion::from_rotation_matrix(&rotation),
        ),
        plane,
        plane_points: on_plane.len(),
        rings,
        edge_points: rect.used.iter().filter(|&&u| u).count(),
        edge_rms_m: rect.rms,
        plane_rms_m,
        ends_per_side: rect.ends_per_side,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation_error_deg;
    use crate::lidar3d::Lidar3dModel;
    use crate::sim::checkerboard::{CheckerboardSimConfig, simulate_checkerboard};

    /// The panel's pose against the simulator's truth on six VLP-16 shots 2.5-6 m away, from
    /// a prediction 7 cm and 3 degrees off (as the camera through a nominal extrinsic gives
    /// it): within 0.3 degrees and 5 mm at the pattern's centre, every shot.
    #[test]
    fn the_panel_gives_the_board_pose_of_a_vlp16_shot() {
        let firing = Lidar3dModel::Vlp16.firing().unwrap();
        for shot in 0..6 {
            let mut config = CheckerboardSimConfig::panel_session(Lidar3dModel::Vlp16, 3);
            config.shot = shot;
            config.samples_per_side = 1;
            let s = simulate_checkerboard(&config);
            let truth = s.truth.base_from_lidar.to_pose().unwrap().inverse()
                * s.truth.base_from_board.to_pose().unwrap();
            let nudge = Pose3::from_parts(
                Translation3::new(0.05, -0.04, 0.03),
                UnitQuaternion::from_euler_angles(0.03, -0.02, 0.04),
            );
            let fit = fit_panel(
                &s.cloud,
                &(truth * nudge),
                s.truth.board.panel_outline(),
                &firing,
                1,
            )
            .unwrap_or_else(|e| panic!("shot {shot}: {e}"));
            let rot = rotation_error_deg(&fit.lidar_from_board.rotation, &truth.rotation);
            let centre = Point3::new(0.35, 0.25, 0.0);
            let at_centre = (fit.lidar_from_board * centre - truth * centre).norm();
            assert!(
                rot < 0.3 && at_centre < 0.005,
                "shot {shot}: {rot:.3} deg, {:.1} mm; {fit:?}",
                at_centre * 1e3
            );
            assert!(fit.ends_per_side.iter().all(|&n| n >= 2), "{fit:?}");
        }
    }

    /// A panel size that is wrong, and a place where there is no panel, are refused.
    #[test]
    fn a_wrong_panel_size_or_place_is_refused() {
        let mut config = CheckerboardSimConfig::panel_session(Lidar3dModel::Vlp16, 5);
        config.samples_per_side = 1;
        let s = simulate_checkerboard(&config);
        let truth = s.truth.base_from_lidar.to_pose().unwrap().inverse()
            * s.truth.base_from_board.to_pose().unwrap();
        let firing = Lidar3dModel::Vlp16.firing().unwrap();
        let [x0, y0, x1, y1] = s.truth.board.panel_outline();
        assert!(fit_panel(&s.cloud, &truth, [x0, y0, x1, y1], &firing, 1).is_ok());
        // A panel said to be 30 cm wider than it is does not fit its ring ends.
        let wrong = fit_panel(&s.cloud, &truth, [x0 - 0.15, y0, x1 + 0.15, y1], &firing, 1);
        assert!(
            matches!(
                wrong,
                Err(PanelError::OutlineMisfit { .. } | PanelError::EdgesNotCut { .. })
            ),
            "{wrong:?}"
        );
        // Nothing where the camera puts the board.
        let away = truth * Pose3::translation(0.0, 0.0, -1.5);
        let nothing = fit_panel(&s.cloud, &away, [x0, y0, x1, y1], &firing, 1);
        assert!(
            matches!(
                nothing,
                Err(PanelError::TooFewPoints { .. } | PanelError::NoPlane { .. })
            ),
            "{nothing:?}"
        );
    }
}
