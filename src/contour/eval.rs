//! The BSDS boundary benchmark (Martin, Fowlkes, Malik), implemented in full:
//!
//! - predictions are thinned (non-maximum suppression, then morphological thinning to one
//!   pixel) and cut at 99 thresholds (0.01 ... 0.99);
//! - at each threshold, predicted and true boundary pixels are matched **one to one** within
//!   `0.0075` of the image diagonal, by a maximum-cardinality bipartite matching
//!   (Hopcroft-Karp), so no true pixel is counted twice;
//! - precision = matched predictions / predictions, recall = matched truth / truth;
//! - ODS: the F of the counts summed over the dataset at the best single threshold; OIS: the F
//!   of the counts summed at each image's own best threshold; AP: the area under the
//!   precision-recall curve of the summed counts (trapezoids over recall, with precision made
//!   monotone as recall falls, the usual interpolation).
//!
//! The paper's mean squared error against the labels is also computed; on sparse labels it
//! mostly measures how little a map predicts (an all-zero map already scores the outline
//! fraction, about 0.02), which is why the boundary measures come first.

use std::collections::VecDeque;

use image::GrayImage;

/// Matching tolerance as a fraction of the image diagonal (BSDS's `maxDist`).
pub const MAX_DIST_FRACTION: f64 = 0.0075;
/// Number of thresholds (BSDS's `nthresh`).
pub const THRESHOLDS: usize = 99;

/// Counts of one image at one threshold.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Counts {
    pub matched: usize,
    pub predicted: usize,
    pub truth: usize,
}

impl Counts {
    pub fn add(&mut self, o: &Counts) {
        self.matched += o.matched;
        self.predicted += o.predicted;
        self.truth += o.truth;
    }

    /// Precision, recall and F (precision 1 when nothing is predicted, recall 1 when there is
    /// nothing to find, as BSDS takes them).
    pub fn prf(&self) -> (f64, f64, f64) {
        let p = if self.predicted == 0 {
            1.0
        } else {
            self.matched as f64 / self.predicted as f64
        };
        let r = if self.truth == 0 {
            1.0
        } else {
            self.matched as f64 / self.truth as f64
        };
        let f = if p + r > 0.0 {
            2.0 * p * r / (p + r)
        } else {
            0.0
        };
        (p, r, f)
    }
}

/// Pixel coordinates of the set pixels of a map.
pub fn pixels(map: &GrayImage) -> Vec<(i32, i32)> {
    map.enumerate_pixels()
        .filter(|(_, _, p)| p[0] > 0)
        .map(|(x, y, _)| (x as i32, y as i32))
        .collect()
}

/// The largest number of one-to-one pairs (prediction, truth) closer than `max_dist`.
pub fn match_count(
    pred: &[(i32, i32)],
    truth: &[(i32, i32)],
    width: u32,
    height: u32,
    max_dist: f64,
) -> usize {
    if pred.is_empty() || truth.is_empty() {
        return 0;
    }
    let (w, h) = (width as i32, height as i32);
    let mut truth_at = vec![u32::MAX; (w * h) as usize];
    for (k, &(x, y)) in truth.iter().enumerate() {
        truth_at[(y * w + x) as usize] = k as u32;
    }
    let r = max_dist.floor() as i32;
    let mut offsets: Vec<(i32, i32, i32)> = Vec::new();
    for dy in -r..=r {
        for dx in -r..=r {
            let d2 = dx * dx + dy * dy;
            if (d2 as f64) <= max_dist * max_dist {
                offsets.push((d2, dx, dy));
            }
        }
    }
    offsets.sort();
    // Adjacency: each prediction's truth neighbours, nearest first.
    let adj: Vec<Vec<u32>> = pred
        .iter()
        .map(|&(x, y)| {
            offsets
                .iter()
                .filter_map(|&(_, dx, dy)| {
                    let (u, v) = (x + dx, y + dy);
                    if u < 0 || v < 0 || u >= w || v >= h {
                        return None;
                    }
                    let t = truth_at[(v * w + u) as usize];
                    (t != u32::MAX).then_some(t)
                })
                .collect()
        })
        .collect();
    hopcroft_karp(&adj, truth.len())
}

/// Maximum-cardinality bipartite matching (Hopcroft-Karp): left vertices are `adj`'s rows.
fn hopcroft_karp(adj: &[Vec<u32>], right: usize) -> usize {
    const NIL: u32 = u32::MAX;
    let left = adj.len();
    let mut match_l = vec![NIL; left];
    let mut match_r = vec![NIL; right];
    let mut dist = vec![0u32; left];
    // Greedy start: nearest free neighbour.
    for u in 0..left {
        if let Some(&v) = adj[u].iter().find(|&&v| match_r[v as usize] == NIL) {
            match_l[u] = v;
            match_r[v as usize] = u as u32;
        }
    }
    let mut matched = match_l.iter().filter(|&&m| m != NIL).count();
    loop {
        // BFS from free left vertices.
        let mut queue = VecDeque::new();
        for u in 0..left {
            if match_l[u] == NIL {
                dist[u] = 0;
                queue.push_back(u as u32);
            } else {
                dist[u] = u32::MAX;
            }
        }
        let mut found = false;
        while let Some(u) = queue.pop_front() {
            for &v in &adj[u as usize] {
                let w = match_r[v as usize];
                if w == NIL {
                    found = true;
                } else if dist[w as usize] == u32::MAX {
                    dist[w as usize] = dist[u as usize] + 1;
                    queue.push_back(w);
                }
            }
        }
        if !found {
            break;
        }
        // DFS along layers (iterative, to bound the stack on long augmenting paths).
        let mut next = vec![0usize; left];
        for u0 in 0..left {
            if match_l[u0] != NIL {
                continue;
            }
            let mut stack: Vec<u32> = vec![u0 as u32];
            let mut path_found = false;
            while let Some(&u) = stack.last() {
                let uu = u as usize;
                if next[uu] >= adj[uu].len() {
                    dist[uu] = u32::MAX; // dead end
                    stack.pop();
                    continue;
                }
                let v = adj[uu][next[uu]];
                next[uu] += 1;
                let w = match_r[v as usize];
                if w == NIL {
                    // Augment along the stack.
                    path_found = true;
                    let mut v = v;
                    for &u in stack.iter().rev() {
                        let prev = match_l[u as usize];
                        match_l[u as usize] = v;
                        match_r[v as usize] = u;
                        v = prev;
                    }
                    break;
                } else if dist[w as usize] == dist[uu] + 1 {
                    stack.push(w);
                }
            }
            if path_found {
                matched += 1;
            }
        }
    }
    matched
}

/// Zhang-Suen thinning to one-pixel-wide curves (BSDS thins with `bwmorph(..., 'thin')`;
/// imageproc has no thinning).
pub fn thin_binary(map: &mut GrayImage) {
    let (w, h) = (map.width() as i32, map.height() as i32);
    let get = |m: &GrayImage, x: i32, y: i32| -> u8 {
        if x < 0 || y < 0 || x >= w || y >= h {
            0
        } else {
            (m.get_pixel(x as u32, y as u32)[0] > 0) as u8
        }
    };
    loop {
        let mut changed = false;
        for pass in 0..2 {
            let mut remove = Vec::new();
            for y in 0..h {
                for x in 0..w {
                    if get(map, x, y) == 0 {
                        continue;
                    }
                    let p = [
                        get(map, x, y - 1),
                        get(map, x + 1, y - 1),
                        get(map, x + 1, y),
                        get(map, x + 1, y + 1),
                        get(map, x, y + 1),
                        get(map, x - 1, y + 1),
                        get(map, x - 1, y),
                        get(map, x - 1, y - 1),
                    ];
                    let b: u8 = p.iter().sum();
                    let a = (0..8).filter(|&i| p[i] == 0 && p[(i + 1) % 8] == 1).count();
                    let (c1, c2) = if pass == 0 {
                        (p[0] * p[2] * p[4], p[2] * p[4] * p[6])
                    } else {
                        (p[0] * p[2] * p[6], p[0] * p[4] * p[6])
                    };
                    if (2..=6).contains(&b) && a == 1 && c1 == 0 && c2 == 0 {
                        remove.push((x as u32, y as u32));
                    }
                }
            }
            changed |= !remove.is_empty();
            for (x, y) in remove {
                map.put_pixel(x, y, image::Luma([0]));
            }
        }
        if !changed {
            break;
        }
    }
}

/// The benchmark's summary.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BoundaryScores {
    pub ods_f: f64,
    pub ods_threshold: f64,
    pub ois_f: f64,
    pub ap: f64,
    /// (threshold, precision, recall) of the summed counts.
    pub curve: Vec<(f64, f64, f64)>,
}

/// Scores from per-image counts at each threshold: `per_image[i][k]` is image `i` at
/// `thresholds[k]`.
pub fn summarise(per_image: &[Vec<Counts>], thresholds: &[f64]) -> BoundaryScores {
    let k_n = thresholds.len();
    let mut total = vec![Counts::default(); k_n];
    let mut ois = Counts::default();
    for img in per_image {
        for k in 0..k_n {
            total[k].add(&img[k]);
        }
        let best = (0..k_n)
            .max_by(|&a, &b| img[a].prf().2.total_cmp(&img[b].prf().2))
            .unwrap_or(0);
        ois.add(&img[best]);
    }
    let curve: Vec<(f64, f64, f64)> = (0..k_n)
        .map(|k| {
            let (p, r, _) = total[k].prf();
            (thresholds[k], p, r)
        })
        .collect();
    let (best_k, best_f) = (0..k_n)
        .map(|k| (k, total[k].prf().2))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap_or((0, 0.0));
    // AP: points by recall (ascending), precision made monotone from the right.
    let mut pts: Vec<(f64, f64)> = curve.iter().map(|&(_, p, r)| (r, p)).collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    for i in (0..pts.len().saturating_sub(1)).rev() {
        pts[i].1 = pts[i].1.max(pts[i + 1].1);
    }
    let mut ap = 0.0;
    for w in pts.windows(2) {
        ap += (w[1].0 - w[0].0) * (w[0].1 + w[1].1) / 2.0;
    }
    BoundaryScores {
        ods_f: best_f,
        ods_threshold: thresholds[best_k],
        ois_f: ois.prf().2,
        ap,
        curve,
    }
}

/// The 99 BSDS thresholds.
pub fn thresholds() -> Vec<f64> {
    (1..=THRESHOLDS)
        .map(|k| k as f64 / (THRESHOLDS + 1) as f64)
        .collect()
}

/// Counts of one image at each threshold, for a thinned probability map `nms` (row-major).
pub fn image_counts(nms: &[f32], truth: &GrayImage, thresholds: &[f64]) -> Vec<Counts> {
    let (w, h) = truth.dimensions();
    let truth_px = pixels(truth);
    let max_dist = MAX_DIST_FRACTION * ((w * w + h * h) as f64).sqrt();
    thresholds
        .iter()
        .map(|&t| {
            let mut map =
                crate::contour::detect::threshold_map(nms, w as usize, h as usize, t as f32);
            thin_binary(&mut map);
            let pred = pixels(&map);
            Counts {
                matched: match_count(&pred, &truth_px, w, h, max_dist),
                predicted: pred.len(),
                truth: truth_px.len(),
            }
        })
        .collect()
}

/// Counts of a binary edge map against the truth (one threshold).
pub fn binary_counts(edges: &GrayImage, truth: &GrayImage) -> Counts {
    let (w, h) = truth.dimensions();
    let max_dist = MAX_DIST_FRACTION * ((w * w + h * h) as f64).sqrt();
    let mut map = edges.clone();
    thin_binary(&mut map);
    let pred = pixels(&map);
    let truth_px = pixels(truth);
    Counts {
        matched: match_count(&pred, &truth_px, w, h, max_dist),
        predicted: pred.len(),
        truth: truth_px.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Luma;

    fn square(offset: i32) -> GrayImage {
        let mut m = GrayImage::new(100, 100);
        for i in 20..60 {
            for (x, y) in [(i, 20), (i, 59), (20, i), (59, i)] {
                m.put_pixel((x + offset) as u32, y as u32, Luma([255]));
            }
        }
        m
    }

    #[test]
    fn a_perfect_prediction_scores_one() {
        let t = square(0);
        let c = binary_counts(&t, &t);
        assert_eq!(c.matched, c.truth);
        assert_eq!(c.prf().2, 1.0);
    }

    #[test]
    fn a_shift_within_tolerance_still_matches_and_beyond_it_does_not() {
        // Tolerance: 0.0075 * 141.4 = 1.06 pixels.
        let t = square(0);
        let c = binary_counts(&square(1), &t);
        assert_eq!(c.prf().2, 1.0, "{c:?}");
        let c = binary_counts(&square(2), &t);
        // Only the horizontal sides (shifted along themselves) still match.
        let (p, r, _) = c.prf();
        assert!(p < 0.6 && r < 0.6, "{c:?}");
    }

    #[test]
    fn one_to_one_matching_does_not_count_a_true_pixel_twice() {
        // Two parallel predicted lines one pixel either side of one true line: only one of
        // them can be matched.
        let mut t = GrayImage::new(50, 50);
        let mut p = GrayImage::new(50, 50);
        for x in 5..45 {
            t.put_pixel(x, 25, Luma([255]));
            p.put_pixel(x, 24, Luma([255]));
            p.put_pixel(x, 26, Luma([255]));
        }
        // Do not thin here: the two lines are two curves.
        let w = 50u32;
        let max_dist = MAX_DIST_FRACTION * ((2 * w * w) as f64).sqrt() + 0.5;
        let m = match_count(&pixels(&p), &pixels(&t), w, w, max_dist);
        assert_eq!(m, 40, "each true pixel matched once");
        assert_eq!(pixels(&p).len(), 80);
    }

    #[test]
    fn hopcroft_karp_finds_the_maximum_not_the_greedy_matching() {
        // Greedy nearest-first would match left 0 to right 0 and strand left 1.
        let adj = vec![vec![0, 1], vec![0]];
        assert_eq!(hopcroft_karp(&adj, 2), 2);
    }

    #[test]
    fn thinning_leaves_one_pixel_wide_lines() {
        let mut m = GrayImage::new(30, 30);
        for y in 10..13 {
            for x in 3..27 {
                m.put_pixel(x, y, Luma([255]));
            }
        }
        thin_binary(&mut m);
        for x in 6..24 {
            let column = (0..30).filter(|&y| m.get_pixel(x, y)[0] > 0).count();
            assert_eq!(column, 1, "column {x}");
        }
    }

    #[test]
    fn ods_ois_and_ap_from_counts() {
        let t = thresholds();
        assert_eq!(t.len(), 99);
        // Two images; image 0 is perfect at every threshold, image 1 finds half at all.
        let perfect = vec![
            Counts {
                matched: 10,
                predicted: 10,
                truth: 10
            };
            99
        ];
        let half = vec![
            Counts {
                matched: 5,
                predicted: 10,
                truth: 10
            };
            99
        ];
        let s = summarise(&[perfect, half], &t);
        assert!((s.ods_f - 0.75).abs() < 1e-12);
        assert!((s.ois_f - 0.75).abs() < 1e-12);
        // A single point on the curve: no area.
        assert_eq!(s.ap, 0.0);
    }
}

/// What `lidarcam contour eval` reports.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalReport {
    pub images: usize,
    pub ods_f: f64,
    pub ods_threshold: f64,
    pub ois_f: f64,
    pub ap: f64,
    /// Mean squared error of the probability map against the 0/1 label (the paper's figure).
    pub mse: f64,
    /// The same benchmark on Canny edges (imageproc), at the best hysteresis threshold.
    pub canny_ods_f: f64,
    pub canny_threshold: f64,
    /// Pre-processing, inference and post-processing (thinning and tracing), one thread.
    pub ms_per_image: f64,
    pub curve: Vec<(f64, f64, f64)>,
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(
        "{0}: no images (expected DIR/images/*.png or *.jpg and DIR/labels/<same name>.png, as `sim contours` writes)"
    )]
    Empty(std::path::PathBuf),
    #[error(transparent)]
    ImageFile(#[from] crate::image_decode::ImageFileError),
    #[error("{path}: {message}")]
    Image {
        path: std::path::PathBuf,
        message: String,
    },
    #[error(transparent)]
    Model(#[from] crate::contour::ContourError),
}

/// Canny high thresholds swept for the baseline (low = 0.4 high).
fn canny_thresholds() -> Vec<f64> {
    (1..=40).map(|k| k as f64 * 7.5).collect()
}

/// Runs the detector and the Canny baseline over `DIR/images` against `DIR/labels`.
pub fn evaluate_dataset(
    detector: &crate::contour::ContourDetector,
    dir: &std::path::Path,
    limit: Option<usize>,
) -> Result<EvalReport, EvalError> {
    use rayon::prelude::*;
    let mut names: Vec<std::path::PathBuf> = std::fs::read_dir(dir.join("images"))
        .map_err(|e| EvalError::Image {
            path: dir.join("images"),
            message: e.to_string(),
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|x| x.to_str())
                .is_some_and(|x| matches!(x.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .collect();
    names.sort();
    if let Some(n) = limit {
        names.truncate(n);
    }
    if names.is_empty() {
        return Err(EvalError::Empty(dir.to_path_buf()));
    }
    let read =
        |p: &std::path::Path| crate::image_decode::read_image_file(p).map_err(EvalError::ImageFile);
    let ts = thresholds();
    let cts = canny_thresholds();
    let mut per_image = Vec::new();
    let mut canny_per_image = Vec::new();
    let (mut sq, mut px, mut ms) = (0.0, 0usize, 0.0);
    for name in &names {
        let img = read(name)?.to_rgb8();
        // Labels are PNG (lossless) whatever the photo's format: labels/<stem>.png.
        let label_path = dir
            .join("labels")
            .join(name.with_extension("png").file_name().expect("a file name"));
        let truth = read(&label_path)?.to_luma8();
        // Timed on this thread: what one frame costs the map builder.
        let t = std::time::Instant::now();
        let detection = detector.detect(&img)?;
        ms += t.elapsed().as_secs_f64() * 1e3;
        let truth_small = if truth.dimensions()
            == (
                super::detect::MODEL_SIZE as u32,
                super::detect::MODEL_SIZE as u32,
            ) {
            truth.clone()
        } else {
            return Err(EvalError::Image {
                path: label_path,
                message: format!("labels must be {0}x{0}", super::detect::MODEL_SIZE),
            });
        };
        for (p, l) in detection.probability.iter().zip(truth_small.pixels()) {
            let y = if l[0] > 127 { 1.0 } else { 0.0 };
            sq += ((*p as f64) - y).powi(2);
            px += 1;
        }
        let nms = super::detect::thin_edges(
            &detection.probability,
            super::detect::MODEL_SIZE,
            super::detect::MODEL_SIZE,
            0.01,
        );
        per_image.push((nms, truth_small.clone()));
        let gray = image::imageops::grayscale(&img);
        canny_per_image.push((gray, truth_small));
    }
    // Matching at 99 thresholds is the expensive part: images in parallel.
    let counts: Vec<Vec<Counts>> = per_image
        .par_iter()
        .map(|(nms, t)| image_counts(nms, t, &ts))
        .collect();
    let scores = summarise(&counts, &ts);
    let canny_counts: Vec<Vec<Counts>> = canny_per_image
        .par_iter()
        .map(|(g, t)| {
            cts.iter()
                .map(|&hi| {
                    binary_counts(&imageproc::edges::canny(g, (0.4 * hi) as f32, hi as f32), t)
                })
                .collect()
        })
        .collect();
    let canny = summarise(&canny_counts, &cts);
    Ok(EvalReport {
        images: names.len(),
        ods_f: scores.ods_f,
        ods_threshold: scores.ods_threshold,
        ois_f: scores.ois_f,
        ap: scores.ap,
        mse: sq / px.max(1) as f64,
        canny_ods_f: canny.ods_f,
        canny_threshold: canny.ods_threshold,
        ms_per_image: ms / names.len() as f64,
        curve: scores.curve,
    })
}
