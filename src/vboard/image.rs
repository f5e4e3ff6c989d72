//! Finding the V-board's wings in a camera image, to sub-pixel accuracy.
//!
//! 1. Colour segmentation, on the camera's own values: a pixel belongs to a wing when its
//!    chromaticity (rgb / (r+g+b), which shading leaves nearly unchanged) is near the wing's
//!    colour; the largest connected region per wing is kept, grown over its rim. The wing's
//!    colour as this camera sees it (its white balance, its light, its tone curve) is learned
//!    from the image: a pass near the printed colour finds the wing, the median chromaticity
//!    of its pixels is the colour the final pass looks for.
//! 2. A coarse quadrilateral: the region's convex hull, reduced to the four vertices whose
//!    removal would lose the most area. Corners are labelled by which edge the two wings share
//!    (the fold) and by image height.
//! 3. Sub-pixel edges, in linear light (the rig's tone curve undone): across each edge, row by row (or column by column), the edge position is
//!    the summed area coverage of a linear colour score, which is exact for a straight edge
//!    seen through a box filter (an anti-aliased render, or a sensor's pixel area). Edge points
//!    are undistorted (when the intrinsics are known) and fitted with lines, with outliers
//!    removed; the corners are the intersections of adjacent lines.
//! 4. Per wing, the homography from wing coordinates (s, z) in metres to pixels (ideal pixels
//!    when the intrinsics are known, raw pixels otherwise) through the four known corners.

use image::RgbImage;
use imageproc::point::Point;
use imageproc::region_labelling::{Connectivity, connected_components};
use nalgebra::{Matrix3, Point2, Vector2, Vector3};

use crate::camera::{PinholeCamera, ToneCurve};
use crate::geometry::Line2;
use crate::vboard::{VBoard, Wing};

/// Tunables of the image detector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageDetectorConfig {
    /// Largest chromaticity distance of a wing pixel from the wing's colour. Default 0.09.
    pub max_chroma_distance: f64,
    /// Smallest wing region, pixels. Default 150.
    pub min_area_px: usize,
    /// Largest distance between the two wings' fold corners, pixels. Default 4.
    pub max_fold_mismatch_px: f64,
    /// The camera's tone curve, undone before colours are compared and edges measured.
    /// Default linear.
    pub tone_curve: ToneCurve,
}

impl Default for ImageDetectorConfig {
    fn default() -> Self {
        ImageDetectorConfig {
            max_chroma_distance: 0.09,
            min_area_px: 150,
            max_fold_mismatch_px: 4.0,
            tone_curve: ToneCurve::Linear,
        }
    }
}

/// Corner names, in the order of [`VBoard::wing_corners`].
pub const CORNER_NAMES: [&str; 4] = ["fold bottom", "outer bottom", "outer top", "fold top"];
/// Edge names: edge i runs from corner i to corner i+1.
pub const EDGE_NAMES: [&str; 4] = ["bottom", "slanted", "top", "fold"];

/// One wing as the image shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct WingInImage {
    /// Corners in raw pixels, order of [`CORNER_NAMES`].
    pub corners_px: [Point2<f64>; 4],
    /// The same corners in the pixels the homography maps to (ideal or raw).
    pub corners: [Point2<f64>; 4],
    /// Wing coordinates (s, z, 1) in metres to pixels (ideal when intrinsics are known).
    pub homography: Matrix3<f64>,
    /// Orthogonal RMS of each edge's line fit, pixels, order of [`EDGE_NAMES`].
    pub edge_rms_px: [f64; 4],
    /// Sub-pixel samples used per edge (after outlier removal).
    pub edge_samples: [usize; 4],
    pub area_px: usize,
}

/// The board as one image shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageBoardDetection {
    /// `[left, right]`, as seen from the robot (the left wing is on the image's left).
    pub wings: [WingInImage; 2],
    /// Whether pixels are ideal (intrinsics known, distortion removed) or raw.
    pub ideal_pixels: bool,
    /// Largest distance between the fold corners found by the two wings, pixels.
    pub fold_mismatch_px: f64,
}

/// Why the board was not found in an image.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImageDetectionFailure {
    #[error("no {wing:?} wing region of the board's colour ({area} pixels, need {needed})")]
    WingNotFound {
        wing: Wing,
        area: usize,
        needed: usize,
    },
    #[error("the {wing:?} wing region is not a quadrilateral")]
    NotAQuadrilateral { wing: Wing },
    #[error("the wings do not share a fold (corners {mismatch_px:.1} px apart, by their {stage})")]
    NoSharedFold {
        mismatch_px: f64,
        stage: &'static str,
    },
    #[error("the wings are in the wrong order: the left wing is right of the right wing")]
    WingsSwapped,
    #[error("the {wing:?} wing touches the image border: the whole board must be in view")]
    AtBorder { wing: Wing },
    #[error("the {wing:?} wing's {edge} edge could not be located")]
    EdgeFailed { wing: Wing, edge: &'static str },
}

/// Each 8-bit value's linear light, 0-255 (see [`ToneCurve::linear_table`]).
type Linear = [f64; 256];

fn linear(lin: &Linear, rgb: [u8; 3]) -> [f64; 3] {
    rgb.map(|c| lin[c as usize])
}

/// A pixel's chromaticity on the camera's own values; none for a pixel too dark to have a
/// reliable colour.
fn pixel_chroma(rgb: [u8; 3]) -> Option<[f64; 3]> {
    let s = rgb[0] as f64 + rgb[1] as f64 + rgb[2] as f64;
    (s > 40.0).then(|| [rgb[0] as f64 / s, rgb[1] as f64 / s, rgb[2] as f64 / s])
}

fn chroma_distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// How far a region grows from its pixels of the wing's colour, in multiples of the
/// tolerance, and at most [`GROW_PX`] pixels out (hysteresis, as Canny's, kept to the rim):
/// a wing's rim, where JPEG's halved colour resolution and the blur mix the wing with what is
/// behind it, joins the region it borders, so the coarse outline reaches the true edge rather
/// than stopping a few pixels inside it; a wall or floor of a nearby hue is not reached.
const GROW_TOLERANCE: f64 = 2.0;
const GROW_PX: u8 = 3;

/// Every pixel's chromaticity (r and g; b is what is left), NaN where the pixel is too dark to
/// have one: computed once per image, for the several passes that compare colours.
struct Chromas {
    width: u32,
    height: u32,
    rg: Vec<[f32; 2]>,
}

impl Chromas {
    fn new(img: &RgbImage) -> Chromas {
        let rg = img
            .pixels()
            .map(|p| pixel_chroma(p.0).map_or([f32::NAN; 2], |c| [c[0] as f32, c[1] as f32]))
            .collect();
        Chromas {
            width: img.width(),
            height: img.height(),
            rg,
        }
    }

    fn at(&self, x: u32, y: u32) -> Option<[f64; 3]> {
        let [r, g] = self.rg[(y * self.width + x) as usize];
        (!r.is_nan()).then_some([r as f64, g as f64, 1.0 - r as f64 - g as f64])
    }
}

/// The pixels of the largest region whose chromaticity is within `tolerance` of `target` and
/// nearer it than `other`, grown over neighbours within [`GROW_TOLERANCE`] times as much.
fn colour_region(
    chromas: &Chromas,
    target: &[f64; 3],
    other: &[f64; 3],
    tolerance: f64,
) -> Vec<Point<i32>> {
    let (w, h) = (chromas.width, chromas.height);
    // Within the tolerance (the core), and within the growth tolerance (the rim's candidates).
    let mut core = image::GrayImage::new(w, h);
    let mut near = vec![false; (w * h) as usize];
    for y in 0..h {
        for x in 0..w {
            let Some(c) = chromas.at(x, y) else { continue };
            let d = chroma_distance(&c, target);
            if d >= tolerance * GROW_TOLERANCE || d >= chroma_distance(&c, other) {
                continue;
            }
            near[(y * w + x) as usize] = true;
            if d < tolerance {
                core.put_pixel(x, y, image::Luma([255]));
            }
        }
    }
    let near_core =
        imageproc::morphology::dilate(&core, imageproc::distance_transform::Norm::LInf, GROW_PX);
    let grown = image::GrayImage::from_fn(w, h, |x, y| {
        let rim = near[(y * w + x) as usize] && near_core.get_pixel(x, y).0[0] > 0;
        image::Luma([if rim { 255 } else { 0 }])
    });
    let labels = connected_components(&grown, Connectivity::Eight, image::Luma([0u8]));
    // A region's size is its count of pixels of the wing's colour; the grown rim comes with
    // it but does not make a region of rim alone win.
    let mut counts: Vec<usize> = Vec::new();
    for (l, m) in labels.pixels().zip(core.pixels()) {
        let l = l.0[0] as usize;
        if l > 0 && m.0[0] == 255 {
            if counts.len() <= l {
                counts.resize(l + 1, 0);
            }
            counts[l] += 1;
        }
    }
    let Some((best, _)) = counts.iter().enumerate().skip(1).max_by_key(|(_, c)| **c) else {
        return Vec::new();
    };
    labels
        .enumerate_pixels()
        .filter(|(_, _, l)| l.0[0] as usize == best)
        .map(|(x, y, _)| Point::new(x as i32, y as i32))
        .collect()
}

/// How far the loose pass reaches from the printed colour, in multiples of the tight pass's
/// tolerance: far enough for a white balance a few hundred kelvin off or a tone curve not
/// quite the assumed one (both move a saturated print's chromaticity by 0.1-0.2), not so
/// far that the two wings' colours meet.
const LOOSE_TOLERANCE: f64 = 2.5;

/// Each wing's colour as this image shows it: the median chromaticity of the largest region
/// near the printed colour (the printed colour itself where no such region is big enough).
fn learned_colours(chromas: &Chromas, board: &VBoard, cfg: &ImageDetectorConfig) -> [[f64; 3]; 2] {
    // The print as this camera's values would show it under white light: through the rig's
    // tone curve first, then through the other one (a rig that names the wrong curve costs a
    // tight pass, not the wing).
    let other_curve = match cfg.tone_curve {
        ToneCurve::Linear => ToneCurve::Srgb,
        ToneCurve::Srgb => ToneCurve::Linear,
    };
    let printed = |curve: ToneCurve| {
        Wing::BOTH.map(|w| {
            let rgb = board
                .wing_rgb(w)
                .map(|c| (255.0 * curve.encode(c as f64 / 255.0)).round() as u8);
            pixel_chroma(rgb).unwrap_or([1.0 / 3.0; 3])
        })
    };
    let nominal = printed(cfg.tone_curve);
    let candidates = [nominal, printed(other_curve)];
    let (w, h) = (chromas.width as i32, chromas.height as i32);
    let at_border = |r: &[Point<i32>]| {
        r.iter()
            .any(|p| p.x <= 0 || p.y <= 0 || p.x >= w - 1 || p.y >= h - 1)
    };
    let mut learned = nominal;
    for (i, colour) in learned.iter_mut().enumerate() {
        // The tight passes first: the loose one reaches further and can find a wall of a
        // nearby hue instead, so it is only for a wing the tight passes miss. Of the two
        // curves' regions big enough, the one clear of the image border (where a wall or the
        // floor runs out), then the larger: a wall's blob can be clear of the border too, so
        // both are looked at.
        let mut region: Vec<Point<i32>> = Vec::new();
        for reach in [1.0, LOOSE_TOLERANCE] {
            let found = candidates.iter().map(|target| {
                colour_region(
                    chromas,
                    &target[i],
                    &target[1 - i],
                    cfg.max_chroma_distance * reach,
                )
            });
            if let Some(best) = found
                .filter(|r| r.len() >= cfg.min_area_px)
                .max_by_key(|r| (!at_border(r), r.len()))
            {
                region = best;
                break;
            }
        }
        if region.is_empty() {
            continue;
        }
        let mut channels: [Vec<f64>; 3] = Default::default();
        for p in &region {
            if let Some(c) = chromas.at(p.x as u32, p.y as u32) {
                for k in 0..3 {
                    channels[k].push(c[k]);
                }
            }
        }
        let m = channels.map(|v| crate::geometry::median(&v));
        if let [Some(r), Some(g), Some(b)] = m {
            *colour = [r, g, b];
        }
    }
    learned
}

fn polygon_area(p: &[Point2<f64>]) -> f64 {
    let n = p.len();
    0.5 * (0..n)
        .map(|i| p[i].x * p[(i + 1) % n].y - p[(i + 1) % n].x * p[i].y)
        .sum::<f64>()
        .abs()
}

/// Reduces a convex polygon to four vertices: greedily drop the vertex that loses least area,
/// then move each corner to the hull vertex between its neighbours that gives the largest
/// quadrilateral (greedy removal alone can keep a vertex next to a blunt corner).
fn reduce_to_quad(hull: Vec<Point2<f64>>) -> Option<[Point2<f64>; 4]> {
    let n = hull.len();
    if n < 4 {
        return None;
    }
    let mut idx: Vec<usize> = (0..n).collect();
    while idx.len() > 4 {
        let m = idx.len();
        let loss = |i: usize| {
            let (a, b, c) = (
                hull[idx[(i + m - 1) % m]],
                hull[idx[i]],
                hull[idx[(i + 1) % m]],
            );
            0.5 * ((b - a).perp(&(c - a))).abs()
        };
        let worst = (0..m).min_by(|&i, &j| loss(i).total_cmp(&loss(j)))?;
        idx.remove(worst);
    }
    let area_of = |q: &[usize]| polygon_area(&q.iter().map(|&i| hull[i]).collect::<Vec<_>>());
    for _ in 0..10 {
        let mut changed = false;
        for c in 0..4 {
            let (prev, next) = (idx[(c + 3) % 4], idx[(c + 1) % 4]);
            let mut best = (area_of(&idx), idx[c]);
            let mut j = (prev + 1) % n;
            while j != next {
                let mut trial = idx.clone();
                trial[c] = j;
                let a = area_of(&trial);
                if a > best.0 + 1e-9 {
                    best = (a, j);
                }
                j = (j + 1) % n;
            }
            if best.1 != idx[c] {
                idx[c] = best.1;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    Some([hull[idx[0]], hull[idx[1]], hull[idx[2]], hull[idx[3]]])
}

fn distance_to_segment(p: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>) -> f64 {
    let ab = b - a;
    let t = ((p - a).dot(&ab) / ab.norm_squared().max(1e-12)).clamp(0.0, 1.0);
    (p - (a + ab * t)).norm()
}

/// Orders a quad's corners as [fold bottom, outer bottom, outer top, fold top], the fold being
/// the edge nearest the other wing's quad.
fn label_corners(quad: &[Point2<f64>; 4], other: &[Point2<f64>; 4]) -> [Point2<f64>; 4] {
    let dist_to_other = |p: &Point2<f64>| {
        (0..4)
            .map(|i| distance_to_segment(p, &other[i], &other[(i + 1) % 4]))
            .fold(f64::MAX, f64::min)
    };
    let fold = (0..4)
        .min_by(|&i, &j| {
            let mi = nalgebra::center(&quad[i], &quad[(i + 1) % 4]);
            let mj = nalgebra::center(&quad[j], &quad[(j + 1) % 4]);
            (dist_to_other(&mi) + dist_to_other(&quad[i]) + dist_to_other(&quad[(i + 1) % 4]))
                .total_cmp(
                    &(dist_to_other(&mj)
                        + dist_to_other(&quad[j])
                        + dist_to_other(&quad[(j + 1) % 4])),
                )
        })
        .unwrap_or(0);
    let (a, b) = (fold, (fold + 1) % 4);
    // Fold top has the smaller v; walk from fold top away from fold bottom.
    let (top, bottom) = if quad[a].y < quad[b].y {
        (a, b)
    } else {
        (b, a)
    };
    let step = if (top + 1) % 4 == bottom { 3 } else { 1 };
    let outer_top = (top + step) % 4;
    let outer_bottom = (outer_top + step) % 4;
    [quad[bottom], quad[outer_bottom], quad[outer_top], quad[top]]
}

/// An image and the table that reads its values as linear light.
#[derive(Clone, Copy)]
struct LinearView<'a> {
    img: &'a RgbImage,
    lin: &'a Linear,
    curve: ToneCurve,
}

/// A pixel's linear colour score (its linear light projected on `d`).
fn score_at(img: &RgbImage, lin: &Linear, d: &Vector3<f64>, x: i64, y: i64) -> Option<f64> {
    if x < 0 || y < 0 || x >= img.width() as i64 || y >= img.height() as i64 {
        return None;
    }
    let p = linear(lin, img.get_pixel(x as u32, y as u32).0);
    Some(d.x * p[0] + d.y * p[1] + d.z * p[2])
}

fn mean_colour(
    img: &RgbImage,
    lin: &Linear,
    at: impl Iterator<Item = Point2<f64>>,
) -> Option<Vector3<f64>> {
    let (mut sum, mut n) = (Vector3::zeros(), 0);
    for p in at {
        let (x, y) = (p.x.round() as i64, p.y.round() as i64);
        if x >= 0 && y >= 0 && x < img.width() as i64 && y < img.height() as i64 {
            let c = linear(lin, img.get_pixel(x as u32, y as u32).0);
            sum += Vector3::new(c[0], c[1], c[2]);
            n += 1;
        }
    }
    (n > 0).then(|| sum / n as f64)
}

/// Sub-pixel samples of one edge from `a` to `b` (raw pixels), the wing's inside towards
/// `inside`. `predict` gives the raw edge position near a raw point (the chord, or the line
/// found by a previous pass). Samples closer than `margins` (pixels, at a and at b) to the
/// corners are skipped.
fn edge_samples(
    view: LinearView<'_>,
    a: &Point2<f64>,
    b: &Point2<f64>,
    inside: &Point2<f64>,
    half_window: i64,
    margins: (f64, f64),
    predict: &dyn Fn(&Point2<f64>) -> Point2<f64>,
) -> Vec<Point2<f64>> {
    let LinearView { img, lin, curve } = view;
    let dir = b - a;
    let len = dir.norm();
    let unit = dir / len.max(1e-9);
    let normal = Vector2::new(-unit.y, unit.x);
    let inward = if normal.dot(&(inside - a)) > 0.0 {
        normal
    } else {
        -normal
    };
    // The linear score that best separates the two sides near this edge.
    let along = |t: f64, off: f64| a + unit * t + inward * off;
    let ts: Vec<f64> = (1..10).map(|i| len * i as f64 / 10.0).collect();
    let (Some(cin), Some(cout)) = (
        mean_colour(img, lin, ts.iter().map(|&t| along(t, 3.0))),
        mean_colour(img, lin, ts.iter().map(|&t| along(t, -3.0))),
    ) else {
        return Vec::new();
    };
    let contrast = cin - cout;
    // Enough contrast for sub-pixel samples, judged on the camera's own values (where its
    // noise is about the same at every level): linear light squeezes a dark edge's
    // difference, though its pixels are as clear as a bright one's.
    let encoded = |c: &Vector3<f64>| c.map(|x| 255.0 * curve.encode(x / 255.0));
    if (encoded(&cin) - encoded(&cout)).norm() < 20.0 {
        log::debug!(
            "edge {a}-{b}: contrast {:.1} too low ({cin:?} / {cout:?})",
            contrast.norm()
        );
        return Vec::new();
    }
    let mut level_fail = 0;
    let d = contrast / contrast.norm();
    let vertical = unit.y.abs() > unit.x.abs();
    let mut out = Vec::new();
    // Rows (for steep edges) or columns (for flat ones) crossed by the edge.
    let (s0, s1) = if vertical {
        (a.y.min(b.y), a.y.max(b.y))
    } else {
        (a.x.min(b.x), a.x.max(b.x))
    };
    let first = s0.ceil() as i64;
    let last = s1.floor() as i64;
    for s in first..=last {
        let t_chord = if vertical {
            (s as f64 - a.y) / dir.y
        } else {
            (s as f64 - a.x) / dir.x
        };
        let at = a + dir * t_chord;
        let t_len = t_chord * len;
        if t_len < margins.0 || t_len > len - margins.1 {
            continue;
        }
        let p = predict(&at);
        let centre = if vertical { p.x } else { p.y };
        let i0 = (centre - half_window as f64).round() as i64;
        let i1 = (centre + half_window as f64).round() as i64;
        let sample = |i: i64| {
            if vertical {
                score_at(img, lin, &d, i, s)
            } else {
                score_at(img, lin, &d, s, i)
            }
        };
        // Which way the inside lies along this row/column.
        let inside_positive = if vertical {
            inward.x > 0.0
        } else {
            inward.y > 0.0
        };
        let (lo1, lo2, hi1, hi2) = (
            sample(i0 - 1),
            sample(i0 - 2),
            sample(i1 + 1),
            sample(i1 + 2),
        );
        let (Some(lo1), Some(lo2), Some(hi1), Some(hi2)) = (lo1, lo2, hi1, hi2) else {
            continue;
        };
        let (lo, hi) = (0.5 * (lo1 + lo2), 0.5 * (hi1 + hi2));
        let (level_in, level_out) = if inside_positive { (hi, lo) } else { (lo, hi) };
        if (level_in - level_out) < 0.5 * contrast.norm() {
            level_fail += 1;
            continue;
        }
        let mut coverage = 0.0;
        let mut ok = true;
        for i in i0..=i1 {
            match sample(i) {
                Some(v) => coverage += (v - level_out) / (level_in - level_out),
                None => ok = false,
            }
        }
        if !ok {
            continue;
        }
        let edge = if inside_positive {
            i1 as f64 + 0.5 - coverage
        } else {
            i0 as f64 - 0.5 + coverage
        };
        out.push(if vertical {
            Point2::new(edge, s as f64)
        } else {
            Point2::new(s as f64, edge)
        });
    }
    log::debug!(
        "edge {a}-{b}: {} samples, {level_fail} rows of too little contrast (contrast {:.1})",
        out.len(),
        contrast.norm()
    );
    out
}

/// Robust line fit: total least squares, then twice dropping points beyond 3 sigma.
fn robust_line(points: &[Point2<f64>]) -> Option<(Line2, f64, usize)> {
    let (mut line, mut rms) = Line2::fit(points)?;
    let mut kept: Vec<Point2<f64>> = points.to_vec();
    for _ in 0..3 {
        let thr = (3.0 * rms).max(0.15);
        kept = points
            .iter()
            .copied()
            .filter(|p| line.signed_distance(p).abs() <= thr)
            .collect();
        let (l, r) = Line2::fit(&kept)?;
        line = l;
        rms = r;
    }
    Some((line, rms, kept.len()))
}

/// Homography mapping four source points exactly to four destination points.
pub fn homography_from_4(src: &[Point2<f64>; 4], dst: &[Point2<f64>; 4]) -> Option<Matrix3<f64>> {
    let mut a = nalgebra::SMatrix::<f64, 8, 8>::zeros();
    let mut rhs = nalgebra::SVector::<f64, 8>::zeros();
    for i in 0..4 {
        let (x, y, u, v) = (src[i].x, src[i].y, dst[i].x, dst[i].y);
        a.set_row(
            2 * i,
            &nalgebra::RowSVector::<f64, 8>::from_row_slice(&[
                x,
                y,
                1.0,
                0.0,
                0.0,
                0.0,
                -u * x,
                -u * y,
            ]),
        );
        a.set_row(
            2 * i + 1,
            &nalgebra::RowSVector::<f64, 8>::from_row_slice(&[
                0.0,
                0.0,
                0.0,
                x,
                y,
                1.0,
                -v * x,
                -v * y,
            ]),
        );
        rhs[2 * i] = u;
        rhs[2 * i + 1] = v;
    }
    let h = a.lu().solve(&rhs)?;
    Some(Matrix3::new(
        h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0,
    ))
}

/// Applies a homography to a point.
pub fn apply_homography(h: &Matrix3<f64>, p: &Point2<f64>) -> Point2<f64> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    Point2::new(q.x / q.z, q.y / q.z)
}

fn detect_wing(
    view: LinearView<'_>,
    wing: Wing,
    coarse: &[Point2<f64>; 4],
    area_px: usize,
    board: &VBoard,
    camera: Option<&PinholeCamera>,
) -> Result<WingInImage, ImageDetectionFailure> {
    let to_ideal = |p: &Point2<f64>| camera.and_then(|c| c.ideal_from_pixel(p)).unwrap_or(*p);
    let to_raw = |p: &Point2<f64>| camera.map(|c| c.pixel_from_ideal(p)).unwrap_or(*p);
    let centroid = Point2::from(
        (coarse[0].coords + coarse[1].coords + coarse[2].coords + coarse[3].coords) / 4.0,
    );
    let mut lines: Vec<Line2> = Vec::with_capacity(4);
    let mut rms = [0.0; 4];
    let mut counts = [0usize; 4];
    for e in 0..4 {
        let (a, b) = (coarse[e], coarse[(e + 1) % 4]);
        let (prev, next) = (coarse[(e + 3) % 4], coarse[(e + 2) % 4]);
        // Keep clear of the neighbouring edges: a window of half-width w across this edge
        // meets an edge at angle theta within (w + 1) / tan(theta) of the corner.
        let margin =
            |corner: &Point2<f64>, towards: &Point2<f64>, neighbour: &Point2<f64>, w: f64| {
                let u = (towards - corner).normalize();
                let v = (neighbour - corner).normalize();
                let tan = (u.perp(&v).abs() / u.dot(&v).abs().max(1e-6)).max(0.15);
                (w + 1.0) / tan + 1.5
            };
        // Pass 1 along the coarse chord with a wide window, pass 2 around the fitted line.
        let chord = |p: &Point2<f64>| *p;
        // Short edges (the foot of a wing) get narrower windows, so that more of them is usable.
        let (w1, w2) = if (b - a).norm() < 40.0 {
            (3, 2)
        } else {
            (5, 3)
        };
        let m1 = (
            margin(&a, &b, &prev, w1 as f64),
            margin(&b, &a, &next, w1 as f64),
        );
        let first = edge_samples(view, &a, &b, &centroid, w1, m1, &chord);
        let ideal: Vec<Point2<f64>> = first.iter().map(to_ideal).collect();
        let fitted = if ideal.len() >= 3 {
            robust_line(&ideal)
        } else {
            None
        };
        let line = match fitted {
            Some((line, _, _)) => {
                let predict = |p: &Point2<f64>| to_raw(&line.project(&to_ideal(p)));
                let m2 = (
                    margin(&a, &b, &prev, w2 as f64),
                    margin(&b, &a, &next, w2 as f64),
                );
                let second: Vec<Point2<f64>> =
                    edge_samples(view, &a, &b, &centroid, w2, m2, &predict)
                        .iter()
                        .map(to_ideal)
                        .collect();
                match if second.len() >= 3 {
                    robust_line(&second)
                } else {
                    None
                } {
                    Some((l, r, n)) => {
                        rms[e] = r;
                        counts[e] = n;
                        l
                    }
                    None => line,
                }
            }
            // Too short for sub-pixel samples: report it rather than guess the corner.
            None => {
                return Err(ImageDetectionFailure::EdgeFailed {
                    wing,
                    edge: EDGE_NAMES[e],
                });
            }
        };
        lines.push(line);
    }
    let mut corners = [Point2::origin(); 4];
    for (i, corner) in corners.iter_mut().enumerate() {
        // Corner i joins edge i-1 and edge i.
        *corner =
            lines[(i + 3) % 4]
                .intersect(&lines[i])
                .ok_or(ImageDetectionFailure::EdgeFailed {
                    wing,
                    edge: EDGE_NAMES[i],
                })?;
        // The coarse hull corner can sit a few pixels off at a blunt tip; far off is a failure.
        if (to_raw(corner) - coarse[i]).norm() > 15.0 {
            return Err(ImageDetectionFailure::EdgeFailed {
                wing,
                edge: EDGE_NAMES[i],
            });
        }
    }
    let homography = homography_from_4(&board.wing_corners(), &corners)
        .ok_or(ImageDetectionFailure::NotAQuadrilateral { wing })?;
    Ok(WingInImage {
        corners_px: corners.map(|c| to_raw(&c)),
        corners,
        homography,
        edge_rms_px: rms,
        edge_samples: counts,
        area_px,
    })
}

/// Finds both wings of the board in an image.
pub fn detect_in_image(
    img: &RgbImage,
    board: &VBoard,
    camera: Option<&PinholeCamera>,
    cfg: &ImageDetectorConfig,
) -> Result<ImageBoardDetection, ImageDetectionFailure> {
    let lin = cfg.tone_curve.linear_table();
    // Colours are compared on the camera's own values: JPEG's colour noise and a dim wing's
    // quantisation grow when a tone curve is undone, and the colours are learned from the
    // image anyway. Edges are measured in linear light (below).
    let chromas = Chromas::new(img);
    let colours = learned_colours(&chromas, board, cfg);
    let mut coarse = Vec::new();
    let mut areas = Vec::new();
    for wing in Wing::BOTH {
        let i = wing.index();
        let region = colour_region(
            &chromas,
            &colours[i],
            &colours[1 - i],
            cfg.max_chroma_distance,
        );
        if region.len() < cfg.min_area_px {
            return Err(ImageDetectionFailure::WingNotFound {
                wing,
                area: region.len(),
                needed: cfg.min_area_px,
            });
        }
        let (w, h) = (img.width() as i32, img.height() as i32);
        if region
            .iter()
            .any(|p| p.x <= 0 || p.y <= 0 || p.x >= w - 1 || p.y >= h - 1)
        {
            return Err(ImageDetectionFailure::AtBorder { wing });
        }
        let hull: Vec<Point2<f64>> = imageproc::geometry::convex_hull(region.clone())
            .iter()
            .map(|p| Point2::new(p.x as f64, p.y as f64))
            .collect();
        let quad = reduce_to_quad(hull).ok_or(ImageDetectionFailure::NotAQuadrilateral { wing })?;
        // A quadrilateral should cover most of the region's hull.
        if polygon_area(&quad) < 0.6 * region.len() as f64 {
            return Err(ImageDetectionFailure::NotAQuadrilateral { wing });
        }
        coarse.push(quad);
        areas.push(region.len());
    }
    let left = label_corners(&coarse[0], &coarse[1]);
    let right = label_corners(&coarse[1], &coarse[0]);
    let coarse_mismatch = (left[0] - right[0]).norm().max((left[3] - right[3]).norm());
    if coarse_mismatch > 8.0 {
        return Err(ImageDetectionFailure::NoSharedFold {
            mismatch_px: coarse_mismatch,
            stage: "coarse outlines",
        });
    }
    if left[1].x > right[1].x || left[2].x > right[2].x {
        return Err(ImageDetectionFailure::WingsSwapped);
    }
    let view = LinearView {
        img,
        lin: &lin,
        curve: cfg.tone_curve,
    };
    let l = detect_wing(view, Wing::Left, &left, areas[0], board, camera)?;
    let r = detect_wing(view, Wing::Right, &right, areas[1], board, camera)?;
    // In raw pixels, what the image shows: a fisheye's ideal pixels are magnified towards
    // the edge of its field, which would inflate the same mismatch there.
    let mismatch = (l.corners_px[0] - r.corners_px[0])
        .norm()
        .max((l.corners_px[3] - r.corners_px[3]).norm());
    if mismatch > cfg.max_fold_mismatch_px {
        return Err(ImageDetectionFailure::NoSharedFold {
            mismatch_px: mismatch,
            stage: "sub-pixel edges",
        });
    }
    Ok(ImageBoardDetection {
        wings: [l, r],
        ideal_pixels: camera.is_some(),
        fold_mismatch_px: mismatch,
    })
}

impl ImageBoardDetection {
    /// Pixel of the fold at height `z_m` (the mean of what the two wings say).
    pub fn fold_pixel(&self, z_m: f64) -> Point2<f64> {
        let p = Point2::new(0.0, z_m);
        nalgebra::center(
            &apply_homography(&self.wings[0].homography, &p),
            &apply_homography(&self.wings[1].homography, &p),
        )
    }

    /// Pixel of a wing's slanted edge at height `z_m`.
    pub fn edge_pixel(&self, board: &VBoard, wing: Wing, z_m: f64) -> Point2<f64> {
        apply_homography(
            &self.wings[wing.index()].homography,
            &Point2::new(board.width_at(z_m), z_m),
        )
    }

    /// Pixel of a wing point at wing coordinates `(s, z)`.
    pub fn wing_pixel(&self, wing: Wing, s_m: f64, z_m: f64) -> Point2<f64> {
        apply_homography(&self.wings[wing.index()].homography, &Point2::new(s_m, z_m))
    }
}
