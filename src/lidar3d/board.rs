//! A checkerboard in a point cloud: its plane (RANSAC, then least squares), rays lifted onto
//! it, and the fit of the printed pattern to the points' intensities.
//!
//! The pattern fit is where this beats lifting corners one by one (the paper's way): every
//! board point votes, through its intensity, on the board's in-plane position and angle, and
//! the board is rigid and of known size, so all corners follow from three parameters. Each
//! point is lifted along its own ray onto the plane, which removes the range noise (2 cm on an
//! Avia) from its in-plane position; what remains is the angular noise.
//!
//! Not for: finding the board in the first place (see [`crate::checkerboard`]).

use nalgebra::{DVector, Matrix3, Point2, Point3, Rotation2, Unit, Vector2, Vector3};
use rand::Rng;

use crate::calib::lm;

/// A plane `normal . p = offset` with a unit normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub normal: Unit<Vector3<f64>>,
    pub offset: f64,
}

impl Plane {
    /// Signed distance of a point.
    pub fn distance(&self, p: &Point3<f64>) -> f64 {
        self.normal.dot(&p.coords) - self.offset
    }

    /// Where the ray from the origin along `dir` meets the plane (in front of the origin).
    pub fn intersect_ray(&self, dir: &Vector3<f64>) -> Option<Point3<f64>> {
        let denom = self.normal.dot(dir);
        if denom.abs() < 1e-9 {
            return None;
        }
        let t = self.offset / denom;
        (t > 0.0).then(|| Point3::from(dir * t))
    }

    /// Least-squares plane through points (orthogonal distances): the centroid and the
    /// smallest principal axis. `None` for fewer than 3 points or collinear ones.
    pub fn fit(points: &[Point3<f64>]) -> Option<Plane> {
        if points.len() < 3 {
            return None;
        }
        let n = points.len() as f64;
        let centroid = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
        let mut cov = Matrix3::zeros();
        for p in points {
            let d = p.coords - centroid;
            cov += d * d.transpose();
        }
        let eig = cov.symmetric_eigen();
        let mut order = [0usize, 1, 2];
        order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        // Collinear points: two vanishing eigenvalues.
        if eig.eigenvalues[order[1]] <= 1e-12 * eig.eigenvalues[order[2]].max(1e-300) {
            return None;
        }
        let mut normal = Unit::new_normalize(eig.eigenvectors.column(order[0]).into_owned());
        // Orient towards the origin (the sensor): offset negative means facing it.
        if normal.dot(&centroid) > 0.0 {
            normal = -normal;
        }
        Some(Plane {
            normal,
            offset: normal.dot(&centroid),
        })
    }

    /// RANSAC over 3-point samples with inlier band `threshold`, then least squares on the
    /// inliers, twice (the second pass with a band of 3 sigma of the first pass's residuals,
    /// at most `threshold`). Returns the plane and its inlier indices.
    pub fn ransac(
        points: &[Point3<f64>],
        threshold: f64,
        iterations: usize,
        rng: &mut impl Rng,
    ) -> Option<(Plane, Vec<usize>)> {
        if points.len() < 3 {
            return None;
        }
        let mut best: Option<(usize, Plane)> = None;
        for _ in 0..iterations {
            let idx = rand::seq::index::sample(rng, points.len(), 3);
            let sample: Vec<Point3<f64>> = idx.iter().map(|i| points[i]).collect();
            let n = (sample[1] - sample[0]).cross(&(sample[2] - sample[0]));
            if n.norm() < 1e-9 {
                continue;
            }
            let normal = Unit::new_normalize(n);
            let plane = Plane {
                normal,
                offset: normal.dot(&sample[0].coords),
            };
            let count = points
                .iter()
                .filter(|p| plane.distance(p).abs() < threshold)
                .count();
            if best.is_none_or(|(c, _)| count > c) {
                best = Some((count, plane));
            }
        }
        let (_, mut plane) = best?;
        let mut band = threshold;
        let mut inliers = Vec::new();
        for _ in 0..2 {
            inliers = (0..points.len())
                .filter(|&i| plane.distance(&points[i]).abs() < band)
                .collect();
            let chosen: Vec<Point3<f64>> = inliers.iter().map(|&i| points[i]).collect();
            plane = Plane::fit(&chosen)?;
            let rms = (chosen
                .iter()
                .map(|p| plane.distance(p).powi(2))
                .sum::<f64>()
                / chosen.len() as f64)
                .sqrt();
            band = (3.0 * rms).min(threshold);
        }
        Some((plane, inliers))
    }
}

/// A 2D frame on a plane: `origin + x e1 + y e2`, with `e2 = e1 x normal`: for a plane whose
/// normal faces the viewer, (e1, e2) has the handedness of a board's (x, y) seen from the
/// front (board z points away), so a board maps onto it by a rotation, never a mirror.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneFrame {
    pub origin: Point3<f64>,
    pub e1: Vector3<f64>,
    pub e2: Vector3<f64>,
}

impl PlaneFrame {
    /// A frame on `plane` at the foot of `near`, with `e1` along `towards` projected into it.
    pub fn new(plane: &Plane, near: &Point3<f64>, towards: &Vector3<f64>) -> Option<PlaneFrame> {
        let origin = near - plane.normal.into_inner() * plane.distance(near);
        let e1 = towards - plane.normal.into_inner() * plane.normal.dot(towards);
        if e1.norm() < 1e-9 {
            return None;
        }
        let e1 = e1.normalize();
        let e2 = e1.cross(&plane.normal);
        Some(PlaneFrame { origin, e1, e2 })
    }

    pub fn to_2d(&self, p: &Point3<f64>) -> Point2<f64> {
        let d = p - self.origin;
        Point2::new(d.dot(&self.e1), d.dot(&self.e2))
    }

    pub fn to_3d(&self, q: &Point2<f64>) -> Point3<f64> {
        self.origin + self.e1 * q.x + self.e2 * q.y
    }
}

/// A rigid 2D transform `plane = R(angle) board + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid2 {
    pub angle: f64,
    pub t: Vector2<f64>,
}

impl Rigid2 {
    pub fn apply(&self, p: &Point2<f64>) -> Point2<f64> {
        Rotation2::new(self.angle) * p + self.t
    }

    pub fn inverse_apply(&self, q: &Point2<f64>) -> Point2<f64> {
        Rotation2::new(-self.angle) * (q - self.t)
    }

    /// Least-squares rigid fit `dst ~ R src + t` (2D Procrustes without scale), and the
    /// ratio of the spreads (the scale a similarity fit would find: 1 for a board of the right
    /// size).
    pub fn fit(src: &[Point2<f64>], dst: &[Point2<f64>]) -> Option<(Rigid2, f64)> {
        if src.len() < 2 || src.len() != dst.len() {
            return None;
        }
        let n = src.len() as f64;
        let cs = src.iter().fold(Vector2::zeros(), |a, p| a + p.coords) / n;
        let cd = dst.iter().fold(Vector2::zeros(), |a, p| a + p.coords) / n;
        let (mut sxx, mut sxy, mut ss, mut sd) = (0.0, 0.0, 0.0, 0.0);
        for (a, b) in src.iter().zip(dst) {
            let (a, b) = (a.coords - cs, b.coords - cd);
            sxx += a.x * b.x + a.y * b.y;
            sxy += a.x * b.y - a.y * b.x;
            ss += a.norm_squared();
            sd += b.norm_squared();
        }
        if ss < 1e-18 {
            return None;
        }
        let angle = sxy.atan2(sxx);
        let t = cd - Rotation2::new(angle) * cs;
        Some((Rigid2 { angle, t }, (sd / ss).sqrt()))
    }
}

/// The printed pattern as a smooth function of board coordinates: about +1 on dark squares,
/// -1 on light ones, with edges of width ~ square / kappa, so that a least-squares fit has
/// a gradient everywhere (a hard step would not).
fn pattern(x: f64, y: f64, square: f64, kappa: f64) -> f64 {
    let k = std::f64::consts::PI / square;
    (kappa * (k * x).sin()).tanh() * (kappa * (k * y).sin()).tanh()
}

/// The outcome of fitting the pattern.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PatternFit {
    pub board_to_plane: Rigid2,
    /// Mean intensity, and half the dark-light difference.
    pub mean: f64,
    pub amplitude: f64,
    pub kappa: f64,
    pub points_used: usize,
    /// RMS intensity residual, in the cloud's intensity units.
    pub residual_rms: f64,
}

/// Refines the board's in-plane pose from the intensities of points lifted onto the plane
/// (`points` in plane coordinates), starting from `initial`. Only points inside the squares'
/// area, a quarter square in from its edge (the margin is not part of the periodic
/// pattern), take part. `None` when fewer than 50 points are usable or the fit fails.
pub fn fit_pattern(
    points: &[Point2<f64>],
    intensities: &[f64],
    initial: &Rigid2,
    square: f64,
    inner_cols: usize,
    inner_rows: usize,
) -> Option<PatternFit> {
    let (x0, x1) = (-0.75 * square, (inner_cols as f64 - 0.25) * square);
    let (y0, y1) = (-0.75 * square, (inner_rows as f64 - 0.25) * square);
    let mut chosen: Vec<(Point2<f64>, f64)> = points
        .iter()
        .zip(intensities)
        .filter(|(p, _)| {
            let b = initial.inverse_apply(p);
            (x0..x1).contains(&b.x) && (y0..y1).contains(&b.y)
        })
        .map(|(p, i)| (*p, *i))
        .collect();
    if chosen.len() < 50 {
        return None;
    }
    thin_evenly(&mut chosen, MAX_POINTS);
    // Initial levels from the initial pose's dark/light split.
    let (mut dark, mut light) = (Vec::new(), Vec::new());
    for (p, i) in &chosen {
        let b = initial.inverse_apply(p);
        let s = pattern(b.x, b.y, square, 3.0);
        if s > 0.5 {
            dark.push(*i);
        } else if s < -0.5 {
            light.push(*i);
        }
    }
    let mean_of = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let (d, l) = (mean_of(&dark), mean_of(&light));
    if dark.is_empty() || light.is_empty() || l <= d {
        return None;
    }
    let residuals = |x: &DVector<f64>| -> DVector<f64> {
        let pose = Rigid2 {
            angle: x[0],
            t: Vector2::new(x[1], x[2]),
        };
        let kappa = x[5].exp();
        DVector::from_iterator(
            chosen.len(),
            chosen.iter().map(|(p, i)| {
                let b = pose.inverse_apply(p);
                i - (x[3] - x[4] * pattern(b.x, b.y, square, kappa))
            }),
        )
    };
    let x0 = DVector::from_vec(vec![
        initial.angle,
        initial.t.x,
        initial.t.y,
        0.5 * (d + l),
        0.5 * (l - d),
        3f64.ln(),
    ]);
    let report = lm::minimize(&residuals, x0);
    let x = &report.params;
    if !x.iter().all(|v| v.is_finite()) || x[4] <= 0.0 {
        return None;
    }
    let fit = Rigid2 {
        angle: x[0],
        t: Vector2::new(x[1], x[2]),
    };
    // A fit that wandered off by a square or more locked onto a shifted copy of the pattern.
    let moved = (fit.apply(&Point2::origin()) - initial.apply(&Point2::origin())).norm();
    if moved > 0.5 * square {
        return None;
    }
    Some(PatternFit {
        board_to_plane: fit,
        mean: x[3],
        amplitude: x[4],
        kappa: x[5].exp(),
        points_used: chosen.len(),
        residual_rms: (2.0 * report.cost / chosen.len() as f64).sqrt(),
    })
}

/// Most points the in-plane start fit uses (the 6-DoF fit takes eight times as many).
pub const MAX_POINTS: usize = 6000;

/// Keeps at most `max` elements, evenly spread over the slice.
fn thin_evenly<T: Copy>(v: &mut Vec<T>, max: usize) {
    if v.len() > max {
        let n = v.len();
        *v = (0..max).map(|k| v[k * n / max]).collect();
    }
}

/// One board point as the LiDAR measured it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayPoint {
    pub direction: Unit<Vector3<f64>>,
    pub range: f64,
    pub intensity: f64,
}

/// The board's full pose in the LiDAR frame, from [`fit_board_pose`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardPoseFit {
    pub lidar_from_board: crate::geometry::Pose3,
    pub points_used: usize,
    /// RMS of the range residuals (metres) and of the intensity residuals.
    pub range_rms: f64,
    pub intensity_rms: f64,
}

/// Fits the board's 6-DoF pose in the LiDAR frame to every board point at once: each point's
/// range against the board plane along its ray (what fixes the plane), and its intensity
/// against the printed pattern where its ray meets the board (what fixes the board in the
/// plane, and, through perspective, helps fix the plane's tilt: the angles of a LiDAR are far
/// more precise than its ranges). Residuals are weighted by their noise, estimated from the
/// start. `initial` must be within a fraction of a square; points are chosen with it:
/// intensity from inside the squares' area (a quarter square in), ranges from the whole
/// board minus a centimetre.
pub fn fit_board_pose(
    points: &[RayPoint],
    initial: &crate::geometry::Pose3,
    pattern_start: &PatternFit,
    square: f64,
    inner_cols: usize,
    inner_rows: usize,
    margin: f64,
) -> Option<BoardPoseFit> {
    use crate::geometry::Pose3;
    let intersect = |pose: &Pose3, d: &Vector3<f64>| -> Option<(f64, Point2<f64>)> {
        let n = pose.rotation * Vector3::z();
        let o = pose.translation.vector;
        let denom = n.dot(d);
        if denom.abs() < 1e-9 {
            return None;
        }
        let t = n.dot(&o) / denom;
        let b = pose.inverse_transform_point(&Point3::from(d * t));
        Some((t, Point2::new(b.x, b.y)))
    };
    let (sx0, sx1) = (-0.75 * square, (inner_cols as f64 - 0.25) * square);
    let (sy0, sy1) = (-0.75 * square, (inner_rows as f64 - 0.25) * square);
    let (bx0, bx1) = (
        -square - margin + 0.01,
        inner_cols as f64 * square + margin - 0.01,
    );
    let (by0, by1) = (
        -square - margin + 0.01,
        inner_rows as f64 * square + margin - 0.01,
    );
    let mut for_intensity = Vec::new();
    let mut for_range = Vec::new();
    for p in points {
        let Some((t, b)) = intersect(initial, &p.direction) else {
            continue;
        };
        if (p.range - t).abs() > 0.06 {
            continue;
        }
        if b.x > bx0 && b.x < bx1 && b.y > by0 && b.y < by1 {
            for_range.push(*p);
            if b.x > sx0 && b.x < sx1 && b.y > sy0 && b.y < sy1 {
                for_intensity.push(*p);
            }
        }
    }
    if for_intensity.len() < 50 || for_range.len() < 50 {
        return None;
    }
    // Time grows linearly with the points: a board filling the view can bring 100 000, far
    // more than accuracy needs, so keep an even spread of at most 8 MAX_POINTS of each kind.
    thin_evenly(&mut for_intensity, 8 * MAX_POINTS);
    thin_evenly(&mut for_range, 8 * MAX_POINTS);
    let range_sd = {
        let r: Vec<f64> = for_range
            .iter()
            .filter_map(|p| intersect(initial, &p.direction).map(|(t, _)| p.range - t))
            .collect();
        (r.iter().map(|v| v * v).sum::<f64>() / r.len() as f64)
            .sqrt()
            .max(1e-4)
    };
    let intensity_sd = pattern_start.residual_rms.max(1e-3);
    let problem = BoardPoseProblem {
        for_intensity: &for_intensity,
        for_range: &for_range,
        square,
        intensity_sd,
        range_sd,
    };
    let start = BoardPoseState {
        pose: *initial,
        mean: pattern_start.mean,
        amplitude: pattern_start.amplitude,
        log_kappa: pattern_start.kappa.max(0.5).ln(),
    };
    let fit = problem.minimize(start)?;
    if fit.amplitude <= 0.0 {
        return None;
    }
    // Moving by half a square or more means it locked onto a shifted copy of the pattern.
    let moved = (fit.pose.translation.vector - initial.translation.vector).norm();
    if moved > 0.5 * square {
        return None;
    }
    let (ri, rr) = problem.residual_rms(&fit);
    Some(BoardPoseFit {
        lidar_from_board: fit.pose,
        points_used: for_range.len(),
        range_rms: rr,
        intensity_rms: ri,
    })
}

/// The parameters of the board fit: the pose and the pattern's levels and edge sharpness.
#[derive(Debug, Clone, Copy, PartialEq)]
struct BoardPoseState {
    pose: crate::geometry::Pose3,
    mean: f64,
    amplitude: f64,
    log_kappa: f64,
}

impl BoardPoseState {
    /// Applies a step: rotation vector and translation (LiDAR frame), then the levels.
    fn step(&self, d: &nalgebra::SVector<f64, 9>) -> Self {
        let dr = nalgebra::UnitQuaternion::from_scaled_axis(Vector3::new(d[0], d[1], d[2]));
        BoardPoseState {
            pose: crate::geometry::Pose3::from_parts(
                nalgebra::Translation3::from(
                    self.pose.translation.vector + Vector3::new(d[3], d[4], d[5]),
                ),
                dr * self.pose.rotation,
            ),
            mean: self.mean + d[6],
            amplitude: self.amplitude + d[7],
            log_kappa: self.log_kappa + d[8],
        }
    }
}

/// Ranges and intensities of board points against a board pose, with analytic derivatives.
///
/// Hand-written Levenberg-Marquardt on the 9x9 normal equations rather than the generic
/// `lm::minimize`: tens of thousands of residuals with a numeric Jacobian took seconds, and
/// the per-point derivatives are short (below). Perturbations are taken about the current
/// pose (R' = exp(delta) R, t' = t + tau), so the rotation derivatives are cross products.
struct BoardPoseProblem<'a> {
    for_intensity: &'a [RayPoint],
    for_range: &'a [RayPoint],
    square: f64,
    intensity_sd: f64,
    range_sd: f64,
}

/// Where a ray meets the board, and the derivatives of the ray parameter and of the board
/// coordinates with respect to (delta, tau).
struct RayHit {
    lambda: f64,
    b: Vector2<f64>,
    dlambda: nalgebra::SVector<f64, 6>,
    db: nalgebra::SMatrix<f64, 2, 6>,
}

fn ray_hit(pose: &crate::geometry::Pose3, d: &Vector3<f64>) -> Option<RayHit> {
    let r = pose.rotation.to_rotation_matrix();
    let n = r * Vector3::z();
    let o = pose.translation.vector;
    let den = n.dot(d);
    if den.abs() < 1e-9 {
        return None;
    }
    let lambda = n.dot(&o) / den;
    // d(num) = (n x o) . delta + n . tau; d(den) = (n x d) . delta.
    let n_x_o = n.cross(&o);
    let n_x_d = n.cross(d);
    let mut dlambda = nalgebra::SVector::<f64, 6>::zeros();
    for k in 0..3 {
        dlambda[k] = (n_x_o[k] - lambda * n_x_d[k]) / den;
        dlambda[3 + k] = n[k] / den;
    }
    let q = d * lambda - o;
    let rt = r.matrix().transpose();
    let local = rt * q;
    // b = R^T (I - [delta]x) (lambda d - t - tau): d b = R^T (d dlambda^T + [q]x d delta - d tau).
    let qx = q.cross_matrix();
    let mut full = nalgebra::SMatrix::<f64, 3, 6>::zeros();
    for c in 0..6 {
        let mut col = d * dlambda[c];
        if c < 3 {
            col += qx.column(c);
        } else {
            col[c - 3] -= 1.0;
        }
        full.set_column(c, &(rt * col));
    }
    Some(RayHit {
        lambda,
        b: Vector2::new(local.x, local.y),
        dlambda,
        db: full.fixed_rows::<2>(0).into_owned(),
    })
}

impl BoardPoseProblem<'_> {
    /// Visits every residual with its Jacobian row.
    fn for_each(
        &self,
        x: &BoardPoseState,
        mut visit: impl FnMut(f64, &nalgebra::SVector<f64, 9>),
        with_jacobian: bool,
    ) {
        let k = std::f64::consts::PI / self.square;
        let kappa = x.log_kappa.exp();
        let mut row = nalgebra::SVector::<f64, 9>::zeros();
        for p in self.for_intensity {
            let Some(hit) = ray_hit(&x.pose, &p.direction) else {
                visit(1e3, &nalgebra::SVector::zeros());
                continue;
            };
            let (sx, sy) = ((k * hit.b.x).sin(), (k * hit.b.y).sin());
            let (tx, ty) = ((kappa * sx).tanh(), (kappa * sy).tanh());
            let model = x.mean - x.amplitude * tx * ty;
            let r = (p.intensity - model) / self.intensity_sd;
            if with_jacobian {
                let (sech2x, sech2y) = (1.0 - tx * tx, 1.0 - ty * ty);
                let dp_dbx = kappa * k * (k * hit.b.x).cos() * sech2x * ty;
                let dp_dby = kappa * k * (k * hit.b.y).cos() * sech2y * tx;
                let dp_dkappa = sx * sech2x * ty + tx * sy * sech2y;
                let s = x.amplitude / self.intensity_sd;
                for c in 0..6 {
                    row[c] = s * (dp_dbx * hit.db[(0, c)] + dp_dby * hit.db[(1, c)]);
                }
                row[6] = -1.0 / self.intensity_sd;
                row[7] = tx * ty / self.intensity_sd;
                row[8] = s * dp_dkappa * kappa;
            }
            visit(r, &row);
        }
        for p in self.for_range {
            let Some(hit) = ray_hit(&x.pose, &p.direction) else {
                visit(1e3, &nalgebra::SVector::zeros());
                continue;
            };
            let r = (p.range - hit.lambda) / self.range_sd;
            if with_jacobian {
                for c in 0..6 {
                    row[c] = -hit.dlambda[c] / self.range_sd;
                }
                row[6] = 0.0;
                row[7] = 0.0;
                row[8] = 0.0;
            }
            visit(r, &row);
        }
    }

    fn cost(&self, x: &BoardPoseState) -> f64 {
        let mut c = 0.0;
        self.for_each(x, |r, _| c += r * r, false);
        c
    }

    /// RMS of the intensity and range residuals, in their own units.
    fn residual_rms(&self, x: &BoardPoseState) -> (f64, f64) {
        let (mut si, mut sr, mut n) = (0.0, 0.0, 0usize);
        let ni = self.for_intensity.len();
        self.for_each(
            x,
            |r, _| {
                if n < ni {
                    si += r * r;
                } else {
                    sr += r * r;
                }
                n += 1;
            },
            false,
        );
        let nr = self.for_range.len();
        (
            (si / ni.max(1) as f64).sqrt() * self.intensity_sd,
            (sr / nr.max(1) as f64).sqrt() * self.range_sd,
        )
    }

    /// Levenberg-Marquardt (Marquardt's diagonal scaling), at most 100 iterations.
    fn minimize(&self, start: BoardPoseState) -> Option<BoardPoseState> {
        let mut x = start;
        let mut cost = self.cost(&x);
        let mut lambda = 1e-3;
        for _ in 0..100 {
            let mut h = nalgebra::SMatrix::<f64, 9, 9>::zeros();
            let mut g = nalgebra::SVector::<f64, 9>::zeros();
            self.for_each(
                &x,
                |r, row| {
                    h.ger(1.0, row, row, 1.0);
                    g += row * r;
                },
                true,
            );
            let mut improved = false;
            for _ in 0..10 {
                let mut a = h;
                for i in 0..9 {
                    a[(i, i)] += lambda * h[(i, i)].max(1e-12);
                }
                let step = a.cholesky()?.solve(&(-g));
                let candidate = x.step(&step);
                let c = self.cost(&candidate);
                if c.is_finite() && c < cost {
                    let gain = (cost - c) / cost.max(1e-300);
                    x = candidate;
                    cost = c;
                    lambda = (lambda * 0.3).max(1e-9);
                    improved = true;
                    if gain < 1e-10 || step.norm() < 1e-10 {
                        return Some(x);
                    }
                    break;
                }
                lambda *= 10.0;
            }
            if !improved {
                return Some(x);
            }
        }
        Some(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn plane_fit_and_ray_intersection() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let normal = Unit::new_normalize(Vector3::new(-1.0, 0.2, 0.1));
        let truth = Plane {
            normal,
            offset: -2.5,
        };
        let frame = PlaneFrame::new(&truth, &Point3::new(2.5, 0.0, 0.0), &Vector3::y()).unwrap();
        let noise = Normal::new(0.0, 0.01).unwrap();
        let mut points: Vec<Point3<f64>> = (0..2000)
            .map(|_| {
                let q = Point2::new(rng.random_range(-0.3..0.3), rng.random_range(-0.2..0.2));
                frame.to_3d(&q) + normal.into_inner() * noise.sample(&mut rng)
            })
            .collect();
        // 30% outliers off the plane.
        for _ in 0..600 {
            points.push(Point3::new(
                rng.random_range(1.0..4.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ));
        }
        let (plane, inliers) = Plane::ransac(&points, 0.05, 200, &mut rng).unwrap();
        assert!(plane.normal.dot(&truth.normal) > (0.3f64).to_radians().cos());
        assert!((plane.offset - truth.offset).abs() < 0.002);
        assert!(
            inliers.len() >= 1900 && inliers.len() < 2100,
            "{}",
            inliers.len()
        );
        let dir = Vector3::new(1.0, 0.05, -0.03);
        let hit = plane.intersect_ray(&dir).unwrap();
        assert!(plane.distance(&hit).abs() < 1e-12);
        assert!((hit.coords.normalize() - dir.normalize()).norm() < 1e-12);
        assert!(plane.intersect_ray(&-dir).is_none(), "behind the sensor");
    }

    #[test]
    fn rigid_fit_recovers_a_transform() {
        let truth = Rigid2 {
            angle: 0.3,
            t: Vector2::new(0.1, -0.2),
        };
        let src: Vec<Point2<f64>> = (0..6)
            .map(|k| Point2::new(k as f64 * 0.05, (k % 3) as f64 * 0.05))
            .collect();
        let dst: Vec<Point2<f64>> = src.iter().map(|p| truth.apply(p)).collect();
        let (fit, scale) = Rigid2::fit(&src, &dst).unwrap();
        assert!((fit.angle - truth.angle).abs() < 1e-12 && (fit.t - truth.t).norm() < 1e-12);
        assert!((scale - 1.0).abs() < 1e-12);
        let q = Point2::new(0.3, 0.7);
        assert!((fit.inverse_apply(&fit.apply(&q)) - q).norm() < 1e-12);
    }

    #[test]
    fn board_pose_jacobian_matches_finite_differences() {
        let pose = crate::geometry::Pose3::new(
            Vector3::new(2.4, 0.1, -0.05),
            Vector3::new(0.2, -1.4, 0.3),
        );
        let d = Unit::new_normalize(Vector3::new(1.0, 0.12, -0.03));
        let points = [RayPoint {
            direction: d,
            range: 2.5,
            intensity: 40.0,
        }];
        let problem = BoardPoseProblem {
            for_intensity: &points,
            for_range: &points,
            square: 0.05,
            intensity_sd: 7.0,
            range_sd: 0.02,
        };
        let x = BoardPoseState {
            pose,
            mean: 60.0,
            amplitude: 45.0,
            log_kappa: 1.2,
        };
        let collect = |x: &BoardPoseState| {
            let mut out = Vec::new();
            problem.for_each(x, |r, row| out.push((r, *row)), true);
            out
        };
        let at = collect(&x);
        for c in 0..9 {
            let mut e = nalgebra::SVector::<f64, 9>::zeros();
            e[c] = 1e-7;
            let plus = collect(&x.step(&e));
            let minus = collect(&x.step(&(-e)));
            for k in 0..at.len() {
                let numeric = (plus[k].0 - minus[k].0) / 2e-7;
                let analytic = at[k].1[c];
                assert!(
                    (numeric - analytic).abs() < 1e-4 * (1.0 + analytic.abs()),
                    "residual {k}, parameter {c}: analytic {analytic}, numeric {numeric}"
                );
            }
        }
    }

    #[test]
    fn pattern_fit_finds_the_board_from_noisy_intensities() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let (s, cols, rows) = (0.05, 9, 6);
        let truth = Rigid2 {
            angle: 0.05,
            t: Vector2::new(0.012, -0.007),
        };
        let noise = Normal::new(0.0, 8.0).unwrap();
        let (mut pts, mut int) = (Vec::new(), Vec::new());
        for _ in 0..3000 {
            let b = Point2::new(
                rng.random_range(-s..cols as f64 * s),
                rng.random_range(-s..rows as f64 * s),
            );
            let a = (b.x / s).floor() as i64 + (b.y / s).floor() as i64;
            let dark = a.rem_euclid(2) == 0;
            pts.push(truth.apply(&b));
            int.push(if dark { 10.0 } else { 110.0 } + noise.sample(&mut rng));
        }
        // Start 1 cm and 1 degree off.
        let initial = Rigid2 {
            angle: truth.angle + 1f64.to_radians(),
            t: truth.t + Vector2::new(0.01, -0.006),
        };
        let fit = fit_pattern(&pts, &int, &initial, s, cols, rows).unwrap();
        let far_corner = Point2::new(8.0 * s, 5.0 * s);
        for c in [Point2::origin(), far_corner] {
            let err = (fit.board_to_plane.apply(&c) - truth.apply(&c)).norm();
            assert!(err < 0.0005, "corner off by {err} m");
        }
        assert!((fit.amplitude - 50.0).abs() < 5.0 && (fit.mean - 60.0).abs() < 5.0);
        // A start half a square off is refused or lands on the truth, never a shifted copy.
        let bad = Rigid2 {
            angle: truth.angle,
            t: truth.t + Vector2::new(0.03, 0.0),
        };
        if let Some(f) = fit_pattern(&pts, &int, &bad, s, cols, rows) {
            assert!(
                (f.board_to_plane.apply(&Point2::origin()) - truth.apply(&Point2::origin())).norm()
                    < 0.001
            );
        }
    }
}
