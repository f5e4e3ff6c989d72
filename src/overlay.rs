//! Overlay pictures: every LiDAR's scan points drawn on the camera image through the calibrated
//! homographies, so a user can see the fit at a glance.

use image::{Rgb, RgbImage};
use imageproc::drawing::{draw_filled_circle_mut, draw_hollow_circle_mut};
use nalgebra::Point2;

use crate::calib::vboard::LidarCalibrationResult;

/// Colours per LiDAR, in the order of the calibration results.
pub const COLOURS: [[u8; 3]; 4] = [[255, 235, 0], [255, 0, 200], [0, 255, 120], [0, 220, 255]];

/// Draws each LiDAR's points (`points[i]` for `results[i]`) on a copy of `image`.
pub fn draw_overlay(
    image: &RgbImage,
    results: &[&LidarCalibrationResult],
    points: &[&[Point2<f64>]],
) -> RgbImage {
    let mut out = image.clone();
    for (i, (result, pts)) in results.iter().zip(points).enumerate() {
        let colour = Rgb(COLOURS[i % COLOURS.len()]);
        for p in pts.iter() {
            let Some(uv) = result.pixel(p) else { continue };
            if uv.x >= 0.0 && uv.y >= 0.0 && uv.x < out.width() as f64 && uv.y < out.height() as f64
            {
                draw_filled_circle_mut(
                    &mut out,
                    (uv.x.round() as i32, uv.y.round() as i32),
                    1,
                    colour,
                );
            }
        }
    }
    out
}

/// Marks a pixel with a ring (used for the measured correspondences).
pub fn mark(image: &mut RgbImage, uv: &Point2<f64>, colour: [u8; 3]) {
    draw_hollow_circle_mut(
        image,
        (uv.x.round() as i32, uv.y.round() as i32),
        4,
        Rgb(colour),
    );
}

/// A map frame for a person to check: the contours (white, or the object's colour where the
/// map placed one), each LiDAR's projected hits (one colour per LiDAR) and, per placed
/// object, its index and heights.
pub fn draw_map_frame(
    image: &RgbImage,
    contours: &[Vec<[f32; 2]>],
    placed: &[(usize, String)],
    hits: &[Vec<Point2<f64>>],
    edges: Option<&image::GrayImage>,
) -> RgbImage {
    use imageproc::drawing::draw_line_segment_mut;
    let mut out = image.clone();
    if let Some(e) = edges {
        // The detector's outline pixels, dark blue, under the rest.
        let (sx, sy) = (
            out.width() as f64 / e.width() as f64,
            out.height() as f64 / e.height() as f64,
        );
        for (x, y, p) in e.enumerate_pixels() {
            if p[0] > 0 {
                let (u, v) = ((x as f64 * sx) as u32, (y as f64 * sy) as u32);
                for du in 0..sx.ceil() as u32 {
                    for dv in 0..sy.ceil() as u32 {
                        if u + du < out.width() && v + dv < out.height() {
                            out.put_pixel(u + du, v + dv, Rgb([0, 0, 160]));
                        }
                    }
                }
            }
        }
    }
    for (ci, poly) in contours.iter().enumerate() {
        let colour = if placed.iter().any(|(c, _)| *c == ci) {
            Rgb([255, 0, 255])
        } else {
            Rgb([255, 255, 255])
        };
        for w in poly.windows(2) {
            draw_line_segment_mut(&mut out, (w[0][0], w[0][1]), (w[1][0], w[1][1]), colour);
        }
    }
    for (i, pts) in hits.iter().enumerate() {
        let colour = Rgb(COLOURS[i % COLOURS.len()]);
        for uv in pts {
            if uv.x >= 0.0 && uv.y >= 0.0 && uv.x < out.width() as f64 && uv.y < out.height() as f64
            {
                draw_filled_circle_mut(&mut out, (uv.x as i32, uv.y as i32), 1, colour);
            }
        }
    }
    out
}
