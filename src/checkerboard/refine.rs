//! Sub-pixel refinement at full resolution: gradient orthogonality (the idea behind OpenCV's
//! `cornerSubPix`), iterated, on a locally smoothed patch, over a window scaled to the local
//! square size.
//!
//! Every pixel q on one of the two edges through the corner c has its gradient g_q normal to
//! that edge, so g_q . (q - c) = 0. The corner is the weighted least-squares solution of
//! sum_q w_q g_q g_q^T (c - q) = 0. For two straight edges the answer is exact at any angle
//! between them (perspective), and blur symmetric across an edge does not bias it.
//!
//! Hand-written rather than imageproc: imageproc has no sub-pixel corner refinement, and the
//! smoothing is done on a small patch per corner (a few hundred pixels) instead of the whole
//! full-resolution image, which is what keeps the camera path inside its time budget.

use nalgebra::{Matrix2, Vector2};

use super::plane::Plane;

/// Refinement settings in full-resolution pixels.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RefineParams {
    /// Gaussian smoothing of the patch before taking gradients.
    pub sigma_px: f64,
    /// Window radius as a fraction of the local square size.
    pub window_frac: f64,
    /// Half-width of the bands around the two edge lines that contribute, as a fraction of
    /// the local square size (at least `1 + 1.5 sigma` px). Pixels outside both bands are
    /// ignored, so the window can reach almost to the neighbouring corners (more edge pixels,
    /// less noise) without seeing the parallel edges of the neighbouring squares.
    pub band_frac: f64,
    pub min_window_px: f64,
    pub max_window_px: f64,
}

/// How far a corner's window may reach from the corner along each lattice direction, in
/// lattice units (squares): `start + a u + b v` with `-neg_i <= a <= pos_i` and
/// `-neg_j <= b <= pos_j`. On the outer corner lines of a printed board the outer squares are
/// often cut narrower than a square (OpenCV's sample board: about half a square) and end in a
/// margin or a dark frame; a window reaching past them sees that edge, which biases both
/// estimators and fails the model check, so the window is cut short on that side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Reach {
    pub pos_i: f64,
    pub neg_i: f64,
    pub pos_j: f64,
    pub neg_j: f64,
}

impl Reach {
    /// Each side at most `r`.
    pub fn capped(&self, r: f64) -> Self {
        Reach {
            pos_i: self.pos_i.min(r),
            neg_i: self.neg_i.min(r),
            pos_j: self.pos_j.min(r),
            neg_j: self.neg_j.min(r),
        }
    }

    /// Whether lattice offset (a, b) lies inside.
    #[inline]
    fn contains(&self, a: f64, b: f64) -> bool {
        a <= self.pos_i && -a <= self.neg_i && b <= self.pos_j && -b <= self.neg_j
    }
}

/// Refines `start` given the local square size `step_px` (both full-resolution pixels), using
/// only pixels within `reach` of `start`. Returns `None` when the patch leaves the image, the
/// two edge directions are not both present in the window, or the estimate wanders off.
pub(crate) fn refine_corner(
    img: &Plane,
    start: Vector2<f64>,
    u: Vector2<f64>,
    v: Vector2<f64>,
    p: &RefineParams,
    reach: &Reach,
) -> Option<Vector2<f64>> {
    let lattice_inv = Matrix2::from_columns(&[u, v]).try_inverse()?;
    let step_px = u.norm().min(v.norm());
    if step_px.is_nan() || step_px <= 0.0 {
        return None;
    }
    let nu = Vector2::new(-u.y, u.x) / u.norm();
    let nv = Vector2::new(-v.y, v.x) / v.norm();
    let band = (p.band_frac * step_px).max(1.0 + 1.5 * p.sigma_px);
    // Leave room for the blur (edges at one square's distance must stay outside the window).
    let win = (p.window_frac * step_px - 1.5 * p.sigma_px).clamp(p.min_window_px, p.max_window_px);
    let blur_r = (2.5 * p.sigma_px).ceil() as i64;
    let half = (win + 2.0).ceil() as i64 + blur_r + 2;
    let (cx, cy) = (start.x.round() as i64, start.y.round() as i64);
    if cx - half < 0 || cy - half < 0 || cx + half >= img.w as i64 || cy + half >= img.h as i64 {
        return None;
    }
    let size = (2 * half + 1) as usize;
    let x0 = (cx - half) as usize;
    let y0 = (cy - half) as usize;
    let mut patch = vec![0f64; size * size];
    for y in 0..size {
        for x in 0..size {
            patch[y * size + x] = img.at(x0 + x, y0 + y) as f64;
        }
    }
    let patch = blur_patch(&patch, size, p.sigma_px);
    // Central-difference gradients on the smoothed patch.
    let mut gx = vec![0f64; size * size];
    let mut gy = vec![0f64; size * size];
    for y in 1..size - 1 {
        for x in 1..size - 1 {
            gx[y * size + x] = 0.5 * (patch[y * size + x + 1] - patch[y * size + x - 1]);
            gy[y * size + x] = 0.5 * (patch[(y + 1) * size + x] - patch[(y - 1) * size + x]);
        }
    }
    let mut c = start;
    let sw2 = 2.0 * (0.5 * win).powi(2);
    for _ in 0..25 {
        let mut a = Matrix2::<f64>::zeros();
        let mut b = Vector2::<f64>::zeros();
        let lo_x = ((c.x - win).floor() as i64).max(x0 as i64 + 1);
        let hi_x = ((c.x + win).ceil() as i64).min(x0 as i64 + size as i64 - 2);
        let lo_y = ((c.y - win).floor() as i64).max(y0 as i64 + 1);
        let hi_y = ((c.y + win).ceil() as i64).min(y0 as i64 + size as i64 - 2);
        for y in lo_y..=hi_y {
            for x in lo_x..=hi_x {
                let q = Vector2::new(x as f64, y as f64);
                let d2 = (q - c).norm_squared();
                if d2 > win * win {
                    continue;
                }
                // Only pixels near one of the two edge lines through the current estimate.
                let dq = q - c;
                if dq.dot(&nu).abs() > band && dq.dot(&nv).abs() > band {
                    continue;
                }
                let ab = lattice_inv * (q - start);
                if !reach.contains(ab.x, ab.y) {
                    continue;
                }
                let w = (-d2 / sw2).exp();
                let k = (y as usize - y0) * size + (x as usize - x0);
                let g = Vector2::new(gx[k], gy[k]);
                let ggt = g * g.transpose() * w;
                a += ggt;
                b += ggt * q;
            }
        }
        // Both edge directions must be present: the structure tensor must not be rank one.
        let tr = a.trace();
        let det = a.determinant();
        if tr <= 0.0 || det < 0.04 * tr * tr {
            return None;
        }
        let next = a.try_inverse()? * b;
        let moved = (next - c).norm();
        c = next;
        if (c - start).norm() > 0.35 * step_px.max(4.0) {
            return None;
        }
        if moved < 1e-3 {
            break;
        }
    }
    Some(c)
}

fn blur_patch(src: &[f64], size: usize, sigma: f64) -> Vec<f64> {
    if sigma <= 0.0 {
        return src.to_vec();
    }
    let r = (2.5 * sigma).ceil() as i64;
    let k: Vec<f64> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let ks: f64 = k.iter().sum();
    let k: Vec<f64> = k.iter().map(|v| v / ks).collect();
    let s = size as i64;
    let mut tmp = vec![0f64; size * size];
    for y in 0..s {
        for x in 0..s {
            let mut acc = 0.0;
            for (t, kv) in k.iter().enumerate() {
                let xx = (x + t as i64 - r).clamp(0, s - 1);
                acc += kv * src[(y * s + xx) as usize];
            }
            tmp[(y * s + x) as usize] = acc;
        }
    }
    let mut out = vec![0f64; size * size];
    for y in 0..s {
        for x in 0..s {
            let mut acc = 0.0;
            for (t, kv) in k.iter().enumerate() {
                let yy = (y + t as i64 - r).clamp(0, s - 1);
                acc += kv * tmp[(yy * s + x) as usize];
            }
            out[(y * s + x) as usize] = acc;
        }
    }
    out
}

/// Result of [`fit_corner_model`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct ModelFit {
    pub pos: Vector2<f64>,
    /// RMS residual over the fitted pixels, in units of the half-contrast `|h|`.
    pub rel_residual: f64,
    /// Change of the fitted brightness ramp over one square (lattice step), in units of the
    /// half-contrast; 0 when the fit has no ramp.
    pub rel_ramp: f64,
}

/// erf by Abramowitz and Stegun 7.1.26 (|error| < 1.5e-7): std has no stable `erf`.
fn erf(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let y = 1.0
        - (((((1.061_405_429 * t - 1.453_152_027) * t) + 1.421_413_741) * t - 0.284_496_736) * t
            + 0.254_829_592)
            * t
            * (-x * x).exp();
    if x >= 0.0 { y } else { -y }
}

/// Fits the blurred X-junction model I = m + h erf(d1 / (sqrt2 s)) erf(d2 / (sqrt2 s)) by
/// Levenberg-Marquardt, where d1, d2 are the signed distances to two lines through the corner
/// (free angles) and s is the edge blur. All pixels within `reach` of the start take part, so
/// the window follows perspective and stays inside the four squares around the corner. Using every pixel, not only the edge
/// gradients, is what makes it the better estimator on grainy LiDAR intensity images.
///
/// With `ramp`, the model also has a linear brightness ramp gx (x - x0) + gy (y - y0): the
/// flank of a specular highlight (or uneven light) across the window, which the plain model
/// can only absorb as residual and as a shifted corner.
pub(crate) fn fit_corner_model(
    img: &Plane,
    start: Vector2<f64>,
    u: Vector2<f64>,
    v: Vector2<f64>,
    reach: &Reach,
    sigma0: f64,
    ramp: bool,
) -> Option<ModelFit> {
    let m = Matrix2::from_columns(&[u, v]);
    let minv = m.try_inverse()?;
    let step = u.norm().min(v.norm());
    // Bounding box of the window parallelogram, clipped to the image (pixels outside are
    // simply not used; too few left and the fit is refused below).
    let extent = reach
        .pos_i
        .max(reach.neg_i)
        .max(reach.pos_j)
        .max(reach.neg_j);
    let rx = extent * (u.x.abs() + v.x.abs());
    let ry = extent * (u.y.abs() + v.y.abs());
    if !start.x.is_finite() || !start.y.is_finite() || !(rx + ry).is_finite() {
        return None;
    }
    let x0 = ((start.x - rx).floor() as i64).max(0);
    let x1 = ((start.x + rx).ceil() as i64).min(img.w as i64 - 1);
    let y0 = ((start.y - ry).floor() as i64).max(0);
    let y1 = ((start.y + ry).ceil() as i64).min(img.h as i64 - 1);
    if x1 - x0 < 4 || y1 - y0 < 4 {
        return None;
    }
    let area = ((x1 - x0 + 1) * (y1 - y0 + 1)) as usize;
    let stride = ((area as f64 / 2500.0).sqrt().ceil() as i64).max(1);
    let mut pix: Vec<(Vector2<f64>, f64)> = Vec::new();
    let mut y = y0;
    while y <= y1 {
        let mut x = x0;
        while x <= x1 {
            let q = Vector2::new(x as f64, y as f64);
            let ab = minv * (q - start);
            if reach.contains(ab.x, ab.y) {
                pix.push((q, img.at(x as usize, y as usize) as f64));
            }
            x += stride;
        }
        y += stride;
    }
    if pix.len() < 30 {
        return None;
    }
    let mean = pix.iter().map(|p| p.1).sum::<f64>() / pix.len() as f64;
    // Parameters: cx, cy, theta1, theta2, m, h, s, gx, gy (the ramp about `start`, per
    // pixel; held at 0 without `ramp`).
    let mut p = [
        start.x,
        start.y,
        u.y.atan2(u.x),
        v.y.atan2(v.x),
        mean,
        0.0,
        sigma0,
        0.0,
        0.0,
    ];
    {
        let (num, den) = pix.iter().fold((0.0, 0.0), |(n, d), (q, val)| {
            let e = model_terms(&p, q).0;
            (n + (val - mean) * e, d + e * e)
        });
        p[5] = if den > 0.0 { num / den } else { 0.0 };
    }
    let predict = |p: &[f64; 9], q: &Vector2<f64>, e: f64| {
        p[4] + p[5] * e + p[7] * (q.x - start.x) + p[8] * (q.y - start.y)
    };
    let cost = |p: &[f64; 9]| -> f64 {
        pix.iter()
            .map(|(q, val)| {
                let (e, _) = model_terms(p, q);
                (val - predict(p, q, e)).powi(2)
            })
            .sum()
    };
    let np_used = if ramp { 9 } else { 7 };
    let mut c = cost(&p);
    let mut lambda = 1e-3;
    for _ in 0..30 {
        let mut jtj = nalgebra::SMatrix::<f64, 9, 9>::zeros();
        let mut jtr = nalgebra::SVector::<f64, 9>::zeros();
        for (q, val) in &pix {
            let (e, g) = model_terms(&p, q);
            let r = val - predict(&p, q, e);
            // g = [de/dcx, de/dcy, de/dth1, de/dth2, de/ds]
            let j = nalgebra::SVector::<f64, 9>::from([
                p[5] * g[0],
                p[5] * g[1],
                p[5] * g[2],
                p[5] * g[3],
                1.0,
                e,
                p[5] * g[4],
                if ramp { q.x - start.x } else { 0.0 },
                if ramp { q.y - start.y } else { 0.0 },
            ]);
            jtj += j * j.transpose();
            jtr += j * r;
        }
        let mut improved = false;
        for _ in 0..6 {
            let mut a = jtj;
            for k in 0..9 {
                a[(k, k)] *= 1.0 + lambda;
                a[(k, k)] += 1e-12;
            }
            // Without the ramp its two unknowns are pinned (identity rows, zero right side).
            for k in np_used..9 {
                a[(k, k)] = 1.0;
            }
            let Some(delta) = a.lu().solve(&jtr) else {
                break;
            };
            let mut np = p;
            for k in 0..np_used {
                np[k] += delta[k];
            }
            np[6] = np[6].clamp(0.3, 0.5 * step.max(1.0));
            let nc = cost(&np);
            if nc < c {
                let small = (delta[0].powi(2) + delta[1].powi(2)).sqrt() < 1e-4;
                p = np;
                c = nc;
                lambda = (lambda * 0.3).max(1e-9);
                improved = true;
                if small {
                    return finish_fit(&p, c, pix.len(), start, step);
                }
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    finish_fit(&p, c, pix.len(), start, step)
}

fn finish_fit(
    p: &[f64; 9],
    cost: f64,
    n: usize,
    start: Vector2<f64>,
    step: f64,
) -> Option<ModelFit> {
    let pos = Vector2::new(p[0], p[1]);
    if !pos.x.is_finite() || !pos.y.is_finite() || (pos - start).norm() > 0.3 * step.max(3.0) {
        return None;
    }
    let h = p[5].abs();
    if h.is_nan() || h <= 0.0 {
        return None;
    }
    Some(ModelFit {
        pos,
        rel_residual: (cost / n as f64).sqrt() / h,
        rel_ramp: p[7].hypot(p[8]) * step / h,
    })
}

/// erf(d1/s') erf(d2/s') at q and its derivatives with respect to cx, cy, theta1, theta2, s.
#[inline]
fn model_terms(p: &[f64; 9], q: &Vector2<f64>) -> (f64, [f64; 5]) {
    let (dx, dy) = (q.x - p[0], q.y - p[1]);
    let (s1, c1) = p[2].sin_cos();
    let (s2, c2) = p[3].sin_cos();
    // Signed distances to the lines (normals (-sin, cos)) and their angle derivatives.
    let d1 = -s1 * dx + c1 * dy;
    let d2 = -s2 * dx + c2 * dy;
    let dd1_dth = -c1 * dx - s1 * dy;
    let dd2_dth = -c2 * dx - s2 * dy;
    let sc = std::f64::consts::SQRT_2 * p[6];
    let (z1, z2) = (d1 / sc, d2 / sc);
    let (e1, e2) = (erf(z1), erf(z2));
    let k = 2.0 / std::f64::consts::PI.sqrt();
    let g1 = k * (-z1 * z1).exp() / sc; // d e1 / d d1
    let g2 = k * (-z2 * z2).exp() / sc;
    let e = e1 * e2;
    let de_dd1 = g1 * e2;
    let de_dd2 = e1 * g2;
    // d d1/d cx = s1, d d1/d cy = -c1.
    let dcx = de_dd1 * s1 + de_dd2 * s2;
    let dcy = -de_dd1 * c1 - de_dd2 * c2;
    // d z / d s = -z / s.
    let ds = -(de_dd1 * d1 + de_dd2 * d2) / p[6];
    (e, [dcx, dcy, de_dd1 * dd1_dth, de_dd2 * dd2_dth, ds])
}

/// The reach of a corner's refinement window: unlimited (`f64::INFINITY`) towards grid
/// neighbours, and towards each `open` side (no grid corner there: `[+i, -i, +j, -j]`) as far
/// as the two squares on that side stay what they are. Each of them is sampled outwards along
/// its middle; where its grey level departs from its own by more than half of `contrast`, the
/// square ends (a cut outer square meeting the margin or a frame, an occluder). The window stops
/// a blur's width (3 px, at least 0.1 square) short of that. Squares at least 0.95 of a lattice
/// step deep limit nothing: they are whole squares.
pub(crate) fn square_reach(
    img: &Plane,
    corner: Vector2<f64>,
    u: Vector2<f64>,
    v: Vector2<f64>,
    open: [bool; 4],
    contrast: f64,
) -> Reach {
    let mut out = [f64::INFINITY; 4];
    let dirs = [(u, v), (-u, v), (v, u), (-v, u)];
    for (k, &(d, p)) in dirs.iter().enumerate() {
        if !open[k] || contrast.is_nan() || contrast <= 0.0 {
            continue;
        }
        let step_px = d.norm();
        if step_px.is_nan() || step_px <= 0.0 {
            continue;
        }
        let margin = (3.0 / step_px).max(0.1);
        let sample = |t: f64, s: f64| -> f64 {
            [-0.15, 0.0, 0.15]
                .iter()
                .map(|o| {
                    let q = corner + t * d + (s * 0.5 + o) * p;
                    img.bilinear(q.x, q.y) as f64
                })
                .sum::<f64>()
                / 3.0
        };
        for s in [-1.0, 1.0] {
            let own = (sample(0.15, s) + sample(0.2, s) + sample(0.25, s)) / 3.0;
            let mut prev = (0.25, 0.0);
            let mut t = 0.3;
            while t <= 1.1 + 1e-9 {
                let dev = (sample(t, s) - own).abs();
                if dev > 0.5 * contrast {
                    // Linear interpolation of where the deviation reaches half the contrast.
                    let f = (0.5 * contrast - prev.1) / (dev - prev.1).max(1e-12);
                    let t_end = prev.0 + f.clamp(0.0, 1.0) * (t - prev.0);
                    if t_end < 0.95 {
                        out[k] = out[k].min((t_end - margin).max(0.2));
                    }
                    break;
                }
                prev = (t, dev);
                t += 0.05;
            }
        }
    }
    Reach {
        pos_i: out[0],
        neg_i: out[1],
        pos_j: out[2],
        neg_j: out[3],
    }
}
