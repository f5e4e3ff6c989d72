//! The contour detector: the encoder-decoder in `models/contour.onnx` (built into the
//! binary), run by tract.
//!
//! Per image: resize to the model's 320x320 (bilinear), normalise, run, then thin the
//! probability map by non-maximum suppression across the edge direction, threshold, close
//! small gaps and trace every closed outline into a polygon with its area and bounding box, in
//! the original image's pixels. The model is loaded and optimised once; `detect` takes `&self`.

use std::path::{Path, PathBuf};

use image::{GrayImage, Luma, RgbImage};
use imageproc::distance_transform::Norm;
use imageproc::morphology::close;
use tract_onnx::prelude::*;
use tract_onnx::tract_hir::infer::Factoid;

use crate::contour::label::{Region, fill_outer_contours};

/// The model's input side.
pub const MODEL_SIZE: usize = 320;
/// Normalisation the model was trained with (`models/train_contour.py`).
pub const MEAN: [f32; 3] = [0.5, 0.5, 0.5];
pub const STD: [f32; 3] = [0.25, 0.25, 0.25];

/// The shipped model (`models/contour.onnx`), built into the binary: a copied or installed
/// `lidarcam` needs no file of the source tree.
pub const SHIPPED_MODEL: &[u8] = include_bytes!("../../models/contour.onnx");

/// How the shipped model is named in messages (it has no path).
pub const SHIPPED_MODEL_NAME: &str = "<the model built into lidarcam>";

#[derive(Debug, thiserror::Error)]
pub enum ContourError {
    #[error("{path}: cannot load the ONNX model: {message}")]
    Model { path: PathBuf, message: String },
    #[error(
        "{path}: the model takes {found}, expected a [1, 3, {MODEL_SIZE}, {MODEL_SIZE}] f32 image"
    )]
    InputShape { path: PathBuf, found: String },
    #[error(
        "{path}: the model gives {found}, expected one probability per input pixel ([1, 1, {MODEL_SIZE}, {MODEL_SIZE}])"
    )]
    OutputShape { path: PathBuf, found: String },
    #[error("inference failed: {0}")]
    Run(String),
    #[error("the image is empty ({0}x{1})")]
    EmptyImage(u32, u32),
}

type Plan = std::sync::Arc<TypedSimplePlan>;

/// A loaded, optimised detector.
pub struct ContourDetector {
    plan: Plan,
    /// Probability above which a thinned pixel is an outline. Default 0.18: the shipped model's
    /// best single threshold (ODS) on its validation set (seeds 200 and 201, linear and
    /// realistic views), not on the test set.
    pub threshold: f32,
    /// Regions smaller than this (model pixels) are dropped.
    pub min_area: f64,
}

/// One detected object: its outline polygon and size, in the input image's pixels.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DetectedObject {
    pub polygon: Vec<[f32; 2]>,
    pub area_px: f64,
    /// `[x_min, y_min, x_max, y_max]`.
    pub bbox: [f32; 4],
    /// Whether the outline closes (false: an open curve, `area_px` half its pixel count).
    pub closed: bool,
}

/// What `detect` returns.
pub struct Detection {
    /// The model's probability map, 320x320, row-major.
    pub probability: Vec<f32>,
    /// Thinned outline pixels over the threshold, 320x320 (255 on 0).
    pub edges: GrayImage,
    pub objects: Vec<DetectedObject>,
    /// Milliseconds in pre-processing, inference and post-processing.
    pub timings_ms: [f64; 3],
}

/// The largest model file read: the shipped model is about 1 MB.
pub const MAX_MODEL_BYTES: u64 = 256 << 20;

impl ContourDetector {
    /// Loads an ONNX model file.
    pub fn load(path: &Path) -> Result<ContourDetector, ContourError> {
        // Read with a bound (a model is a few MB; `/dev/zero` is not read to its end) and
        // the system's own cause: missing, a folder, a FIFO nobody writes to.
        let bytes =
            crate::input::read_bounded(path, MAX_MODEL_BYTES).map_err(|e| ContourError::Model {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        let model = tract_onnx::onnx()
            .model_for_read(&mut std::io::Cursor::new(bytes))
            .map_err(|e| ContourError::Model {
                path: path.to_path_buf(),
                message: format!("{e:#}"),
            })?;
        Self::from_model(model, path)
    }

    /// Loads the model built into the binary ([`SHIPPED_MODEL`]).
    pub fn shipped() -> Result<ContourDetector, ContourError> {
        let path = Path::new(SHIPPED_MODEL_NAME);
        let model = tract_onnx::onnx()
            .model_for_read(&mut std::io::Cursor::new(SHIPPED_MODEL))
            .map_err(|e| ContourError::Model {
                path: path.to_path_buf(),
                message: format!("{e:#}"),
            })?;
        Self::from_model(model, path)
    }

    /// The model file `path` when given, else the shipped one.
    pub fn load_or_shipped(path: Option<&Path>) -> Result<ContourDetector, ContourError> {
        match path {
            Some(p) => Self::load(p),
            None => Self::shipped(),
        }
    }

    /// Checks and optimises a parsed model; `path` names it in errors.
    fn from_model(model: InferenceModel, path: &Path) -> Result<ContourDetector, ContourError> {
        let model_err = |e: TractError| ContourError::Model {
            path: path.to_path_buf(),
            message: format!("{e:#}"),
        };
        // Check the declared input before pinning it: a wrong model gets a clear message.
        let fact = model.input_fact(0).map_err(model_err)?;
        let shape = fact.shape.concretize().map(|d| {
            d.iter()
                .map(|x| x.to_i64().unwrap_or(-1))
                .collect::<Vec<_>>()
        });
        let expected = [1, 3, MODEL_SIZE as i64, MODEL_SIZE as i64];
        let wrong = shape.as_ref().is_some_and(|s| {
            s.len() != 4 || s.iter().zip(expected).any(|(a, b)| *a != b && *a >= 0)
        });
        if wrong {
            return Err(ContourError::InputShape {
                path: path.to_path_buf(),
                found: format!("{:?}", shape.unwrap_or_default()),
            });
        }
        let plan = model
            .with_input_fact(0, f32::fact([1, 3, MODEL_SIZE, MODEL_SIZE]).into())
            .and_then(|m| m.into_optimized())
            .and_then(|m| m.into_runnable())
            .map_err(model_err)?;
        // The output is checked at load too: a model of another output shape would fail on
        // every frame, each failure far from its cause.
        if let Ok(fact) = plan.model().output_fact(0)
            && let Some(dims) = fact.shape.as_concrete()
            && dims.iter().product::<usize>() != MODEL_SIZE * MODEL_SIZE
        {
            return Err(ContourError::OutputShape {
                path: path.to_path_buf(),
                found: format!("{dims:?}"),
            });
        }
        Ok(ContourDetector {
            plan,
            threshold: 0.18,
            min_area: 30.0,
        })
    }

    /// The probability map of `img` (any size; resized to the model's input).
    pub fn probability(&self, img: &RgbImage) -> Result<(Vec<f32>, [f64; 2]), ContourError> {
        let (w, h) = img.dimensions();
        if w == 0 || h == 0 {
            return Err(ContourError::EmptyImage(w, h));
        }
        let t0 = std::time::Instant::now();
        let resized = if (w as usize, h as usize) == (MODEL_SIZE, MODEL_SIZE) {
            img.clone()
        } else {
            image::imageops::resize(
                img,
                MODEL_SIZE as u32,
                MODEL_SIZE as u32,
                image::imageops::FilterType::Triangle,
            )
        };
        let n = MODEL_SIZE * MODEL_SIZE;
        let mut data = vec![0f32; 3 * n];
        for (i, p) in resized.pixels().enumerate() {
            for c in 0..3 {
                data[c * n + i] = (p.0[c] as f32 / 255.0 - MEAN[c]) / STD[c];
            }
        }
        let input = Tensor::from_shape(&[1, 3, MODEL_SIZE, MODEL_SIZE], &data)
            .map_err(|e| ContourError::Run(e.to_string()))?;
        let pre = t0.elapsed().as_secs_f64() * 1e3;
        let t1 = std::time::Instant::now();
        let out = self
            .plan
            .run(tvec!(input.into()))
            .map_err(|e| ContourError::Run(format!("{e:#}")))?;
        let view = out[0]
            .to_plain_array_view::<f32>()
            .map_err(|e| ContourError::Run(e.to_string()))?;
        if view.len() != n {
            return Err(ContourError::Run(format!(
                "the model returned {} values, expected {n}",
                view.len()
            )));
        }
        let prob: Vec<f32> = view.iter().copied().collect();
        Ok((prob, [pre, t1.elapsed().as_secs_f64() * 1e3]))
    }

    /// Outlines and objects of `img`.
    pub fn detect(&self, img: &RgbImage) -> Result<Detection, ContourError> {
        let (probability, [pre, run]) = self.probability(img)?;
        let t2 = std::time::Instant::now();
        let thin = thin_edges(&probability, MODEL_SIZE, MODEL_SIZE, self.threshold);
        let edges = threshold_map(&thin, MODEL_SIZE, MODEL_SIZE, self.threshold);
        // Close gaps of up to two pixels so outlines trace as closed curves, then fill and trace.
        let closed = close(&edges, Norm::LInf, 2);
        let (filled, regions) = fill_outer_contours(&closed, self.min_area);
        let regions =
            with_border_cut_regions(regions, border_cut_regions(&closed, &filled, self.min_area));
        let (sx, sy) = (
            img.width() as f32 / MODEL_SIZE as f32,
            img.height() as f32 / MODEL_SIZE as f32,
        );
        let objects = regions
            .into_iter()
            .map(|r: Region| DetectedObject {
                polygon: r
                    .polygon
                    .iter()
                    .map(|p| {
                        [
                            (p[0] as f32 + 0.5) * sx - 0.5,
                            (p[1] as f32 + 0.5) * sy - 0.5,
                        ]
                    })
                    .collect(),
                area_px: r.area * (sx * sy) as f64,
                bbox: [
                    r.bbox[0] as f32 * sx,
                    r.bbox[1] as f32 * sy,
                    (r.bbox[2] + 1) as f32 * sx - 1.0,
                    (r.bbox[3] + 1) as f32 * sy - 1.0,
                ],
                closed: r.closed,
            })
            .collect();
        Ok(Detection {
            probability,
            edges,
            objects,
            timings_ms: [pre, run, t2.elapsed().as_secs_f64() * 1e3],
        })
    }
}

/// Adds the frame-closed regions, dropping the open curves they replace.
fn with_border_cut_regions(mut regions: Vec<Region>, border: Vec<Region>) -> Vec<Region> {
    let inside =
        |a: &[i32; 4], b: &[i32; 4]| a[0] >= b[0] && a[1] >= b[1] && a[2] <= b[2] && a[3] <= b[3];
    regions.retain(|r| r.closed || !border.iter().any(|b| inside(&r.bbox, &b.bbox)));
    regions.extend(border);
    regions
}

/// Objects cut by the image border: their outline is open, so it encloses nothing. The image
/// frame closes it: a connected stretch of pixels that are neither outline nor a closed region
/// is an object cut by the frame when it touches one side and is under a third of the image,
/// or two adjacent sides (a corner) and is under a tenth; the floor and the walls touch
/// opposite sides or three, and are larger. Its region is the stretch plus the outline pixels
/// around it.
fn border_cut_regions(edges: &GrayImage, filled: &GrayImage, min_area: f64) -> Vec<Region> {
    use imageproc::region_labelling::{Connectivity, connected_components};
    let (w, h) = edges.dimensions();
    let mut free = GrayImage::new(w, h);
    for (x, y, p) in free.enumerate_pixels_mut() {
        if edges.get_pixel(x, y)[0] == 0 && filled.get_pixel(x, y)[0] == 0 {
            p[0] = 255;
        }
    }
    let labels = connected_components(&free, Connectivity::Four, Luma([0u8]));
    let count = labels.pixels().map(|p| p[0]).max().unwrap_or(0) as usize;
    // Per component, in one pass: its pixels and which sides (left, right, top, bottom) it
    // touches.
    let mut members: Vec<Vec<(u32, u32)>> = vec![Vec::new(); count + 1];
    let mut sides = vec![[false; 4]; count + 1];
    for (x, y, l) in labels.enumerate_pixels() {
        let l = l[0] as usize;
        if l == 0 {
            continue;
        }
        members[l].push((x, y));
        let s = &mut sides[l];
        s[0] |= x == 0;
        s[1] |= x == w - 1;
        s[2] |= y == 0;
        s[3] |= y == h - 1;
    }
    let mut out = Vec::new();
    for l in 1..=count {
        let n = members[l].len();
        let [left, right, top, bottom] = sides[l];
        let touched = sides[l].iter().filter(|&&t| t).count();
        let corner = touched == 2 && (left || right) && (top || bottom);
        let object = match touched {
            1 => n * 3 <= (w * h) as usize,
            2 if corner => n * 10 <= (w * h) as usize,
            _ => false,
        };
        if !object || (n as f64) < min_area {
            continue;
        }
        // The stretch and the outline pixels next to it.
        let mut mask = GrayImage::new(w, h);
        for &(x, y) in &members[l] {
            mask.put_pixel(x, y, Luma([255]));
            for (dx, dy) in [
                (-1i64, 0i64),
                (1, 0),
                (0, -1),
                (0, 1),
                (-1, -1),
                (1, 1),
                (-1, 1),
                (1, -1),
            ] {
                let (u, v) = (x as i64 + dx, y as i64 + dy);
                if u >= 0
                    && v >= 0
                    && u < w as i64
                    && v < h as i64
                    && edges.get_pixel(u as u32, v as u32)[0] > 0
                {
                    mask.put_pixel(u as u32, v as u32, Luma([255]));
                }
            }
        }
        out.extend(fill_outer_contours(&mask, min_area).1);
    }
    out
}

/// Non-maximum suppression of an edge probability map: a pixel survives only if it is not
/// below its two neighbours across the edge. The across direction comes from the Hessian of a
/// 3x3-smoothed map (the map's ridges run along the outlines): the eigenvector of its eigenvalue
/// of largest magnitude (strongly negative on a ridge's crest, positive on its flanks, near zero
/// along it), rounded to one of eight neighbours. Pixels below `min` are left out
/// (and cost nothing), so detection at one threshold only pays for its candidates.
pub fn thin_edges(p: &[f32], w: usize, h: usize, min: f32) -> Vec<f32> {
    let (wi, hi) = (w as isize, h as isize);
    let at = |x: isize, y: isize| -> f32 {
        p[y.clamp(0, hi - 1) as usize * w + x.clamp(0, wi - 1) as usize]
    };
    // The 1-2-1 smoothed map at one pixel.
    let smooth = |x: isize, y: isize| -> f32 {
        let row = |yy: isize| at(x - 1, yy) + 2.0 * at(x, yy) + at(x + 1, yy);
        (row(y - 1) + 2.0 * row(y) + row(y + 1)) / 16.0
    };
    let mut out = vec![0f32; w * h];
    for y in 0..hi {
        for x in 0..wi {
            let v = p[y as usize * w + x as usize];
            if v < min || v <= 0.0 {
                continue;
            }
            let mut s = [[0f32; 3]; 3];
            for (j, row) in s.iter_mut().enumerate() {
                for (i, cell) in row.iter_mut().enumerate() {
                    *cell = smooth(x + i as isize - 1, y + j as isize - 1);
                }
            }
            let dxx = s[1][2] - 2.0 * s[1][1] + s[1][0];
            let dyy = s[2][1] - 2.0 * s[1][1] + s[0][1];
            let dxy = (s[2][2] - s[0][2] - s[2][0] + s[0][0]) / 4.0;
            // Eigen-directions of the Hessian; across the ridge is the one whose eigenvalue has
            // the larger magnitude.
            let angle = 0.5 * (2.0 * dxy).atan2(dxx - dyy);
            let (c, sn) = (angle.cos(), angle.sin());
            let first = dxx * c * c + 2.0 * dxy * c * sn + dyy * sn * sn;
            let second = (dxx + dyy) - first;
            let across = if first.abs() >= second.abs() {
                angle
            } else {
                angle + std::f32::consts::FRAC_PI_2
            };
            let (ox, oy) = (across.cos().round() as isize, across.sin().round() as isize);
            let (ox, oy) = if ox == 0 && oy == 0 { (1, 0) } else { (ox, oy) };
            if v >= at(x + ox, y + oy) && v >= at(x - ox, y - oy) {
                out[y as usize * w + x as usize] = v;
            }
        }
    }
    out
}

/// 255 where `p >= t`, 0 elsewhere.
pub fn threshold_map(p: &[f32], w: usize, h: usize, t: f32) -> GrayImage {
    let mut img = GrayImage::new(w as u32, h as u32);
    for (i, v) in p.iter().enumerate() {
        if *v >= t {
            img.put_pixel((i % w) as u32, (i / w) as u32, Luma([255]));
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_outline_cut_by_the_border_is_closed_by_it() {
        // A U open at the bottom border: the object's sides and top, the floor around it.
        let mut edges = GrayImage::new(100, 80);
        for y in 40..80 {
            edges.put_pixel(30, y, Luma([255]));
            edges.put_pixel(60, y, Luma([255]));
        }
        for x in 30..=60 {
            edges.put_pixel(x, 40, Luma([255]));
        }
        // Either the traced curve closes along the border or the frame closes it: one region,
        // the U and what it holds.
        let (filled, regions) = fill_outer_contours(&edges, 30.0);
        let regions = with_border_cut_regions(regions, border_cut_regions(&edges, &filled, 30.0));
        assert_eq!(regions.len(), 1, "{regions:?}");
        let r = &regions[0];
        assert_eq!(r.bbox, [30, 40, 60, 79]);
        assert!((r.area - 30.0 * 39.0).abs() < 80.0, "{}", r.area);
    }

    #[test]
    fn an_outline_cut_by_a_corner_is_closed_by_it() {
        // An L in the top-right corner: the object's left side and bottom.
        let mut edges = GrayImage::new(100, 80);
        for y in 0..=20 {
            edges.put_pixel(75, y, Luma([255]));
        }
        for x in 75..100 {
            edges.put_pixel(x, 20, Luma([255]));
        }
        let (filled, regions) = fill_outer_contours(&edges, 30.0);
        let regions = with_border_cut_regions(regions, border_cut_regions(&edges, &filled, 30.0));
        assert_eq!(regions.len(), 1, "{regions:?}");
        assert_eq!(regions[0].bbox, [75, 0, 99, 20]);
    }

    #[test]
    fn thinning_keeps_the_ridge_of_a_blurred_line() {
        let (w, h) = (40usize, 30usize);
        let mut p = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let d = y as f32 - 15.0;
                p[y * w + x] = (-d * d / 4.0).exp();
            }
        }
        let thin = thin_edges(&p, w, h, 0.1);
        for x in 2..w - 2 {
            let kept: Vec<usize> = (0..h).filter(|&y| thin[y * w + x] > 0.0).collect();
            assert_eq!(kept, vec![15], "column {x}");
        }
    }
}
