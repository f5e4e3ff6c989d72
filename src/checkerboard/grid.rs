//! Grid growing, checking and orientation.
//!
//! A grid starts at a seed X-corner and its nearest compatible neighbours along its two edge
//! directions, then grows one position at a time, most-constrained position first. Each new
//! position is predicted by a weighted affine fit to the grid corners around it, so the
//! lattice vectors are local and slow changes of scale and direction (perspective, lens
//! distortion) are followed. A candidate is accepted only if it lies within 0.3 of a square
//! of the prediction, its two edges run along the local lattice vectors, and its light/dark
//! sectors have the phase the grid's parity demands. Where no candidate is near, the response
//! map is probed for a weaker peak that still passes the full X-junction test.

use std::collections::HashMap;

use nalgebra::{Matrix3, Vector2, Vector3};

use super::corners::{Buckets, XCorner, XTestLimits, x_test};
use super::plane::Plane;

/// Grid position -> index into the corner list.
pub(crate) type Cells = HashMap<(i32, i32), usize>;

/// A grown grid: positions with indices into the corner list, and the colour phase.
#[derive(Debug, Clone)]
pub(crate) struct Grid {
    pub cells: Cells,
    /// Whether the square whose lowest corner is (i, j) is light when i + j is even.
    pub light_even: bool,
}

/// Knobs of growth, in working-image pixels and radians.
#[derive(Debug, Clone, Copy)]
pub(crate) struct GrowParams {
    pub min_step_px: f64,
    pub max_step_px: f64,
    pub tol_frac: f64,
    pub edge_tol_rad: f64,
    pub probe_threshold: f32,
    pub probe_limits: XTestLimits,
    pub max_extent: i32,
}

/// Everything growth reads and the corner list it may extend (probes add corners).
pub(crate) struct GrowContext<'a> {
    pub smooth: &'a Plane,
    pub resp: &'a Plane,
    pub corners: Vec<XCorner>,
    pub points: Vec<Vector2<f64>>,
    pub buckets: Buckets,
    pub used: Vec<bool>,
    pub params: GrowParams,
}

/// Local lattice at a grid position: predicted pixel and the +i, +j step vectors.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Local {
    pub pred: Vector2<f64>,
    pub u: Vector2<f64>,
    pub v: Vector2<f64>,
}

/// Weighted affine fit pixel = b + u*(i - x) + v*(j - y) to the grid corners within index
/// radius `radius` of (x, y), excluding (x, y) itself when it is a grid position. Weights fall
/// with index distance so the fit stays local.
pub(crate) fn local_fit(
    cells: &Cells,
    points: &[Vector2<f64>],
    x: f64,
    y: f64,
    radius: f64,
    exclude: Option<(i32, i32)>,
) -> Option<Local> {
    let mut ata = Matrix3::<f64>::zeros();
    let mut atx = Vector3::<f64>::zeros();
    let mut aty = Vector3::<f64>::zeros();
    let mut n = 0;
    let r = radius.ceil() as i32;
    let (ci, cj) = (x.round() as i32, y.round() as i32);
    let area = (2 * r + 1) * (2 * r + 1);
    // Small neighbourhoods: scan index space; large grids never get here with large radius.
    if (area as usize) < cells.len() * 2 {
        for di in -r..=r {
            for dj in -r..=r {
                let key = (ci + di, cj + dj);
                if Some(key) == exclude {
                    continue;
                }
                if let Some(&idx) = cells.get(&key) {
                    add_obs(
                        &mut ata,
                        &mut atx,
                        &mut aty,
                        &mut n,
                        key,
                        x,
                        y,
                        radius,
                        &points[idx],
                    );
                }
            }
        }
    } else {
        for (&key, &idx) in cells {
            if Some(key) == exclude {
                continue;
            }
            add_obs(
                &mut ata,
                &mut atx,
                &mut aty,
                &mut n,
                key,
                x,
                y,
                radius,
                &points[idx],
            );
        }
    }
    if n < 3 {
        return None;
    }
    // Degenerate when all corners lie on one index line: the fit cannot see the other axis.
    let scale = ata[(0, 0)].max(1e-12);
    let det = ata.determinant();
    if det.abs() < 1e-4 * scale * scale * scale {
        return None;
    }
    let inv = ata.try_inverse()?;
    let cx = inv * atx;
    let cy = inv * aty;
    Some(Local {
        pred: Vector2::new(cx[0], cy[0]),
        u: Vector2::new(cx[1], cy[1]),
        v: Vector2::new(cx[2], cy[2]),
    })
}

#[allow(clippy::too_many_arguments)]
fn add_obs(
    ata: &mut Matrix3<f64>,
    atx: &mut Vector3<f64>,
    aty: &mut Vector3<f64>,
    n: &mut usize,
    key: (i32, i32),
    x: f64,
    y: f64,
    radius: f64,
    p: &Vector2<f64>,
) {
    let di = key.0 as f64 - x;
    let dj = key.1 as f64 - y;
    let d2 = di * di + dj * dj;
    if d2 > radius * radius + 1e-9 {
        return;
    }
    let w = 1.0 / (d2 + 0.25);
    let a = Vector3::new(1.0, di, dj);
    *ata += w * a * a.transpose();
    *atx += w * p.x * a;
    *aty += w * p.y * a;
    *n += 1;
}

/// The local fit used for prediction: radius 2, widened when the neighbourhood is degenerate.
pub(crate) fn predict(cells: &Cells, points: &[Vector2<f64>], pos: (i32, i32)) -> Option<Local> {
    for radius in [2.0, 3.0, 4.5] {
        if let Some(l) = local_fit(cells, points, pos.0 as f64, pos.1 as f64, radius, Some(pos)) {
            return Some(l);
        }
    }
    None
}

fn angle(v: &Vector2<f64>) -> f64 {
    v.y.atan2(v.x)
}

/// Whether square (i, j) (lowest corner) should be light in a grid with phase `light_even`.
pub(crate) fn square_light(light_even: bool, i: i32, j: i32) -> bool {
    light_even == ((i + j).rem_euclid(2) == 0)
}

impl GrowContext<'_> {
    /// Whether corner `c` at grid position (i, j) with local lattice (u, v) has the colour
    /// phase of the grid: the sector towards u + v looks into square (i, j).
    fn phase_ok(
        &self,
        c: &XCorner,
        u: &Vector2<f64>,
        v: &Vector2<f64>,
        g: &Grid,
        pos: (i32, i32),
    ) -> bool {
        let diag = u.normalize() + v.normalize();
        c.light_towards(angle(&diag)) == square_light(g.light_even, pos.0, pos.1)
    }

    /// Starts a grid at `seed` and grows it. `None` when the seed has no usable neighbours.
    pub fn grow(&mut self, seed: usize) -> Option<Grid> {
        let p = self.params;
        let c = self.corners[seed].clone();
        let [e0, e1] = c.edge_angles();
        let dirs = [e0, e0 + std::f64::consts::PI, e1, e1 + std::f64::consts::PI];
        let mut nb: [Option<usize>; 4] = [None; 4];
        let near = self.buckets.within(&self.points, &c.pos, p.max_step_px);
        for (k, &phi) in dirs.iter().enumerate() {
            let mut best: Option<(f64, usize)> = None;
            for &i in &near {
                if i == seed || self.used[i] {
                    continue;
                }
                let d = self.points[i] - c.pos;
                let len = d.norm();
                if len < p.min_step_px || len > p.max_step_px {
                    continue;
                }
                let da = (angle(&d) - phi + std::f64::consts::PI)
                    .rem_euclid(2.0 * std::f64::consts::PI)
                    - std::f64::consts::PI;
                if da.abs() > 0.2 {
                    continue;
                }
                let ue = Vector2::new(e0.cos(), e0.sin());
                let ve = Vector2::new(e1.cos(), e1.sin());
                if !self.corners[i].edges_match(&ue, &ve, p.edge_tol_rad) {
                    continue;
                }
                if best.is_none_or(|(bl, _)| len < bl) {
                    best = Some((len, i));
                }
            }
            nb[k] = best.map(|b| b.1);
        }
        let vec_of = |plus: Option<usize>,
                      minus: Option<usize>,
                      pts: &[Vector2<f64>]|
         -> Option<Vector2<f64>> {
            match (plus, minus) {
                (Some(a), Some(b)) => {
                    let da = pts[a] - c.pos;
                    let db = c.pos - pts[b];
                    let ratio = da.norm() / db.norm();
                    if !(0.5..=2.0).contains(&ratio) {
                        return None;
                    }
                    Some(0.5 * (da + db))
                }
                (Some(a), None) => Some(pts[a] - c.pos),
                (None, Some(b)) => Some(c.pos - pts[b]),
                _ => None,
            }
        };
        let u = vec_of(nb[0], nb[1], &self.points)?;
        let mut v = vec_of(nb[2], nb[3], &self.points)?;
        // Make the seed's frame right-handed in image coordinates from the start; later
        // normalisation only has to rotate.
        let mut nbv = [nb[2], nb[3]];
        if u.x * v.y - u.y * v.x < 0.0 {
            v = -v;
            nbv = [nb[3], nb[2]];
        }
        let ratio = u.norm() / v.norm();
        if !(0.33..=3.0).contains(&ratio) {
            return None;
        }
        let diag = u.normalize() + v.normalize();
        let mut g = Grid {
            cells: HashMap::new(),
            light_even: c.light_towards(angle(&diag)),
        };
        g.cells.insert((0, 0), seed);
        let placed = [
            ((1, 0), nb[0]),
            ((-1, 0), nb[1]),
            ((0, 1), nbv[0]),
            ((0, -1), nbv[1]),
        ];
        for (pos, idx) in placed {
            if let Some(i) = idx
                && self.phase_ok(&self.corners[i], &u, &v, &g, pos)
            {
                g.cells.insert(pos, i);
            }
        }
        let has_i = g.cells.contains_key(&(1, 0)) || g.cells.contains_key(&(-1, 0));
        let has_j = g.cells.contains_key(&(0, 1)) || g.cells.contains_key(&(0, -1));
        if !has_i || !has_j {
            return None;
        }
        self.grow_from(&mut g);
        Some(g)
    }

    fn grow_from(&mut self, g: &mut Grid) {
        let p = self.params;
        let mut tried: HashMap<(i32, i32), usize> = HashMap::new();
        let max_cells = (p.max_extent * p.max_extent) as usize;
        loop {
            if g.cells.len() >= max_cells {
                break;
            }
            let (imin, imax, jmin, jmax) = extent(&g.cells);
            // Most-constrained frontier position first.
            let mut best: Option<((i32, i32), usize)> = None;
            for &(i, j) in g.cells.keys() {
                for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                    let q = (i + di, j + dj);
                    if g.cells.contains_key(&q) {
                        continue;
                    }
                    if q.0.max(imax) - q.0.min(imin) + 1 > p.max_extent
                        || q.1.max(jmax) - q.1.min(jmin) + 1 > p.max_extent
                    {
                        continue;
                    }
                    let support = (-1..=1)
                        .flat_map(|a| (-1..=1).map(move |b| (a, b)))
                        .filter(|&(a, b)| {
                            (a, b) != (0, 0) && g.cells.contains_key(&(q.0 + a, q.1 + b))
                        })
                        .count();
                    if tried.get(&q).is_some_and(|&s| s >= support) {
                        continue;
                    }
                    let better = match best {
                        None => true,
                        Some((bq, bs)) => support > bs || (support == bs && q < bq),
                    };
                    if better {
                        best = Some((q, support));
                    }
                }
            }
            let Some((q, support)) = best else { break };
            tried.insert(q, support);
            if let Some(idx) = self.attempt(g, q) {
                g.cells.insert(q, idx);
                self.used[idx] = true;
            }
        }
        for &idx in g.cells.values() {
            self.used[idx] = true;
        }
    }

    /// Finds the corner for grid position `q`, or `None`.
    fn attempt(&mut self, g: &Grid, q: (i32, i32)) -> Option<usize> {
        let p = self.params;
        let local = predict(&g.cells, &self.points, q)?;
        let step = local.u.norm().min(local.v.norm());
        if step < p.min_step_px * 0.7 || step > p.max_step_px * 1.5 {
            return None;
        }
        let ratio = local.u.norm() / local.v.norm();
        if !(0.25..=4.0).contains(&ratio) || local.u.x * local.v.y - local.u.y * local.v.x <= 0.0 {
            return None;
        }
        let tol = (p.tol_frac * step).max(1.0);
        let in_grid: Vec<usize> = g.cells.values().copied().collect();
        let mut best: Option<(f64, usize)> = None;
        for i in self.buckets.within(&self.points, &local.pred, tol) {
            if self.used[i] || in_grid.contains(&i) {
                continue;
            }
            let c = &self.corners[i];
            if !c.edges_match(&local.u, &local.v, p.edge_tol_rad)
                || !self.phase_ok(c, &local.u, &local.v, g, q)
            {
                continue;
            }
            let d = (self.points[i] - local.pred).norm();
            if best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, i));
            }
        }
        if let Some((_, i)) = best {
            return Some(i);
        }
        self.probe(g, q, &local, tol, step)
    }

    /// Looks for a weaker response peak near the prediction and runs the X-junction test on it.
    fn probe(
        &mut self,
        g: &Grid,
        q: (i32, i32),
        local: &Local,
        tol: f64,
        step: f64,
    ) -> Option<usize> {
        let p = self.params;
        let r = tol.ceil() as i64;
        let (px, py) = (local.pred.x.round() as i64, local.pred.y.round() as i64);
        let mut best: Option<(f32, i64, i64)> = None;
        for y in py - r..=py + r {
            for x in px - r..=px + r {
                if x < 1 || y < 1 || x >= self.resp.w as i64 - 1 || y >= self.resp.h as i64 - 1 {
                    continue;
                }
                let d2 =
                    ((x as f64 - local.pred.x).powi(2) + (y as f64 - local.pred.y).powi(2)).sqrt();
                if d2 > tol {
                    continue;
                }
                let v = self.resp.at(x as usize, y as usize);
                if v > p.probe_threshold && best.is_none_or(|b| v > b.0) {
                    best = Some((v, x, y));
                }
            }
        }
        let (v, x, y) = best?;
        let ring = (0.35 * step).clamp(2.5, 8.0);
        let c = x_test(
            self.smooth,
            Vector2::new(x as f64, y as f64),
            ring,
            &p.probe_limits,
            v,
        )?;
        if (c.pos - local.pred).norm() > tol
            || !c.edges_match(&local.u, &local.v, p.edge_tol_rad)
            || !self.phase_ok(&c, &local.u, &local.v, g, q)
        {
            return None;
        }
        // A probe must not re-find a corner that some grid already owns.
        if self
            .buckets
            .within(&self.points, &c.pos, 0.25 * step)
            .iter()
            .any(|&i| self.used[i] || g.cells.values().any(|&k| k == i))
        {
            return None;
        }
        let idx = self.corners.len();
        self.points.push(c.pos);
        self.buckets.insert(idx, &c.pos);
        self.corners.push(c);
        self.used.push(false);
        Some(idx)
    }
}

/// (imin, imax, jmin, jmax) of the occupied positions.
pub(crate) fn extent(cells: &Cells) -> (i32, i32, i32, i32) {
    let mut e = (i32::MAX, i32::MIN, i32::MAX, i32::MIN);
    for &(i, j) in cells.keys() {
        e.0 = e.0.min(i);
        e.1 = e.1.max(i);
        e.2 = e.2.min(j);
        e.3 = e.3.max(j);
    }
    e
}

/// Removes corners that disagree with the lattice of their neighbours (leave-one-out local
/// fit residual above `frac` of the local step). Repeats until stable.
pub(crate) fn remove_outliers(cells: &mut Cells, points: &[Vector2<f64>], frac: f64) {
    loop {
        let mut worst: Option<((i32, i32), f64)> = None;
        for (&pos, &idx) in cells.iter() {
            if let Some(l) = predict(cells, points, pos) {
                let step = l.u.norm().min(l.v.norm()).max(1e-9);
                let r = (points[idx] - l.pred).norm() / step;
                if r > frac && worst.is_none_or(|w| r > w.1) {
                    worst = Some((pos, r));
                }
            }
        }
        match worst {
            Some((pos, _)) => {
                cells.remove(&pos);
            }
            None => break,
        }
    }
}

/// Result of sampling square centres.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SquareCheck {
    pub squares: usize,
    pub mismatches: usize,
    pub light_level: f64,
    pub dark_level: f64,
    /// 90th percentile of the distance of a square's level from its class median, the larger
    /// of the two classes. A printed board has two uniform greys; a random texture whose cells
    /// happen to alternate does not.
    pub spread: f64,
}

impl SquareCheck {
    pub fn contrast(&self) -> f64 {
        self.light_level - self.dark_level
    }
}

/// Samples the centre of every square with at least three known corners and compares its
/// grey level with the colour the grid's phase predicts.
///
/// With `relative` (the glare pass), each square is judged against its neighbours instead of
/// the board-wide median (see below).
pub(crate) fn check_squares(
    img: &Plane,
    g: &Grid,
    points: &[Vector2<f64>],
    relative: bool,
) -> Option<SquareCheck> {
    let mut light = Vec::new();
    let mut dark = Vec::new();
    let mut levels: HashMap<(i32, i32), f64> = HashMap::new();
    let (imin, imax, jmin, jmax) = extent(&g.cells);
    for i in imin..imax {
        for j in jmin..jmax {
            let get = |a: i32, b: i32| g.cells.get(&(a, b)).map(|&k| points[k]);
            let c = [get(i, j), get(i + 1, j), get(i, j + 1), get(i + 1, j + 1)];
            let known = c.iter().filter(|p| p.is_some()).count();
            if known < 3 {
                continue;
            }
            // Missing fourth corner from the parallelogram of the other three.
            let p00 = c[0].unwrap_or_else(|| c[1].unwrap() + c[2].unwrap() - c[3].unwrap());
            let p10 = c[1].unwrap_or_else(|| c[0].unwrap() + c[3].unwrap() - c[2].unwrap());
            let p01 = c[2].unwrap_or_else(|| c[0].unwrap() + c[3].unwrap() - c[1].unwrap());
            let p11 = c[3].unwrap_or_else(|| c[1].unwrap() + c[2].unwrap() - c[0].unwrap());
            let v = sample_square(img, &[p00, p10, p11, p01]);
            levels.insert((i, j), v);
            if square_light(g.light_even, i, j) {
                light.push(v);
            } else {
                dark.push(v);
            }
        }
    }
    if light.is_empty() || dark.is_empty() {
        return None;
    }
    let light_level = median(&mut light.clone());
    let dark_level = median(&mut dark.clone());
    let mid = 0.5 * (light_level + dark_level);
    let contrast = light_level - dark_level;
    let mut mismatches =
        light.iter().filter(|&&v| v <= mid).count() + dark.iter().filter(|&&v| v >= mid).count();
    // Each square is judged against its edge neighbours (the other colour) where it has any:
    // a smooth brightness field over the board (the flank of a glare blob, uneven light)
    // then cancels, and the square keeps its own contrast. Squares whose neighbours are
    // about as bright as they are (a glare's saturated core) carry no colour and are left
    // out; at most a third of the squares may be so.
    let mut washed = 0;
    if relative {
        light.clear();
        dark.clear();
        mismatches = 0;
    }
    for (&(i, j), &v) in levels.iter().filter(|_| relative) {
        let is_light = square_light(g.light_even, i, j);
        let nbs: Vec<f64> = [(1, 0), (-1, 0), (0, 1), (0, -1)]
            .iter()
            .filter_map(|(di, dj)| levels.get(&(i + di, j + dj)).copied())
            .collect();
        let level = if nbs.is_empty() {
            v
        } else {
            let local = v - nbs.iter().sum::<f64>() / nbs.len() as f64;
            if local.abs() < 0.3 * contrast {
                washed += 1;
                continue;
            }
            mid + 0.5 * local
        };
        if is_light {
            mismatches += (level <= mid) as usize;
            light.push(level);
        } else {
            mismatches += (level >= mid) as usize;
            dark.push(level);
        }
    }
    if light.is_empty() || dark.is_empty() || 3 * washed > levels.len() {
        return None;
    }
    // Small grids: spread over every square touching the grid too (centres extrapolated half
    // a step where corners are missing): a random texture whose cells alternate around a few
    // corners is caught by the squares around them. Larger grids have enough inner squares,
    // and there the outer ones may lie under an occluder next to a narrow visible strip.
    let (mut ext_light, mut ext_dark) = (Vec::new(), Vec::new());
    let small = g.cells.len() < 12;
    for i in (imin - 1..=imax).filter(|_| small) {
        for j in jmin - 1..=jmax {
            let touches = [(i, j), (i + 1, j), (i, j + 1), (i + 1, j + 1)]
                .iter()
                .any(|k| g.cells.contains_key(k));
            if !touches {
                continue;
            }
            let Some(l) = local_fit(&g.cells, points, i as f64 + 0.5, j as f64 + 0.5, 2.5, None)
            else {
                continue;
            };
            if !img.inside(l.pred.x, l.pred.y, 1.0) {
                continue;
            }
            let half_u = 0.5 * l.u;
            let half_v = 0.5 * l.v;
            let q = [
                l.pred - half_u - half_v,
                l.pred + half_u - half_v,
                l.pred + half_u + half_v,
                l.pred - half_u + half_v,
            ];
            let v = sample_square(img, &q);
            if square_light(g.light_even, i, j) {
                ext_light.push(v);
            } else {
                ext_dark.push(v);
            }
        }
    }
    let pct = |v: &[f64], m: f64, q: f64| {
        if v.is_empty() {
            return 0.0;
        }
        let mut d: Vec<f64> = v.iter().map(|x| (x - m).abs()).collect();
        d.sort_by(|a, b| a.total_cmp(b));
        d[((d.len() as f64 * q).ceil() as usize).clamp(1, d.len()) - 1]
    };
    let p90 = |v: &[f64], m: f64| {
        let mut d: Vec<f64> = v.iter().map(|x| (x - m).abs()).collect();
        d.sort_by(|a, b| a.total_cmp(b));
        d[((d.len() as f64 * 0.9).ceil() as usize).clamp(1, d.len()) - 1]
    };
    let light_level = median(&mut light.clone());
    let dark_level = median(&mut dark.clone());
    Some(SquareCheck {
        squares: light.len() + dark.len(),
        mismatches,
        light_level,
        dark_level,
        spread: p90(&light, light_level)
            .max(p90(&dark, dark_level))
            .max(pct(&ext_light, light_level, 0.8))
            .max(pct(&ext_dark, dark_level, 0.8)),
    })
}

/// Mean grey level of the middle of a quadrilateral (corners in order): five samples between
/// the centre and 35 % of the way to each corner.
pub(crate) fn sample_square(img: &Plane, q: &[Vector2<f64>; 4]) -> f64 {
    let c = 0.25 * (q[0] + q[1] + q[2] + q[3]);
    let mut s = img.bilinear(c.x, c.y) as f64;
    for p in q {
        let t = c + 0.35 * (p - c);
        s += img.bilinear(t.x, t.y) as f64;
    }
    s / 5.0
}

pub(crate) fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Re-indexes a grid so that +i x +j is right-handed in the image, the square with lowest
/// corner (i, j) is dark when i + j is even, and indices start at 0 (column 0 may be empty
/// when both extents are even: then no rotation satisfies parity with a tight box). Among the
/// rotations that work, one with cols >= rows is preferred. Returns the new grid.
pub(crate) fn normalise(g: &Grid, points: &[Vector2<f64>]) -> Grid {
    // Handedness from a global affine fit.
    let mut cells = g.cells.clone();
    let (imin, imax, jmin, jmax) = extent(&cells);
    let cx = 0.5 * (imin + imax) as f64;
    let cy = 0.5 * (jmin + jmax) as f64;
    let rad = ((imax - imin).max(jmax - jmin) + 2) as f64;
    if let Some(l) = local_fit(&cells, points, cx, cy, rad, None)
        && l.u.x * l.v.y - l.u.y * l.v.x < 0.0
    {
        cells = cells.into_iter().map(|((i, j), k)| ((j, i), k)).collect();
    }
    let light_even = g.light_even;
    let rotate = |(i, j): (i32, i32), k: usize| match k {
        0 => (i, j),
        1 => (-j, i),
        2 => (-i, -j),
        _ => (j, -i),
    };
    let mut options = Vec::new();
    for k in 0..4 {
        let rc: Cells = cells.iter().map(|(&p, &idx)| (rotate(p, k), idx)).collect();
        let (a0, a1, b0, b1) = extent(&rc);
        // Square parity flips under a quarter turn; a shift by (a, b) adds a + b.
        let flip = (k % 2 == 1) ^ ((a0 + b0).rem_euclid(2) == 1);
        let new_light_even = light_even ^ flip;
        let cols = a1 - a0 + 1;
        let rows = b1 - b0 + 1;
        options.push((k, rc, (a0, b0), new_light_even, cols, rows));
    }
    let pick = options
        .iter()
        .filter(|o| !o.3)
        .max_by_key(|o| (o.4 >= o.5, std::cmp::Reverse(o.0)))
        .map(|o| (o.0, 0))
        .unwrap_or_else(|| {
            // No rotation gives dark-at-even with a tight box: shift i by one more.
            let o = options.iter().find(|o| o.4 >= o.5).unwrap_or(&options[0]);
            (o.0, 1)
        });
    let o = &options[pick.0];
    let (a0, b0) = o.2;
    let cells =
        o.1.iter()
            .map(|(&(i, j), &idx)| ((i - a0 + pick.1, j - b0), idx))
            .collect();
    Grid {
        cells,
        light_even: false,
    }
}

/// Whether the board's outer edge is seen beyond each side of the grid, in order
/// [-i, +i, -j, +j]: the row of outer squares just past the last corner line alternates like
/// the board, and the band beyond it (where the margin or background is) does not.
pub(crate) fn edges_seen(
    img: &Plane,
    g: &Grid,
    points: &[Vector2<f64>],
    levels: &SquareCheck,
    light_margin: bool,
) -> [bool; 4] {
    let mut out = [false; 4];
    let (imin, imax, jmin, jmax) = extent(&g.cells);
    for (side, slot) in out.iter_mut().enumerate() {
        // Walk the side in grid coordinates: `line` is the last corner line, `out_dir` the
        // outward sign, and (a, b) swap roles for the j sides.
        let (line, out_dir, along) = match side {
            0 => (imin, -1, (jmin, jmax)),
            1 => (imax, 1, (jmin, jmax)),
            2 => (jmin, -1, (imin, imax)),
            _ => (jmax, 1, (imin, imax)),
        };
        let is_i_side = side < 2;
        let to_xy = |across: f64, t: f64| if is_i_side { (across, t) } else { (t, across) };
        let mut outer = Vec::new();
        let mut beyond = Vec::new();
        let mut margin_vals: Vec<f64> = Vec::new();
        let mut rows = 0;
        for t in along.0 - 1..=along.1 {
            rows += 1;
            // The corner line must have a corner at one end of this square row.
            let has = |s: i32| {
                let key = if is_i_side { (line, s) } else { (s, line) };
                g.cells.contains_key(&key)
            };
            if !has(t) && !has(t + 1) {
                continue;
            }
            let tc = t as f64 + 0.5;
            let (ox, oy) = to_xy(line as f64 + 0.5 * out_dir as f64, tc);
            let (bx, by) = to_xy(line as f64 + 1.3 * out_dir as f64, tc);
            let (bx2, by2) = to_xy(line as f64 + 1.2 * out_dir as f64, tc);
            let (bx3, by3) = to_xy(line as f64 + 1.4 * out_dir as f64, tc);
            let Some(po) = local_fit(&g.cells, points, ox, oy, 3.0, None) else {
                continue;
            };
            let Some(pb) = local_fit(&g.cells, points, bx, by, 3.5, None) else {
                continue;
            };
            let Some(pb2) = local_fit(&g.cells, points, bx2, by2, 3.5, None) else {
                continue;
            };
            let Some(pb3) = local_fit(&g.cells, points, bx3, by3, 3.5, None) else {
                continue;
            };
            let step = po.u.norm().min(po.v.norm());
            if !img.inside(po.pred.x, po.pred.y, 0.3 * step)
                || !img.inside(pb.pred.x, pb.pred.y, 0.3 * step)
            {
                continue;
            }
            // Square with lowest corner: on the low side the outer square starts one line lower.
            let sq_line = if out_dir < 0 { line - 1 } else { line };
            let (si, sj) = if is_i_side {
                (sq_line, t)
            } else {
                (t, sq_line)
            };
            let outer_light = square_light(g.light_even, si, sj);
            let vo = disk_mean(img, po.pred, 0.15 * step);
            let vb = disk_mean(img, pb.pred, 0.12 * step);
            outer.push((vo, outer_light));
            beyond.push((vb, !outer_light));
            for q in [pb2.pred, pb3.pred] {
                margin_vals.push(img.bilinear(q.x, q.y) as f64);
            }
            margin_vals.push(vb);
        }
        if outer.len() < 2 || (outer.len() as f64) < 0.75 * rows as f64 {
            continue;
        }
        let mid = 0.5 * (levels.light_level + levels.dark_level);
        let c = levels.contrast();
        let consistent = outer.iter().filter(|(v, l)| (*v > mid) == *l).count();
        let alt = |s: &[(f64, bool)]| {
            let (mut l, mut nl, mut d, mut nd) = (0.0, 0, 0.0, 0);
            for &(v, light) in s {
                if light {
                    l += v;
                    nl += 1;
                } else {
                    d += v;
                    nd += 1;
                }
            }
            if nl == 0 || nd == 0 {
                return None;
            }
            Some(l / nl as f64 - d / nd as f64)
        };
        let (Some(a_out), Some(a_beyond)) = (alt(&outer), alt(&beyond)) else {
            continue;
        };
        // With a light margin, everything just beyond the outer squares must be light: an
        // occluder whose boundary happens to run along a corner line is then not taken for
        // the board's edge (unless it is as light as the margin).
        let margin_ok = !light_margin
            || margin_vals
                .iter()
                .all(|&v| v > levels.light_level - 0.35 * c);
        *slot = consistent as f64 >= 0.85 * outer.len() as f64
            && a_out > 0.5 * c
            && a_beyond < 0.25 * c
            && margin_ok;
    }
    out
}

fn disk_mean(img: &Plane, c: Vector2<f64>, r: f64) -> f64 {
    let mut s = 0.0;
    let mut n = 0.0;
    for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)] {
        s += img.bilinear(c.x + dx * r, c.y + dy * r) as f64;
        n += 1.0;
    }
    s / n
}

/// Homography from `src` to `dst` by the normalised DLT (Hartley). `None` when degenerate.
fn homography(src: &[Vector2<f64>], dst: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    let norm = |p: &[Vector2<f64>]| -> Matrix3<f64> {
        let c = p.iter().sum::<Vector2<f64>>() / p.len() as f64;
        let d = p.iter().map(|q| (q - c).norm()).sum::<f64>() / p.len() as f64;
        let s = if d > 1e-12 {
            std::f64::consts::SQRT_2 / d
        } else {
            1.0
        };
        Matrix3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0)
    };
    let (ts, td) = (norm(src), norm(dst));
    let n = src.len();
    if n < 4 {
        return None;
    }
    let mut a = nalgebra::DMatrix::<f64>::zeros(2 * n, 9);
    for k in 0..n {
        let s = ts * Vector3::new(src[k].x, src[k].y, 1.0);
        let d = td * Vector3::new(dst[k].x, dst[k].y, 1.0);
        let (x, y, u, v) = (s.x, s.y, d.x, d.y);
        let r0 = [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u];
        let r1 = [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v];
        for c in 0..9 {
            a[(2 * k, c)] = r0[c];
            a[(2 * k + 1, c)] = r1[c];
        }
    }
    let svd = (a.transpose() * &a).symmetric_eigen();
    let (imin, _) = svd
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|x, y| x.1.total_cmp(y.1))?;
    let h = svd.eigenvectors.column(imin);
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let h = td.try_inverse()? * hn * ts;
    h.iter().all(|v| v.is_finite()).then_some(h)
}

fn apply(h: &Matrix3<f64>, p: &Vector2<f64>) -> Option<Vector2<f64>> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    (q.z.abs() > 1e-12).then(|| Vector2::new(q.x / q.z, q.y / q.z))
}

/// Tries to join grid `b` onto grid `a` across a gap (an occluder hiding whole columns or
/// rows): a homography fitted to the corners of `a` nearest to `b` maps `b`'s corners into
/// `a`'s index space, where they must all land within 0.3 of integer positions under one
/// rotation and offset, with matching colour phase and no collisions.
pub(crate) fn try_merge(a: &Grid, b: &Grid, points: &[Vector2<f64>]) -> Option<Grid> {
    let bc = b.cells.values().map(|&k| points[k]).sum::<Vector2<f64>>() / b.cells.len() as f64;
    let mut near: Vec<((i32, i32), Vector2<f64>)> =
        a.cells.iter().map(|(&p, &k)| (p, points[k])).collect();
    near.sort_by(|x, y| (x.1 - bc).norm().total_cmp(&(y.1 - bc).norm()));
    near.truncate(16);
    let (e0, e1, f0, f1) = extent(&near.iter().map(|n| (n.0, 0)).collect());
    if near.len() < 6 || e1 - e0 < 1 || f1 - f0 < 1 {
        return None;
    }
    let idx: Vec<Vector2<f64>> = near
        .iter()
        .map(|n| Vector2::new(n.0.0 as f64, n.0.1 as f64))
        .collect();
    let px: Vec<Vector2<f64>> = near.iter().map(|n| n.1).collect();
    let h_inv = homography(&px, &idx)?;
    let mapped: Vec<((i32, i32), Vector2<f64>, usize)> = b
        .cells
        .iter()
        .map(|(&p, &k)| apply(&h_inv, &points[k]).map(|m| (p, m, k)))
        .collect::<Option<_>>()?;
    let rotate = |(i, j): (i32, i32), r: usize| match r {
        0 => (i, j),
        1 => (-j, i),
        2 => (-i, -j),
        _ => (j, -i),
    };
    let mut best: Option<(f64, usize, (i32, i32))> = None;
    for r in 0..4 {
        let mut votes: HashMap<(i32, i32), usize> = HashMap::new();
        for (p, m, _) in &mapped {
            let q = rotate(*p, r);
            *votes
                .entry((
                    (m.x - q.0 as f64).round() as i32,
                    (m.y - q.1 as f64).round() as i32,
                ))
                .or_default() += 1;
        }
        let (off, _) = votes.into_iter().max_by_key(|v| (v.1, v.0))?;
        let worst = mapped
            .iter()
            .map(|(p, m, _)| {
                let q = rotate(*p, r);
                (Vector2::new((q.0 + off.0) as f64, (q.1 + off.1) as f64) - m).norm()
            })
            .fold(0.0, f64::max);
        if best.is_none_or(|bb| worst < bb.0) {
            best = Some((worst, r, off));
        }
    }
    let (worst, r, off) = best?;
    if worst > 0.3 {
        return None;
    }
    let map = |p: (i32, i32)| {
        let q = rotate(p, r);
        (q.0 + off.0, q.1 + off.1)
    };
    let sq = [(0, 0), (1, 0), (0, 1), (1, 1)].map(map);
    let lo = (sq.iter().map(|q| q.0).min()?, sq.iter().map(|q| q.1).min()?);
    if square_light(b.light_even, 0, 0) != square_light(a.light_even, lo.0, lo.1) {
        return None;
    }
    let mut cells = a.cells.clone();
    for (p, _, k) in &mapped {
        if cells.insert(map(*p), *k).is_some() {
            return None;
        }
    }
    Some(Grid {
        cells,
        light_even: a.light_even,
    })
}
