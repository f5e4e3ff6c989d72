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
