//! Footprints of objects on the floor from their LiDAR hits: a line, a corner of two faces,
//! or a circle, per frame; and from the hits of many frames together, the rectangle or
//! circle they outline (design.md section 5, "posture").

use std::collections::HashMap;

use nalgebra::{Matrix3, Point2, Vector2, Vector3};

/// The shape of an object's LiDAR hits on one scan plane, in that LiDAR's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Footprint {
    /// A round cross-section (cone, ball, cylinder).
    Round { centre: Point2<f64>, radius: f64 },
    /// One flat face seen: its centre, outward unit normal (towards the sensor) and width.
    Face {
        centre: Point2<f64>,
        normal: Vector2<f64>,
        width: f64,
    },
    /// Two faces meeting at a corner: the rectangle they span.
    Corner {
        centre: Point2<f64>,
        /// Outward normal of the longer face.
        normal: Vector2<f64>,
        /// Longer and shorter side.
        sides: (f64, f64),
    },
}

impl Footprint {
    pub fn centre(&self) -> Point2<f64> {
        match *self {
            Footprint::Round { centre, .. }
            | Footprint::Face { centre, .. }
            | Footprint::Corner { centre, .. } => centre,
        }
    }

    /// Width across: diameter, face width, or the longer side.
    pub fn width(&self) -> f64 {
        match *self {
            Footprint::Round { radius, .. } => 2.0 * radius,
            Footprint::Face { width, .. } => width,
            Footprint::Corner { sides, .. } => sides.0,
        }
    }

    /// Outward normal (towards the sensor for a round one).
    pub fn normal(&self) -> Vector2<f64> {
        match *self {
            Footprint::Round { centre, .. } => {
                let v = -centre.coords;
                if v.norm() > 1e-9 {
                    v.normalize()
                } else {
                    Vector2::x()
                }
            }
            Footprint::Face { normal, .. } | Footprint::Corner { normal, .. } => normal,
        }
    }
}

/// Least-squares line through points: centroid, unit direction, RMS distance.
pub fn fit_line(pts: &[Point2<f64>]) -> (Point2<f64>, Vector2<f64>, f64) {
    let n = pts.len() as f64;
    let c = pts.iter().fold(Vector2::zeros(), |s, p| s + p.coords) / n;
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in pts {
        let d = p.coords - c;
        sxx += d.x * d.x;
        sxy += d.x * d.y;
        syy += d.y * d.y;
    }
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let dir = Vector2::new(angle.cos(), angle.sin());
    let normal = Vector2::new(-dir.y, dir.x);
    let rms = (pts
        .iter()
        .map(|p| (p.coords - c).dot(&normal).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    (Point2::from(c), dir, rms)
}

/// Circle through points (Kåsa's algebraic fit, then Gauss-Newton on the geometric distance):
/// centre, radius, RMS distance.
pub fn fit_circle(pts: &[Point2<f64>]) -> Option<(Point2<f64>, f64, f64)> {
    if pts.len() < 3 {
        return None;
    }
    let n = pts.len() as f64;
    let m = pts.iter().fold(Vector2::zeros(), |s, p| s + p.coords) / n;
    // Solve for (a, b, c) in x^2 + y^2 = a x + b y + c, centred for conditioning.
    let mut ata = Matrix3::zeros();
    let mut atb = Vector3::zeros();
    for p in pts {
        let d = p.coords - m;
        let row = Vector3::new(d.x, d.y, 1.0);
        ata += row * row.transpose();
        atb += row * d.norm_squared();
    }
    let sol = ata.lu().solve(&atb)?;
    let mut c = Vector2::new(sol.x / 2.0, sol.y / 2.0);
    let mut r = (sol.z + c.norm_squared()).max(0.0).sqrt();
    for _ in 0..10 {
        let mut jtj = Matrix3::zeros();
        let mut jtr = Vector3::zeros();
        for p in pts {
            let d = p.coords - m - c;
            let dist = d.norm().max(1e-12);
            let res = dist - r;
            let j = Vector3::new(-d.x / dist, -d.y / dist, -1.0);
            jtj += j * j.transpose();
            jtr += j * res;
        }
        let step = jtj.lu().solve(&(-jtr))?;
        c += Vector2::new(step.x, step.y);
        r += step.z;
        if step.norm() < 1e-9 {
            break;
        }
    }
    let rms = (pts
        .iter()
        .map(|p| ((p.coords - m - c).norm() - r).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    r.is_finite().then_some((Point2::from(m + c), r.abs(), rms))
}

/// Extent of points along a unit direction from an origin: (min, max).
fn extent(pts: &[Point2<f64>], origin: &Point2<f64>, dir: &Vector2<f64>) -> (f64, f64) {
    pts.iter()
        .map(|p| (p - origin).dot(dir))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), s| {
            (a.min(s), b.max(s))
        })
}

/// The outward normal of a face (pointing towards `viewer`).
fn outward(normal: Vector2<f64>, on_face: &Point2<f64>, viewer: &Point2<f64>) -> Vector2<f64> {
    if (viewer - on_face).dot(&normal) < 0.0 {
        -normal
    } else {
        normal
    }
}

/// The footprint of one object's hits on a scan plane, seen from `viewer` (the LiDAR's origin
/// in the same frame). `noise_m` is the range noise, to tell shapes apart.
pub fn fit_footprint(pts: &[Point2<f64>], viewer: &Point2<f64>, noise_m: f64) -> Option<Footprint> {
    if pts.len() < 3 {
        return None;
    }
    let (c, dir, line_rms) = fit_line(pts);
    let normal = outward(Vector2::new(-dir.y, dir.x), &c, viewer);
    let (lo, hi) = extent(pts, &c, &dir);
    let face = Footprint::Face {
        centre: c + dir * (0.5 * (lo + hi)),
        normal,
        width: hi - lo,
    };
    let floor = noise_m.max(1e-3);
    // Round: a circle fits much better than a line, bulging towards the viewer.
    // Round: a circle fits much better than a line, within the noise, bulging towards the
    // viewer, over an arc of 60 degrees at least; a few points on two faces of a box fit a
    // circle too, so it takes eight points to say round.
    let round = fit_circle(pts).filter(|&(centre, r, rms)| {
        let arc = {
            let a = pts[0] - centre;
            let b = pts[pts.len() - 1] - centre;
            (a.x * b.y - a.y * b.x).atan2(a.dot(&b)).abs()
        };
        pts.len() >= 8
            && r > 0.02
            && r < 0.5
            && rms < 0.6 * line_rms
            && rms < 2.5 * floor
            && arc > 60f64.to_radians()
            && (centre - viewer).norm() > (c - viewer).norm()
            && line_rms > 1.5 * floor
    });
    // Corner: split where the points leave the chord furthest, a line each side.
    let corner = (pts.len() >= 6 && line_rms > 1.5 * floor)
        .then(|| {
            let (a, b) = (pts[0], pts[pts.len() - 1]);
            let chord = (b - a).try_normalize(1e-9)?;
            let chord_n = Vector2::new(-chord.y, chord.x);
            let k = (1..pts.len() - 1).max_by(|&i, &j| {
                let di = (pts[i] - a).dot(&chord_n).abs();
                let dj = (pts[j] - a).dot(&chord_n).abs();
                di.total_cmp(&dj)
            })?;
            let (left, right) = (&pts[..=k], &pts[k..]);
            if left.len() < 3 || right.len() < 3 {
                return None;
            }
            let (cl, dl, rl) = fit_line(left);
            let (cr, dr, rr) = fit_line(right);
            let rms = ((rl * rl * left.len() as f64 + rr * rr * right.len() as f64)
                / (left.len() + right.len()) as f64)
                .sqrt();
            if dl.dot(&dr).abs() > 0.5 || rms > 0.6 * line_rms {
                return None;
            }
            // Corner point: the two lines' intersection.
            let m = nalgebra::Matrix2::from_columns(&[dl, -dr]);
            let st = m.lu().solve(&(cr - cl))?;
            let corner = cl + dl * st.x;
            let (_, lmax) = extent(left, &corner, &dl);
            let (lmin, _) = extent(left, &corner, &dl);
            let len_l = if lmax.abs() > lmin.abs() { lmax } else { lmin };
            let (rmin, rmax) = extent(right, &corner, &dr);
            let len_r = if rmax.abs() > rmin.abs() { rmax } else { rmin };
            let centre = corner + dl * (0.5 * len_l) + dr * (0.5 * len_r);
            let (long_dir, sides) = if len_l.abs() >= len_r.abs() {
                (dl, (len_l.abs(), len_r.abs()))
            } else {
                (dr, (len_r.abs(), len_l.abs()))
            };
            let n = outward(Vector2::new(-long_dir.y, long_dir.x), &corner, viewer);
            Some((
                Footprint::Corner {
                    centre,
                    normal: n,
                    sides,
                },
                rms,
            ))
        })
        .flatten();
    match (round, corner) {
        (Some((centre, radius, rms)), Some((_, crms))) if rms <= 0.7 * crms => {
            Some(Footprint::Round { centre, radius })
        }
        (_, Some((c, _))) => Some(c),
        (Some((centre, radius, _)), None) => Some(Footprint::Round { centre, radius }),
        (None, None) => Some(face),
    }
}

/// The footprint of an object from the hits of all the frames that saw it, world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outline {
    pub centre: Point2<f64>,
    /// Longer and shorter side (a round one: its diameter twice).
    pub sides: (f64, f64),
    /// Direction of the normal of the longer side (radians from world +x), modulo pi.
    pub yaw_rad: f64,
    pub round: bool,
    /// Points it was fitted to.
    pub points: usize,
}

/// Convex hull (Andrew's monotone chain), counter-clockwise.
fn convex_hull(pts: &[Point2<f64>]) -> Vec<Point2<f64>> {
    let mut p: Vec<Point2<f64>> = pts.to_vec();
    p.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>| {
        (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x)
    };
    let mut hull: Vec<Point2<f64>> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &Point2<f64>>> = if pass == 0 {
            Box::new(p.iter())
        } else {
            Box::new(p.iter().rev())
        };
        for q in iter {
            while hull.len() >= start + 2
                && cross(&hull[hull.len() - 2], &hull[hull.len() - 1], q) <= 0.0
            {
                hull.pop();
            }
            hull.push(*q);
        }
        hull.pop();
    }
    hull
}

/// A rectangle holding the points with one side along a hull edge: of those, the one the
/// points lie closest to the boundary of (not the smallest: the hull of an L of two seen faces
/// is a triangle, whose smallest rectangles include one along its hypotenuse). Returns the
/// centre, the unit direction of one side, and the half extents along it and across.
fn min_area_rectangle(pts: &[Point2<f64>]) -> Option<Rectangle> {
    let hull = convex_hull(pts);
    if hull.len() < 3 {
        return None;
    }
    let mut best: Option<(f64, Rectangle)> = None;
    for i in 0..hull.len() {
        let Some(e) = (hull[(i + 1) % hull.len()] - hull[i]).try_normalize(1e-12) else {
            continue;
        };
        let n = Vector2::new(-e.y, e.x);
        let o = hull[i];
        let (a0, a1) = extent(&hull, &o, &e);
        let (b0, b1) = extent(&hull, &o, &n);
        let centre = o + e * (0.5 * (a0 + a1)) + n * (0.5 * (b0 + b1));
        let half = (0.5 * (a1 - a0), 0.5 * (b1 - b0));
        let cost: f64 = pts
            .iter()
            .map(|p| rectangle_distance(p, &centre, &e, half).powi(2))
            .sum();
        if best.as_ref().is_none_or(|b| cost < b.0) {
            best = Some((cost, (centre, e, half)));
        }
    }
    best.map(|(_, r)| r)
}

/// Centre, unit direction of one side, half extents along it and across.
type Rectangle = (Point2<f64>, Vector2<f64>, (f64, f64));

/// Distance from a point to the boundary of a rectangle.
fn rectangle_distance(p: &Point2<f64>, c: &Point2<f64>, e: &Vector2<f64>, half: (f64, f64)) -> f64 {
    let d = p - c;
    let (a, b) = (d.dot(e).abs(), d.dot(&Vector2::new(-e.y, e.x)).abs());
    let (ox, oy) = (a - half.0, b - half.1);
    if ox > 0.0 || oy > 0.0 {
        (ox.max(0.0).powi(2) + oy.max(0.0).powi(2)).sqrt()
    } else {
        (-ox).min(-oy)
    }
}

/// The rectangle or circle that an object's accumulated hits outline.
pub fn fit_outline(pts: &[Point2<f64>]) -> Option<Outline> {
    if pts.len() < 6 {
        return None;
    }
    let rms = |f: &dyn Fn(&Point2<f64>) -> f64| {
        (pts.iter().map(|p| f(p).powi(2)).sum::<f64>() / pts.len() as f64).sqrt()
    };
    let rect = min_area_rectangle(pts);
    let circle = fit_circle(pts).filter(|&(_, r, _)| r > 0.02 && r < 1.0);
    let rect_rms = rect.map(|(c, e, h)| rms(&|p| rectangle_distance(p, &c, &e, h)));
    match (rect, rect_rms, circle) {
        (_, Some(rr), Some((c, r, crms))) if crms < rr => Some(Outline {
            centre: c,
            sides: (2.0 * r, 2.0 * r),
            yaw_rad: 0.0,
            round: true,
            points: pts.len(),
        }),
        (Some((c, e, half)), _, _) => {
            // The longer side's direction and its normal.
            let (long_dir, sides) = if half.0 >= half.1 {
                (e, (2.0 * half.0, 2.0 * half.1))
            } else {
                (Vector2::new(-e.y, e.x), (2.0 * half.1, 2.0 * half.0))
            };
            let n = Vector2::new(-long_dir.y, long_dir.x);
            let yaw = n.y.atan2(n.x).rem_euclid(std::f64::consts::PI);
            Some(Outline {
                centre: c,
                sides,
                yaw_rad: yaw,
                round: false,
                points: pts.len(),
            })
        }
        (None, _, Some((c, r, _))) => Some(Outline {
            centre: c,
            sides: (2.0 * r, 2.0 * r),
            yaw_rad: 0.0,
            round: true,
            points: pts.len(),
        }),
        _ => None,
    }
}

/// Objects' LiDAR hits accumulated over the drive on a fine floor grid (world frame): memory
/// grows with the floor area the objects cover, not with the frames.
#[derive(Debug, Clone)]
pub struct FootprintGrid {
    cell_m: f64,
    cells: HashMap<(i32, i32), (f64, f64, u32)>,
}

impl FootprintGrid {
    pub fn new(cell_m: f64) -> FootprintGrid {
        FootprintGrid {
            cell_m,
            cells: HashMap::new(),
        }
    }

    fn key(&self, p: &[f64; 2]) -> (i32, i32) {
        (
            (p[0] / self.cell_m).floor() as i32,
            (p[1] / self.cell_m).floor() as i32,
        )
    }

    pub fn insert(&mut self, p: [f64; 2]) {
        let e = self.cells.entry(self.key(&p)).or_insert((0.0, 0.0, 0));
        e.0 += p[0];
        e.1 += p[1];
        e.2 += 1;
    }

    pub fn len(&self) -> usize {
        self.cells.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// The cells' mean points connected (within `link_m`) to the cell nearest `centre`,
    /// searched within `radius_m` of it.
    pub fn cluster_near(&self, centre: [f64; 2], radius_m: f64, link_m: f64) -> Vec<Point2<f64>> {
        let r = (radius_m / self.cell_m).ceil() as i32;
        let (ci, cj) = self.key(&centre);
        let mut near: HashMap<(i32, i32), Point2<f64>> = HashMap::new();
        for i in ci - r..=ci + r {
            for j in cj - r..=cj + r {
                if let Some(&(sx, sy, n)) = self.cells.get(&(i, j)) {
                    let p = Point2::new(sx / n as f64, sy / n as f64);
                    if (p - Point2::new(centre[0], centre[1])).norm() <= radius_m {
                        near.insert((i, j), p);
                    }
                }
            }
        }
        let c = Point2::new(centre[0], centre[1]);
        let Some(seed) = near
            .iter()
            .min_by(|a, b| (a.1 - c).norm().total_cmp(&(b.1 - c).norm()))
            .map(|(k, _)| *k)
        else {
            return Vec::new();
        };
        let link = (link_m / self.cell_m).ceil() as i32;
        let mut seen = std::collections::HashSet::from([seed]);
        let mut stack = vec![seed];
        let mut out = Vec::new();
        while let Some(k) = stack.pop() {
            out.push(near[&k]);
            for di in -link..=link {
                for dj in -link..=link {
                    let q = (k.0 + di, k.1 + dj);
                    if near.contains_key(&q) && seen.insert(q) {
                        stack.push(q);
                    }
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn circle_fit_recovers_an_arc() {
        let c = Point2::new(1.5, -0.4);
        let pts: Vec<_> = (0..12)
            .map(|i| {
                let a = 2.2 + 0.15 * i as f64;
                c + Vector2::new(a.cos(), a.sin()) * 0.18
            })
            .collect();
        let (centre, r, rms) = fit_circle(&pts).unwrap();
        assert!((centre - c).norm() < 1e-9, "{centre}");
        assert!((r - 0.18).abs() < 1e-9 && rms < 1e-9);
    }

    #[test]
    fn outlines_of_accumulated_hits() {
        // Three sides of a 0.6 x 0.4 cabinet turned 0.3 rad, and a ball's cross-section.
        let (c, yaw) = (Point2::new(2.0, 1.3), 0.3f64);
        let (ex, ey) = (
            Vector2::new(yaw.cos(), yaw.sin()),
            Vector2::new(-yaw.sin(), yaw.cos()),
        );
        let mut pts = Vec::new();
        for k in 0..=30 {
            let s = -0.3 + 0.6 * k as f64 / 30.0;
            pts.push(c - ex * 0.2 + ey * s); // the long side facing -x
        }
        for k in 0..=20 {
            let s = -0.2 + 0.4 * k as f64 / 20.0;
            pts.push(c + ex * s - ey * 0.3);
            pts.push(c + ex * s + ey * 0.3);
        }
        let o = fit_outline(&pts).unwrap();
        assert!(!o.round);
        assert!((o.centre - c).norm() < 1e-6, "{}", o.centre);
        assert!((o.sides.0 - 0.6).abs() < 1e-6 && (o.sides.1 - 0.4).abs() < 1e-6);
        assert!((o.yaw_rad - yaw).abs() < 1e-6, "{}", o.yaw_rad);
        let b = Point2::new(-1.0, 0.5);
        let arc: Vec<_> = (0..40)
            .map(|k| {
                let a = -2.0 + 4.0 * k as f64 / 39.0;
                b + Vector2::new(a.cos(), a.sin()) * 0.18
            })
            .collect();
        let o = fit_outline(&arc).unwrap();
        assert!(o.round && (o.centre - b).norm() < 1e-6 && (o.sides.0 - 0.36).abs() < 1e-6);
    }

    #[test]
    fn footprint_grid_clusters_one_object() {
        let mut g = FootprintGrid::new(0.01);
        for k in 0..200 {
            let a = k as f64 * 0.0314;
            g.insert([1.0 + 0.1 * a.cos(), 0.1 * a.sin()]);
            g.insert([1.6 + 0.1 * a.cos(), 0.1 * a.sin()]); // a neighbour 0.6 m away
        }
        let near = g.cluster_near([1.02, 0.0], 0.5, 0.04);
        assert!(!near.is_empty());
        assert!(
            near.iter()
                .all(|p| (p - Point2::new(1.0, 0.0)).norm() < 0.11)
        );
    }

    #[test]
    fn footprints_tell_faces_corners_and_round_objects_apart() {
        let viewer = Point2::origin();
        // A face 2 m ahead, 0.4 m wide, facing the viewer.
        let face: Vec<_> = (0..15)
            .map(|i| Point2::new(2.0, -0.2 + 0.4 * i as f64 / 14.0))
            .collect();
        match fit_footprint(&face, &viewer, 0.003).unwrap() {
            Footprint::Face {
                centre,
                normal,
                width,
            } => {
                assert!((centre - Point2::new(2.0, 0.0)).norm() < 1e-9);
                assert!((normal - Vector2::new(-1.0, 0.0)).norm() < 1e-9);
                assert!((width - 0.4).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
        // A box 0.4 x 0.3 at (2, 1) turned 0.5 rad: the two faces that face the viewer.
        let (cx, cy, yaw) = (2.0f64, 1.0f64, 0.5f64);
        let (ex, ey) = (
            Vector2::new(yaw.cos(), yaw.sin()),
            Vector2::new(-yaw.sin(), yaw.cos()),
        );
        let c = Point2::new(cx, cy);
        let corner = c - ex * 0.15 - ey * 0.2;
        let mut pts: Vec<_> = (0..10)
            .map(|i| corner + ey * (0.4 * (9 - i) as f64 / 9.0))
            .collect();
        pts.extend((1..8).map(|i| corner + ex * (0.3 * i as f64 / 7.0)));
        match fit_footprint(&pts, &viewer, 0.003).unwrap() {
            Footprint::Corner { centre, sides, .. } => {
                assert!((centre - c).norm() < 1e-9, "{centre}");
                assert!((sides.0 - 0.4).abs() < 1e-9 && (sides.1 - 0.3).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
        // A round object: the near half of a circle.
        let rc = Point2::new(1.8, -0.6);
        let dir = (viewer - rc).normalize();
        let a0 = dir.y.atan2(dir.x);
        let arc: Vec<_> = (0..10)
            .map(|i| {
                let a = a0 - 1.2 + 2.4 * i as f64 / 9.0;
                rc + Vector2::new(a.cos(), a.sin()) * 0.12
            })
            .collect();
        match fit_footprint(&arc, &viewer, 0.003).unwrap() {
            Footprint::Round { centre, radius } => {
                assert!((centre - rc).norm() < 1e-9 && (radius - 0.12).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
    }
}
