//! The paper's label pipeline, for labelling users' own photos to retrain the detector:
//! colour threshold, Canny edges, morphology, contour tracing and fill, built on imageproc.
//!
//! 1. **Colour threshold**: a pixel belongs to an object when its HSV saturation reaches
//!    `min_saturation` (objects are coloured, floors and walls are not), or, when a background
//!    colour is given, when it is farther than `background_distance` from it.
//! 2. **Canny** on the grey image; edges next to object pixels join the mask, bridging the
//!    outlines where the threshold frays (shadows, highlights).
//! 3. **Morphology**: a closing (dilation by `close_radius`, then erosion by as much). The paper
//!    dilates only; closing fills the same gaps without moving the outline outwards.
//! 4. **Contours**: outer borders traced (`imageproc::contours`), those enclosing at least
//!    `min_area` pixels filled as objects. Canny marks a step on both of its sides, so the
//!    filled region's rim keeps only pixels the colour threshold (closed) also took: the
//!    outline stays on the object side. The label is the outline of the filled regions, one
//!    pixel wide, 255 on 0 as in the paper.

use image::{GrayImage, Luma, RgbImage};
use imageproc::contours::{BorderType, find_contours};
use imageproc::distance_transform::Norm;
use imageproc::drawing::draw_polygon_mut;
use imageproc::edges::canny;
use imageproc::morphology::{close_mut, dilate, erode};
use imageproc::point::Point;

/// Settings of the pipeline; the defaults suit the simulator's rooms.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelOptions {
    pub min_saturation: f32,
    /// Below this HSV value (0-1) a pixel is too dark to judge its colour.
    pub min_value: f32,
    pub background: Option<[u8; 3]>,
    pub background_distance: f32,
    pub canny_low: f32,
    pub canny_high: f32,
    pub close_radius: u8,
    pub min_area: f64,
}

impl Default for LabelOptions {
    fn default() -> Self {
        LabelOptions {
            min_saturation: 0.4,
            min_value: 0.12,
            background: None,
            background_distance: 60.0,
            canny_low: 20.0,
            canny_high: 50.0,
            close_radius: 2,
            min_area: 60.0,
        }
    }
}

impl LabelOptions {
    /// Why these settings cannot run, if they cannot: imageproc's Canny asserts that the high
    /// threshold is not below the low one (a panic, not an error), so it is refused here.
    pub fn problem(&self) -> Option<String> {
        let finite = [
            self.min_saturation,
            self.min_value,
            self.background_distance,
            self.canny_low,
            self.canny_high,
        ]
        .iter()
        .all(|v| v.is_finite())
            && self.min_area.is_finite();
        if !finite {
            return Some(format!("every setting must be a finite number: {self:?}"));
        }
        if self.canny_high < self.canny_low {
            return Some(format!(
                "--canny-high {} is below --canny-low {}: the high threshold must be at least the low one",
                self.canny_high, self.canny_low
            ));
        }
        None
    }
}

/// One labelled object: its traced outline and size.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Region {
    /// Outline points (pixel coordinates), in tracing order.
    pub polygon: Vec<[i32; 2]>,
    /// Pixels enclosed (shoelace area of the outline).
    pub area: f64,
    /// `[x_min, y_min, x_max, y_max]`, inclusive.
    pub bbox: [i32; 4],
    /// Whether the outline encloses its area (false: an open curve, `area` its pixels / 2).
    pub closed: bool,
}

/// The pipeline's products.
pub struct LabelResult {
    /// Object outlines, 255 on 0.
    pub label: GrayImage,
    /// The filled objects, 255 on 0.
    pub filled: GrayImage,
    pub regions: Vec<Region>,
}

fn saturation_value(p: [u8; 3]) -> (f32, f32) {
    let max = p.iter().copied().max().unwrap_or(0) as f32 / 255.0;
    let min = p.iter().copied().min().unwrap_or(0) as f32 / 255.0;
    let s = if max > 0.0 { (max - min) / max } else { 0.0 };
    (s, max)
}

fn shoelace(points: &[Point<i32>]) -> f64 {
    let n = points.len();
    let mut twice = 0i64;
    for i in 0..n {
        let (a, b) = (points[i], points[(i + 1) % n]);
        twice += a.x as i64 * b.y as i64 - b.x as i64 * a.y as i64;
    }
    (twice as f64 / 2.0).abs()
}

/// The outline of a binary region: region pixels with a 4-neighbour outside it (the image
/// border does not count as outside: an object cut by the border has no outline there).
pub fn outline_of(region: &GrayImage) -> GrayImage {
    let (w, h) = region.dimensions();
    let mut out = GrayImage::new(w, h);
    let inside = |x: i64, y: i64| {
        x < 0
            || y < 0
            || x >= w as i64
            || y >= h as i64
            || region.get_pixel(x as u32, y as u32)[0] > 0
    };
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            if region.get_pixel(x as u32, y as u32)[0] == 0 {
                continue;
            }
            if !(inside(x - 1, y) && inside(x + 1, y) && inside(x, y - 1) && inside(x, y + 1)) {
                out.put_pixel(x as u32, y as u32, Luma([255]));
            }
        }
    }
    out
}

/// Fills every outer contour of `mask` enclosing at least `min_area` pixels (holes included)
/// and describes each as a [`Region`].
pub(crate) fn fill_outer_contours(mask: &GrayImage, min_area: f64) -> (GrayImage, Vec<Region>) {
    let (w, h) = mask.dimensions();
    // imageproc takes a region touching the image's first row or column for a hole: trace on
    // a copy with a one-pixel empty frame, then shift back.
    let mut framed = GrayImage::new(w + 2, h + 2);
    image::imageops::replace(&mut framed, mask, 1, 1);
    let mut filled = GrayImage::new(w, h);
    let mut regions = Vec::new();
    for mut c in find_contours::<i32>(&framed) {
        for p in &mut c.points {
            p.x -= 1;
            p.y -= 1;
        }
        if c.border_type != BorderType::Outer {
            continue;
        }
        // An open curve traces out and back and encloses nothing; it still counts (as its
        // pixels) so that an outline with a gap is reported, not lost.
        let enclosed = shoelace(&c.points);
        let closed = enclosed >= c.points.len() as f64 / 2.0;
        let area = enclosed.max(c.points.len() as f64 / 2.0);
        if area < min_area {
            continue;
        }
        let mut pts = c.points.clone();
        // draw_polygon_mut refuses a polygon whose first and last points coincide.
        while pts.len() > 1 && pts.first() == pts.last() {
            pts.pop();
        }
        if pts.len() >= 3 {
            draw_polygon_mut(&mut filled, &pts, Luma([255]));
        }
        // The traced outline is part of the region (the fill covers the interior).
        for p in &c.points {
            filled.put_pixel(p.x as u32, p.y as u32, Luma([255]));
        }
        let xs = c.points.iter().map(|p| p.x);
        let ys = c.points.iter().map(|p| p.y);
        regions.push(Region {
            polygon: c.points.iter().map(|p| [p.x, p.y]).collect(),
            area,
            bbox: [
                xs.clone().min().unwrap_or(0),
                ys.clone().min().unwrap_or(0),
                xs.max().unwrap_or(0),
                ys.max().unwrap_or(0),
            ],
            closed,
        });
    }
    (filled, regions)
}

/// Runs the pipeline on one image.
pub fn paper_label(img: &RgbImage, opts: &LabelOptions) -> LabelResult {
    let (w, h) = img.dimensions();
    // 1. Colour threshold.
    let mut mask = GrayImage::new(w, h);
    for (x, y, p) in img.enumerate_pixels() {
        let (s, v) = saturation_value(p.0);
        let coloured = s >= opts.min_saturation && v >= opts.min_value;
        let off_background = opts.background.is_some_and(|b| {
            let d: f32 = (0..3).map(|k| (p.0[k] as f32 - b[k] as f32).powi(2)).sum();
            d.sqrt() > opts.background_distance
        });
        if coloured || off_background {
            mask.put_pixel(x, y, Luma([255]));
        }
    }
    let mut colour = mask.clone();
    if opts.close_radius > 0 {
        close_mut(&mut colour, Norm::LInf, opts.close_radius);
    }
    // 2. Canny edges that touch the object mask.
    let gray = image::imageops::grayscale(img);
    let edges = canny(&gray, opts.canny_low, opts.canny_high);
    let near_objects = dilate(&mask, Norm::LInf, 1);
    for (x, y, e) in edges.enumerate_pixels() {
        if e[0] > 0 && near_objects.get_pixel(x, y)[0] > 0 {
            mask.put_pixel(x, y, Luma([255]));
        }
    }
    // 3. Morphology.
    if opts.close_radius > 0 {
        close_mut(&mut mask, Norm::LInf, opts.close_radius);
    }
    // 4. Contours, filled; the rim keeps only what the colour threshold took (module notes).
    let mut filled = fill_outer_contours(&mask, opts.min_area).0;
    let interior = erode(&filled, Norm::L1, 1);
    for (x, y, p) in filled.enumerate_pixels_mut() {
        if p[0] > 0 && colour.get_pixel(x, y)[0] == 0 && interior.get_pixel(x, y)[0] == 0 {
            p[0] = 0;
        }
    }
    let (filled, regions) = fill_outer_contours(&filled, opts.min_area);
    LabelResult {
        label: outline_of(&filled),
        filled,
        regions,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_coloured_square_on_grey_is_outlined_exactly() {
        let mut img = RgbImage::from_pixel(64, 48, image::Rgb([120, 118, 115]));
        for y in 10..30 {
            for x in 20..45 {
                img.put_pixel(x, y, image::Rgb([200, 40, 30]));
            }
        }
        let r = paper_label(&img, &LabelOptions::default());
        assert_eq!(r.regions.len(), 1);
        assert_eq!(r.regions[0].bbox, [20, 10, 44, 29]);
        // The outline: the square's border pixels, nothing else.
        for (x, y, p) in r.label.enumerate_pixels() {
            let border = (20..45).contains(&x)
                && (10..30).contains(&y)
                && (x == 20 || x == 44 || y == 10 || y == 29);
            assert_eq!(p[0] > 0, border, "({x}, {y})");
        }
    }

    #[test]
    fn the_image_border_is_not_an_outline() {
        let mut img = RgbImage::from_pixel(40, 40, image::Rgb([100, 100, 100]));
        for y in 0..20 {
            for x in 0..20 {
                img.put_pixel(x, y, image::Rgb([30, 200, 60]));
            }
        }
        let r = paper_label(&img, &LabelOptions::default());
        assert!(r.label.get_pixel(0, 5)[0] == 0 && r.label.get_pixel(5, 0)[0] == 0);
        assert!(r.label.get_pixel(19, 5)[0] == 255 && r.label.get_pixel(5, 19)[0] == 255);
    }
}
