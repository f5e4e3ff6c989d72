//! Camera rendering: stratified supersampling (a box filter over each pixel, so that the
//! light of an edge pixel is its true area coverage), lens distortion, exposure gain, noise.
//!
//! Two profiles ([`CameraProfile`]): `linear`, grey levels linear in radiance with noise
//! added to them, so mixed pixels are linear mixes of an edge's two sides; and `realistic`,
//! what a real camera does after the lens: auto exposure (the frame's mean luminance brought
//! to middle grey), vignetting, the sRGB tone curve, and sensor noise after the curve.

use image::{Rgb, RgbImage};
use nalgebra::{Point2, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use crate::camera::{LensModel, PinholeCamera};
use crate::geometry::Pose3;
use crate::sim::Scene;

/// Rendering options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions {
    /// Samples per pixel side (4 gives 16 samples a pixel). Default 4.
    pub samples_per_side: usize,
    /// Standard deviation of the additive noise, 8-bit grey levels. Default 2.
    pub noise_sigma: f64,
    /// Exposure gain applied to radiance. Default 1.
    pub gain: f64,
    /// What the camera does to light after the lens. Default linear.
    pub profile: CameraProfile,
    /// Supersample only pixels whose four corners do not see the same uniform patch (same
    /// polygon, same texel); the others take that patch's radiance, which is exact for flat
    /// faces under a distant light. Much faster on large images; features smaller than a pixel
    /// that touch no pixel corner are lost. Default false.
    pub adaptive: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            samples_per_side: 4,
            noise_sigma: 2.0,
            gain: 1.0,
            profile: CameraProfile::Linear,
            adaptive: false,
        }
    }
}

/// What a simulated camera does to light after the lens. The simulator's cameras are
/// realistic by default (`--camera linear` keeps the first camera); the bare renderer's
/// [`RenderOptions`] stay linear, for the contour training views and tests that need
/// linear values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraProfile {
    /// Values linear in light, noise added to them (the simulator's first camera); frames go
    /// into logs as PNG.
    Linear,
    /// A real camera: auto exposure, vignetting, the sRGB curve, noise after the curve; frames
    /// go into logs as JPEG at [`LOG_JPEG_QUALITY`], as a camera driver's compressed topic.
    #[default]
    Realistic,
}

/// The JPEG quality of the realistic camera's frames in logs (usb_cam's and
/// image_transport's default is 80-95; 85 is the middle of it).
pub const LOG_JPEG_QUALITY: u8 = 85;

impl CameraProfile {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            CameraProfile::Linear => "linear",
            CameraProfile::Realistic => "realistic",
        }
    }

    /// The tone curve a rig should state for this camera.
    pub fn tone_curve(self) -> crate::camera::ToneCurve {
        match self {
            CameraProfile::Linear => crate::camera::ToneCurve::Linear,
            CameraProfile::Realistic => crate::camera::ToneCurve::Srgb,
        }
    }

    /// A frame as this camera's driver puts it into a log: PNG (lossless) from the linear
    /// camera, JPEG at [`LOG_JPEG_QUALITY`] from the realistic one.
    pub fn frame_msg(
        self,
        image: &RgbImage,
        stamp_s: f64,
        frame_id: &str,
    ) -> Result<crate::log::msgs::CompressedImageMsg, image::ImageError> {
        use crate::log::convert::{jpeg_frame_msg, png_frame_msg};
        match self {
            CameraProfile::Linear => png_frame_msg(image, stamp_s, frame_id),
            CameraProfile::Realistic => jpeg_frame_msg(image, stamp_s, frame_id, LOG_JPEG_QUALITY),
        }
    }
}

/// The realistic profile's auto exposure: the frame's mean linear luminance is brought to
/// middle grey (18 %), the gain kept within what a camera's exposure range gives.
const AUTO_EXPOSURE_TARGET: f64 = 0.18;
const AUTO_EXPOSURE_GAIN: (f64, f64) = (0.25, 4.0);
/// The realistic profile's vignetting: light falls off with the square of the distance from
/// the image centre, to this fraction less at the corners (a low-cost wide lens's 25-35 %).
const VIGNETTING_AT_CORNER: f64 = 0.3;

/// Viewing rays at every pixel corner, so that samples inside a pixel interpolate them: the
/// distortion is smooth, and one inversion per corner instead of per sample makes rendering
/// 16x cheaper. A pinhole's rays are (x, y, 1) with (x, y) its normalised coordinates (they
/// interpolate as the coordinates do); a fisheye's are unit vectors, which reach 90 degrees
/// from the axis and beyond.
struct RayGrid {
    width: usize,
    coords: Vec<Vector3<f64>>,
    /// Whether the rays are unit vectors (a fisheye) rather than (x, y, 1).
    unit_rays: bool,
}

impl RayGrid {
    fn new(cam: &PinholeCamera) -> RayGrid {
        let (w, h) = (cam.width as usize + 1, cam.height as usize + 1);
        let coords = (0..w * h)
            .into_par_iter()
            .map(|i| {
                let uv = Point2::new((i % w) as f64 - 0.5, (i / w) as f64 - 0.5);
                let k = &cam.intrinsics;
                let pinhole = Vector3::new((uv.x - k.cx) / k.fx, (uv.y - k.cy) / k.fy, 1.0);
                if k.model == LensModel::Equidistant {
                    cam.ray(&uv).map_or(pinhole, |r| r.into_inner())
                } else {
                    cam.normalized_from_pixel(&uv)
                        .map_or(pinhole, |n| Vector3::new(n.x, n.y, 1.0))
                }
            })
            .collect();
        RayGrid {
            width: w,
            coords,
            unit_rays: cam.intrinsics.model == LensModel::Equidistant,
        }
    }

    /// The ray at pixel position (u, v), (u + 0.5, v + 0.5) in the grid.
    fn at(&self, u: f64, v: f64) -> Vector3<f64> {
        let (gx, gy) = (u + 0.5, v + 0.5);
        let (ix, iy) = (gx.floor() as usize, gy.floor() as usize);
        let (fx, fy) = (gx - ix as f64, gy - iy as f64);
        let c = |x: usize, y: usize| self.coords[y * self.width + x];
        let mut ray = c(ix, iy) * ((1.0 - fx) * (1.0 - fy))
            + c(ix + 1, iy) * (fx * (1.0 - fy))
            + c(ix, iy + 1) * ((1.0 - fx) * fy)
            + c(ix + 1, iy + 1) * (fx * fy);
        // A pinhole's z is 1 at every corner; the weights' sum is 1 only to rounding.
        if !self.unit_rays {
            ray.z = 1.0;
        }
        ray
    }
}

/// What a pixel corner sees: (polygon, texel), or nothing, and the radiance there.
type CornerSample = (Option<(usize, i64)>, [f64; 3]);

/// Renders the scene as seen by `cam` at `world_from_camera`.
pub fn render(
    scene: &Scene,
    cam: &PinholeCamera,
    world_from_camera: &Pose3,
    options: &RenderOptions,
    rng: &mut impl Rng,
) -> RgbImage {
    let grid = RayGrid::new(cam);
    let (w, h) = (cam.width as usize, cam.height as usize);
    let n = options.samples_per_side.max(1);
    let origin = world_from_camera.translation.vector.into();
    // What each pixel corner sees: (polygon, texel) and the radiance there.
    let corners: Option<Vec<CornerSample>> = options.adaptive.then(|| {
        grid.coords
            .par_iter()
            .map(|xn| {
                let dir = world_from_camera.rotation * xn;
                match scene.cast(&origin, &dir) {
                    None => (None, [0.0; 3]),
                    Some(hit) => {
                        let texel = scene.materials[hit.material].texel_at(&hit.point);
                        (Some((hit.polygon, texel)), scene.shade_hit(&hit))
                    }
                }
            })
            .collect()
    });
    let uniform = |u: usize, v: usize| -> Option<[f64; 3]> {
        let c = corners.as_ref()?;
        let gw = grid.width;
        let first = &c[v * gw + u];
        [
            c[v * gw + u + 1].0,
            c[(v + 1) * gw + u].0,
            c[(v + 1) * gw + u + 1].0,
        ]
        .iter()
        .all(|k| *k == first.0)
        .then_some(first.1)
    };
    // Per-row seeds drawn from the injected RNG keep the result deterministic in parallel.
    let row_seeds: Vec<u64> = (0..h).map(|_| rng.random()).collect();
    // What the samples of pixel (u, v) add up to, drawing its jitter from the row's RNG.
    let pixel_light = |u: usize, v: usize, rng: &mut rand_chacha::ChaCha8Rng| -> [f64; 3] {
        if let Some(c) = uniform(u, v) {
            return c.map(|x| x * (n * n) as f64);
        }
        let mut acc = [0.0; 3];
        for sy in 0..n {
            for sx in 0..n {
                // Stratified jitter: one sample in each sub-cell.
                let du = (sx as f64 + rng.random::<f64>()) / n as f64 - 0.5;
                let dv = (sy as f64 + rng.random::<f64>()) / n as f64 - 0.5;
                let xn = grid.at(u as f64 + du, v as f64 + dv);
                let dir = world_from_camera.rotation * xn;
                let c = scene.shade(&origin, &dir);
                for k in 0..3 {
                    acc[k] += c[k];
                }
            }
        }
        acc
    };
    let rows: Vec<Vec<[u8; 3]>> = match options.profile {
        CameraProfile::Linear => {
            let scale = options.gain * 255.0 / (n * n) as f64;
            map_pixels(
                w,
                &row_seeds,
                options.noise_sigma,
                &pixel_light,
                |acc, rng, noise| {
                    acc.map(|c| {
                        let value = c * scale
                            + if options.noise_sigma > 0.0 {
                                noise.sample(rng)
                            } else {
                                0.0
                            };
                        value.round().clamp(0.0, 255.0) as u8
                    })
                },
            )
        }
        CameraProfile::Realistic => {
            // Linear light first (0-1 at unit gain, no noise): the exposure needs the frame.
            let light = map_pixels(w, &row_seeds, 0.0, &pixel_light, |acc, _, _| {
                acc.map(|c| c * options.gain / (n * n) as f64)
            });
            realistic_pixels(&light, options.noise_sigma, rng)
        }
    };
    let mut img = RgbImage::new(cam.width, cam.height);
    for (v, row) in rows.iter().enumerate() {
        for (u, px) in row.iter().enumerate() {
            img.put_pixel(u as u32, v as u32, Rgb(*px));
        }
    }
    img
}

/// Every row's pixels, in parallel: `light` sums a pixel's samples, `finish` turns the sum
/// into the pixel, both drawing from the row's RNG (seeded by `row_seeds`, so the result is
/// deterministic) in the order of the serial renderer, with `noise` of `noise_sigma`.
fn map_pixels<T: Send>(
    width: usize,
    row_seeds: &[u64],
    noise_sigma: f64,
    light: &(dyn Fn(usize, usize, &mut rand_chacha::ChaCha8Rng) -> [f64; 3] + Sync),
    finish: impl Fn([f64; 3], &mut rand_chacha::ChaCha8Rng, &Normal<f64>) -> T + Sync,
) -> Vec<Vec<T>> {
    row_seeds
        .par_iter()
        .enumerate()
        .map(|(v, &seed)| {
            use rand::SeedableRng;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let noise = Normal::new(0.0, noise_sigma.max(1e-12)).expect("finite sigma");
            (0..width)
                .map(|u| {
                    let acc = light(u, v, &mut rng);
                    finish(acc, &mut rng, &noise)
                })
                .collect()
        })
        .collect()
}

/// The realistic profile after the lens: auto exposure, vignetting, the sRGB curve, then
/// noise of `noise_sigma` grey levels on the encoded values (where a sensor's read noise and
/// the camera's processing leave it).
fn realistic_pixels(
    light: &[Vec<[f64; 3]>],
    noise_sigma: f64,
    rng: &mut impl Rng,
) -> Vec<Vec<[u8; 3]>> {
    let h = light.len();
    let w = light.first().map_or(0, Vec::len);
    let (cu, cv) = (0.5 * (w as f64 - 1.0), 0.5 * (h as f64 - 1.0));
    let corner2 = (cu * cu + cv * cv).max(1.0);
    let vignette = |u: usize, v: usize| {
        let (du, dv) = (u as f64 - cu, v as f64 - cv);
        1.0 - VIGNETTING_AT_CORNER * (du * du + dv * dv) / corner2
    };
    let luminance = |p: &[f64; 3]| 0.2126 * p[0] + 0.7152 * p[1] + 0.0722 * p[2];
    let mean = light
        .par_iter()
        .enumerate()
        .map(|(v, row)| {
            row.iter()
                .enumerate()
                .map(|(u, p)| luminance(p) * vignette(u, v))
                .sum::<f64>()
        })
        .sum::<f64>()
        / (w * h).max(1) as f64;
    let exposure = if mean > 0.0 {
        (AUTO_EXPOSURE_TARGET / mean).clamp(AUTO_EXPOSURE_GAIN.0, AUTO_EXPOSURE_GAIN.1)
    } else {
        AUTO_EXPOSURE_GAIN.1
    };
    let curve = crate::camera::ToneCurve::Srgb;
    let row_seeds: Vec<u64> = (0..h).map(|_| rng.random()).collect();
    light
        .par_iter()
        .enumerate()
        .map(|(v, row)| {
            use rand::SeedableRng;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(row_seeds[v]);
            let noise = Normal::new(0.0, noise_sigma.max(1e-12)).expect("finite sigma");
            row.iter()
                .enumerate()
                .map(|(u, p)| {
                    let gain = exposure * vignette(u, v);
                    p.map(|c| {
                        let encoded = 255.0 * curve.encode(c * gain)
                            + if noise_sigma > 0.0 {
                                noise.sample(&mut rng)
                            } else {
                                0.0
                            };
                        encoded.round().clamp(0.0, 255.0) as u8
                    })
                })
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth test frame with some texture: a gradient and a checker of 8 px.
    fn frame() -> RgbImage {
        RgbImage::from_fn(64, 48, |u, v| {
            let check = if (u / 8 + v / 8) % 2 == 0 { 40 } else { 0 };
            Rgb([
                (u * 3 + check) as u8,
                (v * 4 + check) as u8,
                (100 + check) as u8,
            ])
        })
    }

    #[test]
    fn frames_go_into_logs_as_their_camera_sends_them() {
        use crate::image_decode::decode_compressed_msg;
        let img = frame();
        let png = CameraProfile::Linear.frame_msg(&img, 12.5, "cam").unwrap();
        assert_eq!(png.format, "png");
        assert_eq!(&png.data[..4], b"\x89PNG");
        assert_eq!(decode_compressed_msg(&png).unwrap(), img, "PNG is lossless");
        let jpeg = CameraProfile::Realistic
            .frame_msg(&img, 12.5, "cam")
            .unwrap();
        assert_eq!(jpeg.format, "jpeg");
        assert_eq!(
            &jpeg.data[..2],
            b"\xff\xd8",
            "a JPEG's start-of-image marker"
        );
        assert_eq!(
            (jpeg.header.frame_id.as_str(), jpeg.header.stamp),
            ("cam", png.header.stamp)
        );
        let back = decode_compressed_msg(&jpeg).unwrap();
        assert_eq!(back.dimensions(), img.dimensions());
        let mean_error = back
            .as_raw()
            .iter()
            .zip(img.as_raw())
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / img.as_raw().len() as f64;
        // Quality 85 keeps a smooth frame within a few levels, and it is not lossless.
        assert!(
            mean_error > 0.0 && mean_error < 3.0,
            "mean error {mean_error}"
        );
    }

    #[test]
    fn each_profile_states_its_curve() {
        use crate::camera::ToneCurve;
        assert_eq!(CameraProfile::Linear.tone_curve(), ToneCurve::Linear);
        assert_eq!(CameraProfile::Realistic.tone_curve(), ToneCurve::Srgb);
        assert_eq!(CameraProfile::default(), CameraProfile::Realistic);
    }
}
