//! Corner candidates: a multi-radius ChESS response, non-maximum suppression, and the ring
//! test that turns a response peak into a verified X-junction with two edge directions.
//!
//! ChESS (Bennett and Lasenby 2014) compares 16 samples on a ring: opposite samples must agree
//! (rejects edges), samples a quarter turn apart must differ (rejects blobs and plain edges),
//! and the ring mean must match the centre (rejects lines and stripes). It is cheap (16 reads
//! per pixel and radius) and much more specific than a Hessian-determinant or Harris response,
//! which also fire on L-corners of any rectangle in the background.

use std::f64::consts::PI;

use nalgebra::Vector2;

use super::plane::Plane;

/// ChESS response at every pixel, the maximum over the given ring radii (pixels). Pixels
/// closer than the largest radius to the border get `f32::MIN`.
/// cos(k pi / 8), k = 0..16; sin(k pi / 8) is entry (k + 12) % 16.
const RING16_COS: [f32; 16] = [
    1.0,
    0.923_879_5,
    std::f32::consts::FRAC_1_SQRT_2,
    0.382_683_4,
    0.0,
    -0.382_683_4,
    -std::f32::consts::FRAC_1_SQRT_2,
    -0.923_879_5,
    -1.0,
    -0.923_879_5,
    -std::f32::consts::FRAC_1_SQRT_2,
    -0.382_683_4,
    0.0,
    0.382_683_4,
    std::f32::consts::FRAC_1_SQRT_2,
    0.923_879_5,
];

/// With `ramp`, a linear brightness ramp across each ring is taken out of the
/// opposite-sample differences (see below).
pub(crate) fn chess_response(img: &Plane, radii: &[f64], ramp: bool) -> Plane {
    let mut out = Plane::new(img.w, img.h);
    out.data.iter_mut().for_each(|v| *v = f32::MIN);
    let w = img.w as isize;
    for &r in radii {
        let offsets: Vec<isize> = (0..16)
            .map(|k| {
                let a = k as f64 * PI / 8.0;
                let dx = (r * a.cos()).round() as isize;
                let dy = (r * a.sin()).round() as isize;
                dy * w + dx
            })
            .collect();
        let m = r.ceil() as usize + 1;
        if img.w <= 2 * m || img.h <= 2 * m {
            continue;
        }
        let d = &img.data;
        for y in m..img.h - m {
            for x in m..img.w - m {
                let c = (y * img.w + x) as isize;
                let mut s = [0f32; 16];
                for k in 0..16 {
                    s[k] = d[(c + offsets[k]) as usize];
                }
                let mut sum_resp = 0.0;
                for n in 0..4 {
                    sum_resp += ((s[n] + s[n + 8]) - (s[n + 4] + s[n + 12])).abs();
                }
                // The ring's first harmonic is a linear brightness ramp across it (the flank
                // of a glare blob, uneven light), which an X-junction never has: taken out of
                // the opposite-sample differences, the ramp no longer cancels the response of
                // a corner on it. Edges still score below zero (their sum term is ~0).
                let (mut a1, mut b1) = (0.0, 0.0);
                for k in (0..16).filter(|_| ramp) {
                    a1 += s[k] * RING16_COS[k];
                    b1 += s[k] * RING16_COS[(k + 12) % 16];
                }
                let (a1, b1) = (a1 / 8.0, b1 / 8.0);
                let mut diff_resp = 0.0;
                for n in 0..8 {
                    let ramp = 2.0 * (a1 * RING16_COS[n] + b1 * RING16_COS[(n + 12) % 16]);
                    diff_resp += (s[n] - s[n + 8] - ramp).abs();
                }
                let ring_mean = s.iter().sum::<f32>() / 16.0;
                let ci = c as usize;
                let centre =
                    (d[ci] * 4.0 + d[ci - 1] + d[ci + 1] + d[ci - img.w] + d[ci + img.w]) / 8.0;
                let resp = sum_resp - diff_resp - 16.0 * (ring_mean - centre).abs();
                let o = &mut out.data[y * img.w + x];
                if resp > *o {
                    *o = resp;
                }
            }
        }
    }
    out
}

/// Local maxima of `resp` above `threshold` in a (2r+1)^2 window, strongest first, at most
/// `max_count`, each with a sub-pixel offset from a 3x3 quadratic fit.
pub(crate) fn local_maxima(
    resp: &Plane,
    threshold: f32,
    r: usize,
    max_count: usize,
) -> Vec<(Vector2<f64>, f32)> {
    let mut peaks = Vec::new();
    if resp.w <= 2 * r + 2 || resp.h <= 2 * r + 2 {
        return peaks;
    }
    for y in r + 1..resp.h - r - 1 {
        for x in r + 1..resp.w - r - 1 {
            let v = resp.at(x, y);
            if v <= threshold {
                continue;
            }
            let mut is_max = true;
            'win: for yy in y - r..=y + r {
                for xx in x - r..=x + r {
                    let u = resp.at(xx, yy);
                    // Ties go to the first pixel in raster order so a plateau gives one peak.
                    if u > v || (u == v && (yy, xx) < (y, x)) {
                        is_max = false;
                        break 'win;
                    }
                }
            }
            if !is_max {
                continue;
            }
            let dx = quad_peak(resp.at(x - 1, y), v, resp.at(x + 1, y));
            let dy = quad_peak(resp.at(x, y - 1), v, resp.at(x, y + 1));
            peaks.push((Vector2::new(x as f64 + dx, y as f64 + dy), v));
        }
    }
    peaks.sort_by(|a, b| b.1.total_cmp(&a.1));
    peaks.truncate(max_count);
    peaks
}

fn quad_peak(a: f32, b: f32, c: f32) -> f64 {
    let den = (a - 2.0 * b + c) as f64;
    if den.abs() < 1e-12 {
        return 0.0;
    }
    (0.5 * (a - c) as f64 / den).clamp(-0.5, 0.5)
}

/// A verified X-junction: four alternating sectors on a ring around it, two straight edge
/// lines through it.
#[derive(Debug, Clone)]
pub(crate) struct XCorner {
    /// Position in working-image pixels (intersection of the two edge lines).
    pub pos: Vector2<f64>,
    /// Angles (rad, [0, 2pi)) where the ring crosses the mean, increasing.
    pub crossings: [f64; 4],
    /// Whether the sector from `crossings[k]` to `crossings[k + 1]` is light.
    pub light: [bool; 4],
    /// Light minus dark sector mean (normalised intensity units).
    pub contrast: f64,
    /// Contrast over the ring residual noise.
    pub cnr: f64,
    /// ChESS response at the peak.
    pub response: f32,
}

impl XCorner {
    /// Whether the direction at angle `phi` from the corner lies in a light sector.
    pub fn light_towards(&self, phi: f64) -> bool {
        let phi = phi.rem_euclid(2.0 * PI);
        for k in 0..4 {
            let a = self.crossings[k];
            let b = if k == 3 {
                self.crossings[0] + 2.0 * PI
            } else {
                self.crossings[k + 1]
            };
            if (phi >= a && phi < b) || (phi + 2.0 * PI >= a && phi + 2.0 * PI < b) {
                return self.light[k];
            }
        }
        self.light[0]
    }

    /// The two edge-line angles (rad, modulo pi).
    pub fn edge_angles(&self) -> [f64; 2] {
        [
            mean_axis(self.crossings[0], self.crossings[2]),
            mean_axis(self.crossings[1], self.crossings[3]),
        ]
    }

    /// Whether both lattice directions `u` and `v` run along this corner's edges within `tol`
    /// radians (in either pairing).
    pub fn edges_match(&self, u: &Vector2<f64>, v: &Vector2<f64>, tol: f64) -> bool {
        let [e0, e1] = self.edge_angles();
        let au = u.y.atan2(u.x);
        let av = v.y.atan2(v.x);
        (axis_diff(au, e0) < tol && axis_diff(av, e1) < tol)
            || (axis_diff(au, e1) < tol && axis_diff(av, e0) < tol)
    }
}

/// Difference between two line directions, modulo pi, in [0, pi/2].
pub(crate) fn axis_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(PI);
    d.min(PI - d)
}

/// Mean direction of two nearly opposite ring crossings, as a line angle modulo pi.
fn mean_axis(a: f64, b: f64) -> f64 {
    let (c, s) = (
        (2.0 * a).cos() + (2.0 * b).cos(),
        (2.0 * a).sin() + (2.0 * b).sin(),
    );
    0.5 * s.atan2(c)
}

/// Limits for [`x_test`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct XTestLimits {
    /// Smallest light-minus-dark contrast (normalised units).
    pub min_contrast: f64,
    /// Smallest contrast-to-noise ratio on the ring.
    pub min_cnr: f64,
    /// Largest deviation of two opposite crossings from a straight line (rad).
    pub max_bend_rad: f64,
    /// Smallest angle between the two edge lines (rad).
    pub min_edge_angle_rad: f64,
    /// Whether a ring that fails is tried again without its first harmonic (a brightness
    /// ramp across it); the glare pass of [`crate::checkerboard::detect_checkerboard`].
    pub ramp: bool,
}

const RING_SAMPLES: usize = 48;

/// Tests whether `pos` is an X-junction on `img` (already smoothed) by sampling a ring of
/// radius `r`: exactly four mean crossings, pairwise opposite (two straight edges through the
/// centre), sectors alternating light/dark with the two light (and the two dark) sectors alike.
/// On success the position is moved to the intersection of the two edge lines and the test is
/// repeated once there.
pub(crate) fn x_test(
    img: &Plane,
    pos: Vector2<f64>,
    r: f64,
    limits: &XTestLimits,
    response: f32,
) -> Option<XCorner> {
    let first = ring_analysis(img, pos, r, limits)?;
    let moved = first.pos;
    if (moved - pos).norm() > 0.5 * r {
        return None;
    }
    let mut second = ring_analysis(img, moved, r, limits)?;
    if (second.pos - moved).norm() > 0.35 * r {
        return None;
    }
    second.response = response;
    Some(second)
}

fn ring_analysis(img: &Plane, c: Vector2<f64>, r: f64, limits: &XTestLimits) -> Option<XCorner> {
    if !img.inside(c.x, c.y, r + 1.0) {
        return None;
    }
    let n = RING_SAMPLES;
    let step = 2.0 * PI / n as f64;
    let mut raw = [0f64; RING_SAMPLES];
    for (k, v) in raw.iter_mut().enumerate() {
        let a = k as f64 * step;
        *v = img.bilinear(c.x + r * a.cos(), c.y + r * a.sin()) as f64;
    }
    let mean = raw.iter().sum::<f64>() / n as f64;
    raw.iter_mut().for_each(|v| *v -= mean);
    ring_sectors(c, r, &raw, limits).or_else(|| {
        if !limits.ramp {
            return None;
        }
        // A corner on a brightness ramp (a glare blob's flank) has the ramp as the ring's
        // first harmonic: its light sectors differ and its crossings shift. An X-junction has
        // no first harmonic of its own, so the ring is tried once more without it.
        let (mut a1, mut b1) = (0.0, 0.0);
        for (k, v) in raw.iter().enumerate() {
            let a = k as f64 * step;
            a1 += v * a.cos();
            b1 += v * a.sin();
        }
        let (a1, b1) = (2.0 * a1 / n as f64, 2.0 * b1 / n as f64);
        let mut flat = raw;
        for (k, v) in flat.iter_mut().enumerate() {
            let a = k as f64 * step;
            *v -= a1 * a.cos() + b1 * a.sin();
        }
        ring_sectors(c, r, &flat, limits)
    })
}

/// Sector analysis of mean-free ring samples `raw` around `c`.
fn ring_sectors(
    c: Vector2<f64>,
    r: f64,
    raw: &[f64; RING_SAMPLES],
    limits: &XTestLimits,
) -> Option<XCorner> {
    let n = RING_SAMPLES;
    let step = 2.0 * PI / n as f64;
    // A [1 2 1] circular smoothing against single-sample noise crossings.
    let mut sm = [0f64; RING_SAMPLES];
    for k in 0..n {
        sm[k] = 0.25 * raw[(k + n - 1) % n] + 0.5 * raw[k] + 0.25 * raw[(k + 1) % n];
    }
    let mut cross = Vec::with_capacity(4);
    for k in 0..n {
        let (a, b) = (sm[k], sm[(k + 1) % n]);
        if (a >= 0.0) != (b >= 0.0) {
            let t = if a != b { a / (a - b) } else { 0.5 };
            cross.push((k as f64 + t) * step);
            if cross.len() > 4 {
                return None;
            }
        }
    }
    if cross.len() != 4 {
        return None;
    }
    let crossings = [cross[0], cross[1], cross[2], cross[3]];
    // Opposite crossings must lie on one straight line through the centre.
    let bend = |a: f64, b: f64| ((b - a) - PI).abs();
    if bend(crossings[0], crossings[2]) > limits.max_bend_rad
        || bend(crossings[1], crossings[3]) > limits.max_bend_rad
    {
        return None;
    }
    // Sector means from samples away from the crossings (those are mixed pixels).
    let guard = 0.6 * step + 1.0 / r;
    let mut sums = [0f64; 4];
    let mut counts = [0usize; 4];
    let mut member = [usize::MAX; RING_SAMPLES];
    for k in 0..n {
        let a = k as f64 * step;
        let sector = sector_of(&crossings, a);
        let lo = crossings[sector];
        let hi = if sector == 3 {
            crossings[0] + 2.0 * PI
        } else {
            crossings[sector + 1]
        };
        let a2 = if a < lo { a + 2.0 * PI } else { a };
        if a2 - lo < guard || hi - a2 < guard {
            continue;
        }
        sums[sector] += raw[k];
        counts[sector] += 1;
        member[k] = sector;
    }
    if counts.contains(&0) {
        return None;
    }
    let means: Vec<f64> = (0..4).map(|k| sums[k] / counts[k] as f64).collect();
    let mut resid = 0.0;
    let mut nres = 0usize;
    for k in 0..n {
        if member[k] != usize::MAX {
            resid += (raw[k] - means[member[k]]).powi(2);
            nres += 1;
        }
    }
    let noise = (resid / nres as f64).sqrt();
    let light0 = means[0] > 0.0;
    let (l0, l1, d0, d1) = if light0 {
        (means[0], means[2], means[1], means[3])
    } else {
        (means[1], means[3], means[0], means[2])
    };
    if l0 <= 0.0 || l1 <= 0.0 || d0 >= 0.0 || d1 >= 0.0 {
        return None;
    }
    let contrast = l0.min(l1) - d0.max(d1);
    let mean_contrast = 0.5 * (l0 + l1 - d0 - d1);
    if contrast < limits.min_contrast {
        return None;
    }
    // The two light squares (and the two dark ones) of a checkerboard corner look alike; an
    // arbitrary junction of four differently grey regions does not.
    if (l0 - l1).abs() + (d0 - d1).abs() > 0.6 * mean_contrast {
        return None;
    }
    let cnr = contrast / noise.max(1e-6);
    if cnr < limits.min_cnr {
        return None;
    }
    // Edge lines through opposite crossings; their intersection is the better centre.
    let p = |a: f64| c + r * Vector2::new(a.cos(), a.sin());
    let (p0, p2, p1, p3) = (
        p(crossings[0]),
        p(crossings[2]),
        p(crossings[1]),
        p(crossings[3]),
    );
    let d_a = p2 - p0;
    let d_b = p3 - p1;
    let angle = axis_diff(d_a.y.atan2(d_a.x), d_b.y.atan2(d_b.x));
    if angle < limits.min_edge_angle_rad {
        return None;
    }
    let pos = intersect(p0, d_a, p1, d_b)?;
    Some(XCorner {
        pos,
        crossings,
        light: [light0, !light0, light0, !light0],
        contrast,
        cnr,
        response: 0.0,
    })
}

fn sector_of(crossings: &[f64; 4], a: f64) -> usize {
    for k in 0..3 {
        if a >= crossings[k] && a < crossings[k + 1] {
            return k;
        }
    }
    3
}

/// Intersection of the lines p + s d and q + t e.
pub(crate) fn intersect(
    p: Vector2<f64>,
    d: Vector2<f64>,
    q: Vector2<f64>,
    e: Vector2<f64>,
) -> Option<Vector2<f64>> {
    let den = d.x * e.y - d.y * e.x;
    if den.abs() < 1e-9 * d.norm() * e.norm() {
        return None;
    }
    let w = q - p;
    let s = (w.x * e.y - w.y * e.x) / den;
    Some(p + s * d)
}

/// Uniform bucket grid over candidate positions for radius queries. Hand-written rather than
/// a k-d tree (kiddo): the points are 2D, a few thousand at most, with a known useful radius,
/// and a bucket grid needs no extra dependency.
pub(crate) struct Buckets {
    cell: f64,
    nx: usize,
    ny: usize,
    cells: Vec<Vec<usize>>,
}

impl Buckets {
    pub fn new(points: &[Vector2<f64>], w: usize, h: usize, cell: f64) -> Self {
        let nx = (w as f64 / cell).ceil().max(1.0) as usize;
        let ny = (h as f64 / cell).ceil().max(1.0) as usize;
        let mut b = Buckets {
            cell,
            nx,
            ny,
            cells: vec![Vec::new(); nx * ny],
        };
        for (i, p) in points.iter().enumerate() {
            let k = b.key(p);
            b.cells[k].push(i);
        }
        b
    }

    /// Adds point `i` (already pushed onto the caller's point list).
    pub fn insert(&mut self, i: usize, p: &Vector2<f64>) {
        let k = self.key(p);
        self.cells[k].push(i);
    }

    fn key(&self, p: &Vector2<f64>) -> usize {
        let cx = ((p.x / self.cell).floor().max(0.0) as usize).min(self.nx - 1);
        let cy = ((p.y / self.cell).floor().max(0.0) as usize).min(self.ny - 1);
        cy * self.nx + cx
    }

    /// Indices of points within `radius` of `q` (unsorted).
    pub fn within(&self, points: &[Vector2<f64>], q: &Vector2<f64>, radius: f64) -> Vec<usize> {
        let mut out = Vec::new();
        if !q.x.is_finite() || !q.y.is_finite() {
            return out;
        }
        let x0 = ((q.x - radius) / self.cell).floor().max(0.0) as usize;
        let y0 = ((q.y - radius) / self.cell).floor().max(0.0) as usize;
        let x1 = (((q.x + radius) / self.cell).floor().max(0.0) as usize).min(self.nx - 1);
        let y1 = (((q.y + radius) / self.cell).floor().max(0.0) as usize).min(self.ny - 1);
        for cy in y0..=y1.max(y0).min(self.ny - 1) {
            for cx in x0.min(self.nx - 1)..=x1 {
                for &i in &self.cells[cy * self.nx + cx] {
                    if (points[i] - q).norm() <= radius {
                        out.push(i);
                    }
                }
            }
        }
        out
    }
}
