//! What real photos of a hand-held printed board add to a clean render: a specular highlight
//! (a ceiling light on glossy print), hands holding the board by its edge, and JPEG
//! compression (8x8 blocking, ringing at edges).
//!
//! Everything here works in image space on a finished render, so both the simulator's camera
//! ([`crate::sim::camera`], RGB) and the detector's test scenes (grey) share one model. The
//! effects draw from the RNG they are given; callers pass a separate one so that turning an
//! effect on leaves the board poses of a seeded set as they were.

use std::io::Cursor;

use image::{DynamicImage, GrayImage, ImageFormat, RgbImage};
use nalgebra::Vector2;
use rand::Rng;

/// A specular highlight on glossy print: radiance added on top of the diffuse image, white,
/// shaped as an anisotropic Gaussian. Where the added radiance passes full scale minus the
/// dark squares' level, both colours clip to white and the squares under the core vanish;
/// on the flanks the contrast survives but rides on a steep brightness ramp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Glare {
    /// Centre, pixels.
    pub centre: Vector2<f64>,
    /// Standard deviations along and across the highlight's long axis, pixels.
    pub sigma_major_px: f64,
    pub sigma_minor_px: f64,
    /// Direction of the long axis, radians from +u.
    pub angle_rad: f64,
    /// Added radiance at the centre as a fraction of full scale (above 1 a core saturates).
    pub peak: f64,
}

impl Glare {
    /// Added radiance (fraction of full scale) at pixel (u, v).
    pub fn at(&self, u: f64, v: f64) -> f64 {
        let d = Vector2::new(u, v) - self.centre;
        let (c, s) = (self.angle_rad.cos(), self.angle_rad.sin());
        let a = (c * d.x + s * d.y) / self.sigma_major_px;
        let b = (-s * d.x + c * d.y) / self.sigma_minor_px;
        let q = 0.5 * (a * a + b * b);
        if q > 18.0 {
            0.0
        } else {
            self.peak * (-q).exp()
        }
    }

    /// A highlight somewhere over a board whose image is the quadrilateral `quad` (its four
    /// outer corners in order) with squares of about `square_px`: 1.5-3 squares long,
    /// 0.6-1.2 squares wide, peak 1.1-1.7 (a saturated core about a square across, as an
    /// office ceiling light on a laminated print gives at 1 m).
    pub fn random_on(rng: &mut impl Rng, quad: &[Vector2<f64>; 4], square_px: f64) -> Glare {
        let (a, b) = (rng.random_range(0.2..0.8), rng.random_range(0.2..0.8));
        let top = quad[0] * (1.0 - a) + quad[1] * a;
        let bottom = quad[3] * (1.0 - a) + quad[2] * a;
        Glare {
            centre: top * (1.0 - b) + bottom * b,
            sigma_major_px: rng.random_range(1.5..3.0) * square_px,
            sigma_minor_px: rng.random_range(0.6..1.2) * square_px,
            angle_rad: rng.random_range(0.0..std::f64::consts::PI),
            peak: rng.random_range(1.1..1.7),
        }
    }
}

/// A hand holding the board by an edge: the palm beside the board, the thumb across the
/// margin onto the board (sometimes over the outer squares and a corner there), the fingers'
/// tips curled round the edge. Convex quadrilaterals in pixels with one skin tone each.
#[derive(Debug, Clone, PartialEq)]
pub struct Hand {
    pub parts: Vec<([Vector2<f64>; 4], [f64; 3])>,
}

/// Skin tones in linear 0..1 RGB (light to dark).
const SKIN: [[f64; 3]; 3] = [[0.86, 0.66, 0.56], [0.76, 0.55, 0.43], [0.48, 0.33, 0.25]];

fn quad_along(from: Vector2<f64>, to: Vector2<f64>, width: f64) -> [Vector2<f64>; 4] {
    let d = (to - from).normalize();
    let n = Vector2::new(-d.y, d.x) * (width / 2.0);
    [from + n, to + n, to - n, from - n]
}

impl Hand {
    /// A hand gripping the board at `edge_point` (on the board's outer edge, pixels), the board
    /// lying along the unit vector `inward`; `finger_px` is a finger's width and `reach_px`
    /// how far the thumb goes past the edge onto the board.
    pub fn gripping(
        rng: &mut impl Rng,
        edge_point: Vector2<f64>,
        inward: Vector2<f64>,
        finger_px: f64,
        reach_px: f64,
    ) -> Hand {
        let inward = inward.normalize();
        let along = Vector2::new(-inward.y, inward.x);
        let tone = SKIN[rng.random_range(0..SKIN.len())];
        let shade = |rng: &mut dyn rand::RngCore, lo: f64| {
            let k = rng.random_range(lo..1.0);
            tone.map(|c| c * k)
        };
        let mut parts = Vec::new();
        // Palm: 4 fingers wide, 4.5 deep, outside the board, a little rotated.
        let tilt: f64 = rng.random_range(-0.3..0.3);
        let palm_axis = (-inward * tilt.cos() + along * tilt.sin()).normalize();
        let palm_from = edge_point + palm_axis * (0.3 * finger_px);
        let palm_to = edge_point + palm_axis * (4.8 * finger_px);
        parts.push((
            quad_along(palm_from, palm_to, 4.0 * finger_px),
            shade(rng, 0.8),
        ));
        // Fingertips curled round the edge: short stubs over the edge, up to a third of a
        // finger onto the margin.
        for k in 0..4 {
            let off = (k as f64 - 1.5) * finger_px * 0.95;
            let base = edge_point + along * off - inward * (0.8 * finger_px);
            let tip = edge_point + along * off + inward * rng.random_range(0.05..0.35) * finger_px;
            parts.push((quad_along(base, tip, 0.85 * finger_px), shade(rng, 0.7)));
        }
        // Thumb, in front of the board, towards the board's inside at an angle.
        let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let base = edge_point - inward * (1.5 * finger_px) + along * (side * 2.2 * finger_px);
        let dir = (inward + along * (-side * rng.random_range(0.0..0.5))).normalize();
        let tip = edge_point + along * (side * 2.2 * finger_px) + dir * reach_px;
        parts.push((quad_along(base, tip, 1.25 * finger_px), shade(rng, 0.75)));
        Hand { parts }
    }

    /// Pixel bounding box (u0, v0, u1, v1), clipped to a `w` x `h` image; None when outside.
    fn bbox(&self, w: u32, h: u32) -> Option<(u32, u32, u32, u32)> {
        let pts = self.parts.iter().flat_map(|(q, _)| q.iter());
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for p in pts {
            x0 = x0.min(p.x);
            y0 = y0.min(p.y);
            x1 = x1.max(p.x);
            y1 = y1.max(p.y);
        }
        let x0 = (x0.floor() - 1.0).max(0.0);
        let y0 = (y0.floor() - 1.0).max(0.0);
        let x1 = (x1.ceil() + 1.0).min(w as f64 - 1.0);
        let y1 = (y1.ceil() + 1.0).min(h as f64 - 1.0);
        (x0 <= x1 && y0 <= y1).then_some((x0 as u32, y0 as u32, x1 as u32, y1 as u32))
    }

    /// The hand's colour and coverage (0..1, 4x4 samples) at pixel (u, v); the last part
    /// drawn wins where parts overlap.
    fn sample(&self, u: f64, v: f64) -> Option<([f64; 3], f64)> {
        let mut acc = [0.0; 3];
        let mut hits = 0;
        for sy in 0..4 {
            for sx in 0..4 {
                let p = Vector2::new(
                    u + (sx as f64 + 0.5) / 4.0 - 0.5,
                    v + (sy as f64 + 0.5) / 4.0 - 0.5,
                );
                if let Some((_, tone)) = self.parts.iter().rev().find(|(q, _)| inside_convex(q, &p))
                {
                    for c in 0..3 {
                        acc[c] += tone[c];
                    }
                    hits += 1;
                }
            }
        }
        (hits > 0).then(|| (acc.map(|c| c / hits as f64), hits as f64 / 16.0))
    }

    /// Whether the hand covers any part of pixel (u, v) or lies within `margin_px` of it.
    pub fn near(&self, p: &Vector2<f64>, margin_px: f64) -> bool {
        self.parts.iter().any(|(q, _)| {
            inside_convex(q, p) || (0..4).any(|k| seg_dist(p, &q[k], &q[(k + 1) % 4]) <= margin_px)
        })
    }
}

/// Whether `p` lies inside (or on) the convex polygon `pts`, of either winding.
pub(crate) fn inside_convex(pts: &[Vector2<f64>], p: &Vector2<f64>) -> bool {
    let n = pts.len();
    let mut sign = 0.0;
    for k in 0..n {
        let (a, b) = (pts[k], pts[(k + 1) % n]);
        let c = (b - a).perp(&(p - a));
        if c != 0.0 {
            if sign == 0.0 {
                sign = c.signum();
            } else if c.signum() != sign {
                return false;
            }
        }
    }
    true
}

fn seg_dist(p: &Vector2<f64>, a: &Vector2<f64>, b: &Vector2<f64>) -> f64 {
    let t = ((p - a).dot(&(b - a)) / (b - a).norm_squared().max(1e-12)).clamp(0.0, 1.0);
    (a + (b - a) * t - p).norm()
}

/// Paints hands over an image through `put(u, v, colour, coverage)`.
pub fn paint_hands(hands: &[Hand], w: u32, h: u32, mut put: impl FnMut(u32, u32, [f64; 3], f64)) {
    for hand in hands {
        let Some((x0, y0, x1, y1)) = hand.bbox(w, h) else {
            continue;
        };
        for v in y0..=y1 {
            for u in x0..=x1 {
                if let Some((c, cov)) = hand.sample(u as f64, v as f64) {
                    put(u, v, c, cov);
                }
            }
        }
    }
}

/// Adds glare (white, clipped at full scale) where `on_board(u, v)` and paints the hands over
/// an RGB render.
pub fn apply_rgb(
    img: &mut RgbImage,
    glare: Option<&Glare>,
    on_board: impl Fn(u32, u32) -> bool,
    hands: &[Hand],
) {
    if let Some(g) = glare {
        for (u, v, px) in img.enumerate_pixels_mut() {
            let add = g.at(u as f64, v as f64);
            if add > 1e-3 && on_board(u, v) {
                for c in px.0.iter_mut() {
                    *c = (*c as f64 + 255.0 * add).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
    let (w, h) = img.dimensions();
    paint_hands(hands, w, h, |u, v, colour, cov| {
        let px = img.get_pixel_mut(u, v);
        for c in 0..3 {
            let old = px.0[c] as f64;
            px.0[c] = (old * (1.0 - cov) + 255.0 * colour[c] * cov)
                .round()
                .clamp(0.0, 255.0) as u8;
        }
    });
}

/// Encodes as baseline JPEG at `quality` (1-100) in the image's colour type, by the encoder
/// the simulator's log frames use, and decodes back, as a camera or a `CompressedImage`
/// topic would deliver the frame.
pub fn jpeg_round_trip<I>(img: &I, quality: u8) -> Result<DynamicImage, String>
where
    I: image::GenericImageView,
    I::Pixel: image::PixelWithColorType,
{
    let buf = crate::log::convert::encode_jpeg(img, quality)
        .map_err(|e| format!("JPEG encoding at quality {quality}: {e}"))?;
    image::load(Cursor::new(&buf), ImageFormat::Jpeg)
        .map_err(|e| format!("JPEG decoding at quality {quality}: {e}"))
}

/// [`jpeg_round_trip`] of an RGB image.
pub fn jpeg_round_trip_rgb(img: &RgbImage, quality: u8) -> Result<RgbImage, String> {
    Ok(jpeg_round_trip(img, quality)?.to_rgb8())
}

/// [`jpeg_round_trip`] of a grey image.
pub fn jpeg_round_trip_gray(img: &GrayImage, quality: u8) -> Result<GrayImage, String> {
    Ok(jpeg_round_trip(img, quality)?.to_luma8())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn glare_is_an_anisotropic_gaussian() {
        let g = Glare {
            centre: Vector2::new(100.0, 50.0),
            sigma_major_px: 20.0,
            sigma_minor_px: 5.0,
            angle_rad: std::f64::consts::FRAC_PI_2,
            peak: 1.5,
        };
        assert!((g.at(100.0, 50.0) - 1.5).abs() < 1e-12);
        // One sigma along the long axis (here +v) and across it (+u).
        assert!((g.at(100.0, 70.0) - 1.5 * (-0.5f64).exp()).abs() < 1e-9);
        assert!((g.at(105.0, 50.0) - 1.5 * (-0.5f64).exp()).abs() < 1e-9);
        assert_eq!(g.at(400.0, 400.0), 0.0);
    }

    #[test]
    fn hands_cover_the_edge_and_reach_onto_the_board() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let edge = Vector2::new(200.0, 100.0);
        let hand = Hand::gripping(&mut rng, edge, Vector2::new(0.0, 1.0), 10.0, 40.0);
        let mut covered = std::collections::HashSet::new();
        paint_hands(std::slice::from_ref(&hand), 400, 300, |u, v, _, cov| {
            if cov > 0.5 {
                covered.insert((u, v));
            }
        });
        // The palm lies beyond the edge (v < 100), the thumb reaches 30-40 px onto the board.
        assert!(covered.contains(&(200, 80)));
        assert!(covered.iter().any(|&(_, v)| v > 125));
        assert!(covered.iter().all(|&(_, v)| v < 148));
        assert!(hand.near(&Vector2::new(200.0, 80.0), 0.0));
        assert!(!hand.near(&Vector2::new(200.0, 250.0), 5.0));
    }

    #[test]
    fn jpeg_round_trip_keeps_the_picture_and_adds_artefacts() {
        // Squares of 5 px, off the 8x8 block grid (aligned flat blocks would code exactly).
        let img = GrayImage::from_fn(64, 48, |u, v| {
            image::Luma([if (u / 5 + v / 5) % 2 == 0 { 30 } else { 220 }])
        });
        let back = jpeg_round_trip_gray(&img, 75).unwrap();
        assert_eq!(back.dimensions(), img.dimensions());
        let diffs: Vec<i32> = img
            .pixels()
            .zip(back.pixels())
            .map(|(a, b)| (a.0[0] as i32 - b.0[0] as i32).abs())
            .collect();
        let max = *diffs.iter().max().unwrap();
        let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
        assert!(max > 0 && mean < 10.0, "max {max} mean {mean}");
    }
}
