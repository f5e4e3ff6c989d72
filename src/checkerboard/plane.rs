//! A plain row-major `f32` image and the few whole-image operations the detector needs.
//!
//! The detector works on its own flat buffer rather than on `ImageBuffer` so that the inner
//! loops (ChESS ring sums, bilinear samples) index a slice directly; `image`'s per-pixel
//! accessors bounds-check every read.

use image::{ImageBuffer, Luma};

/// A single-channel `f32` image, row-major, pixel centres at integer coordinates.
#[derive(Debug, Clone)]
pub(crate) struct Plane {
    pub w: usize,
    pub h: usize,
    pub data: Vec<f32>,
}

impl Plane {
    pub fn new(w: usize, h: usize) -> Self {
        Plane {
            w,
            h,
            data: vec![0.0; w * h],
        }
    }

    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.w + x]
    }

    /// Bilinear sample; coordinates outside the image are clamped to the border pixels.
    #[inline]
    pub fn bilinear(&self, x: f64, y: f64) -> f32 {
        let xm = (self.w - 1) as f64;
        let ym = (self.h - 1) as f64;
        let x = if x.is_finite() { x.clamp(0.0, xm) } else { 0.0 };
        let y = if y.is_finite() { y.clamp(0.0, ym) } else { 0.0 };
        let x0 = (x.floor() as usize).min(self.w.saturating_sub(2));
        let y0 = (y.floor() as usize).min(self.h.saturating_sub(2));
        let x1 = (x0 + 1).min(self.w - 1);
        let y1 = (y0 + 1).min(self.h - 1);
        let fx = (x - x0 as f64) as f32;
        let fy = (y - y0 as f64) as f32;
        let a = self.at(x0, y0) + (self.at(x1, y0) - self.at(x0, y0)) * fx;
        let b = self.at(x0, y1) + (self.at(x1, y1) - self.at(x0, y1)) * fx;
        a + (b - a) * fy
    }

    /// Whether (x, y) lies at least `margin` pixels inside the image.
    #[inline]
    pub fn inside(&self, x: f64, y: f64, margin: f64) -> bool {
        x >= margin
            && y >= margin
            && x <= self.w as f64 - 1.0 - margin
            && y <= self.h as f64 - 1.0 - margin
    }

    /// Gaussian blur with imageproc's separable filter (kernel truncated at 2 sigma).
    pub fn blurred(&self, sigma: f32) -> Plane {
        if sigma <= 0.0 || self.w == 0 || self.h == 0 {
            return self.clone();
        }
        let img: ImageBuffer<Luma<f32>, Vec<f32>> =
            ImageBuffer::from_raw(self.w as u32, self.h as u32, self.data.clone())
                .expect("buffer length matches its dimensions");
        let out = imageproc::filter::gaussian_blur_f32(&img, sigma);
        Plane {
            w: self.w,
            h: self.h,
            data: out.into_raw(),
        }
    }

    /// Mean of `factor` x `factor` blocks. Hand-written rather than `image::imageops::resize`:
    /// a box mean has an exact, documented pixel-centre mapping (`x_full = factor * x + (factor
    /// - 1) / 2`) that sub-pixel results depend on, and it is one cheap pass.
    pub fn downsampled(&self, factor: usize) -> Plane {
        if factor <= 1 {
            return self.clone();
        }
        let w = self.w / factor;
        let h = self.h / factor;
        let mut out = Plane::new(w, h);
        let norm = 1.0 / (factor * factor) as f32;
        for y in 0..h {
            let row = &mut out.data[y * w..(y + 1) * w];
            for dy in 0..factor {
                let src = &self.data[(y * factor + dy) * self.w..];
                for (x, o) in row.iter_mut().enumerate() {
                    let s = &src[x * factor..x * factor + factor];
                    *o += s.iter().sum::<f32>();
                }
            }
            row.iter_mut().for_each(|v| *v *= norm);
        }
        out
    }
}

/// Copies the image, replaces non-finite pixels by the mean of the finite ones and maps the
/// 1st..99th percentile range to 0..1, so thresholds do not depend on the input's scale
/// (0..1 floats, 0..255 floats, raw reflectivity). Returns `None` when fewer than half the
/// pixels are finite or the image has no contrast.
pub(crate) fn normalised(img: &ImageBuffer<Luma<f32>, Vec<f32>>) -> Option<Plane> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let raw = img.as_raw();
    if w == 0 || h == 0 || raw.len() < w * h {
        return None;
    }
    let mut finite = 0usize;
    let mut sum = 0.0f64;
    let mut lo = f32::INFINITY;
    let mut hi = f32::NEG_INFINITY;
    for &v in &raw[..w * h] {
        if v.is_finite() {
            finite += 1;
            sum += v as f64;
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    if finite * 2 < w * h || hi - lo <= 0.0 || !(hi - lo).is_finite() {
        return None;
    }
    let mean = (sum / finite as f64) as f32;
    // Percentiles from a 1024-bin histogram: exact enough for a contrast stretch, one pass.
    const BINS: usize = 1024;
    let mut hist = vec![0usize; BINS];
    let scale = (BINS - 1) as f64 / (hi as f64 - lo as f64);
    for &v in &raw[..w * h] {
        if v.is_finite() {
            hist[((v as f64 - lo as f64) * scale) as usize] += 1;
        }
    }
    let pct = |q: f64| {
        let target = (q * finite as f64) as usize;
        let mut acc = 0;
        for (i, &c) in hist.iter().enumerate() {
            acc += c;
            if acc > target {
                return lo as f64 + i as f64 / scale;
            }
        }
        hi as f64
    };
    let p_lo = pct(0.01);
    let mut p_hi = pct(0.99) + 1.0 / scale;
    if p_hi - p_lo < 1e-6 * (hi as f64 - lo as f64).max(1e-30) {
        p_hi = hi as f64;
    }
    let span = p_hi - p_lo;
    if span.is_nan() || span <= 0.0 {
        return None;
    }
    let gain = (1.0 / span) as f32;
    let offset = p_lo as f32;
    let data = raw[..w * h]
        .iter()
        .map(|&v| {
            let v = if v.is_finite() { v } else { mean };
            // Clamp the far tails so a few saturated pixels cannot dominate any sum.
            ((v - offset) * gain).clamp(-0.5, 1.5)
        })
        .collect();
    Some(Plane { w, h, data })
}
