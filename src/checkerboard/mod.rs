//! Checkerboard inner-corner detection for single-shot LiDAR-to-camera calibration.
//!
//! The same detector runs on camera images (1920x1200, lens distortion, squares ~15-40 px)
//! and on LiDAR intensity images (a spherical projection of a dense point cloud, 600x600,
//! squares ~8-14 px, grainy and blurred). It follows the pipeline of section III.C of the
//! single-shot paper (`shared/papers/single-shot-checkerboard-3d-lidar-camera.md`: Gaussian
//! smoothing, derivative-based corner response, direction criteria, grid growing, choice of the
//! grid that fits the board), with these changes:
//!
//! 1. Candidates come from a multi-radius ChESS response on a 2x-downsampled image (camera)
//!    or the full image (LiDAR), and each peak must pass a ring test: four alternating
//!    sectors, two straight edges through the centre, light sectors alike and dark ones alike.
//! 2. Grids grow from seeds by predicting each neighbour from a local affine fit of the grid
//!    around it (so perspective and lens distortion are followed); a candidate must lie within
//!    0.3 of a square of the prediction, have its edges along the local lattice and the colour
//!    phase the grid demands. Missing corners are probed for weaker peaks that still pass the
//!    full ring test.
//! 3. Every grid is checked by sampling its square centres (they must alternate dark/light)
//!    and by a leave-one-out lattice residual for every corner.
//! 4. The board's outer edge is looked for beyond each side of the grid; seen edges pin down
//!    where a partial grid sits on the board and expose boards of the wrong size.
//! 5. Corners are refined at full resolution by iterated gradient orthogonality
//!    (`cornerSubPix`-style) over a window scaled to the local square size, cut short on the
//!    sides without grid neighbours where the squares there end early: printed boards often
//!    have outer squares narrower than the rest, ending in a margin or a dark frame.
//!
//! The promise is **no false corners**: every reported corner is a verified X-junction in a
//! verified grid, and a grid that does not fit the board is an error, never a mis-indexed
//! board. Missing a corner is preferred to inventing one.
//!
//! Not for: boards with markers (ChArUco), several boards in one image (the best-fitting grid
//! wins), squares below ~6 px at the working resolution, or fisheye images where grid lines
//! bend by more than ~0.1 square between neighbouring corners.
//!
//! # Conventions
//!
//! - Pixels as in `crate::geometry`: (u, v) = (x right, y down), the centre of the top-left
//!   pixel is (0, 0). Input intensities may have any scale; non-finite pixels are ignored.
//! - Board corner (i, j) sits at board-plane point (i * square, j * square); i runs along the
//!   long axis (`inner_cols` corners), j along the short one (`inner_rows`).
//! - The square whose lowest-index corner is (i, j) (i, j from -1) is dark when i + j is even:
//!   the outer square at the board origin (-1, -1) is dark.
//! - Handedness: with (du_i, dv_i) and (du_j, dv_j) the image directions of +i and +j,
//!   du_i * dv_j - dv_i * du_j > 0 (the board is seen from its front).
//! - [`Detection`] corners carry local indices that already obey parity and handedness;
//!   [`Detection::placements`] maps them onto the board.
//!
//! # Entry points
//!
//! [`detect_checkerboard`] with [`DetectOptions::camera`] or [`DetectOptions::lidar_intensity`];
//! [`gray_f32`] to convert a decoded image.

mod corners;
mod grid;
mod plane;
mod refine;

#[cfg(test)]
mod test_support;
#[cfg(test)]
mod tests;

use std::collections::HashMap;

use image::{DynamicImage, ImageBuffer, Luma};
use nalgebra::{Point2, Vector2};

use corners::{Buckets, XCorner, XTestLimits, chess_response, local_maxima, x_test};
use grid::{
    Grid, GrowContext, GrowParams, check_squares, edges_seen, extent, normalise, predict,
    remove_outliers, try_merge,
};
use plane::{Plane, normalised};
use refine::{RefineParams, fit_corner_model, refine_corner, square_reach};

/// The physical board: inner-corner counts and square size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardSpec {
    /// Inner corners along the long axis (i); 9 for a 10x7-square board.
    pub inner_cols: usize,
    /// Inner corners along the short axis (j); 6 for a 10x7-square board.
    pub inner_rows: usize,
    /// Square side in metres.
    pub square_m: f64,
}

impl BoardSpec {
    /// The board of the single-shot paper: 10x7 squares of 50 mm (9x6 inner corners).
    pub fn paper() -> Self {
        BoardSpec {
            inner_cols: 9,
            inner_rows: 6,
            square_m: 0.05,
        }
    }
}

/// What kind of image the detector sees; selects the defaults of [`DetectOptions`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageKind {
    /// A camera image: sharp, low noise, large; detection runs on a 2x-downsampled copy.
    Camera,
    /// A LiDAR intensity image: small, grainy, blurred, low contrast; full resolution.
    LidarIntensity,
}

/// Detector settings. Pixel quantities are at the working resolution (after downsampling)
/// unless the name says full resolution. Use [`DetectOptions::camera`] or
/// [`DetectOptions::lidar_intensity`] and change single fields.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectOptions {
    pub kind: ImageKind,
    /// Downsampling factors tried in order until a board is found. Default: camera `[2]`
    /// (squares of 12..120 full-resolution px; add `1` for smaller squares, which costs a
    /// full-resolution pass, ~110 ms at 1920x1200, whenever the 2x pass finds no board),
    /// LiDAR `[1]`.
    pub downsample: Vec<usize>,
    /// Gaussian sigma before the corner response. Default: camera 1.0, LiDAR 1.3.
    pub smooth_sigma_px: f64,
    /// ChESS ring radii; the response is the maximum over them. Default: camera `[3, 5]`,
    /// LiDAR `[3, 4]`.
    pub ring_radii_px: Vec<f64>,
    /// Ring radius of the X-junction test on candidates. Default 3.
    pub x_ring_px: f64,
    /// ChESS response threshold for candidates, in units of the normalised image (the 1st to
    /// 99th percentile range maps to 0..1; an ideal corner of contrast c gives about 6c).
    /// Default: camera 0.4, LiDAR 0.3.
    pub response_threshold: f32,
    /// Smallest light-minus-dark contrast of a corner's sectors (normalised). Default 0.08.
    pub min_contrast: f64,
    /// Smallest contrast-to-noise ratio on a candidate's ring. Default: camera 5, LiDAR 3.
    pub min_cnr: f64,
    /// At most this many response peaks are tested (strongest first). Default 4000.
    pub max_candidates: usize,
    /// Square size range (pixels, working resolution) the grid may have. Default 3.5..60.
    pub min_square_px: f64,
    pub max_square_px: f64,
    /// Fewest corners a detection may have. Default 6.
    pub min_corners: usize,
    /// Gaussian sigma (full-resolution px) of the patch used for sub-pixel refinement.
    /// Default: camera 0.7, LiDAR 1.2.
    pub refine_sigma_px: f64,
    /// Refinement window radius as a fraction of the local square size. Default: camera 0.6,
    /// LiDAR 0.95.
    pub refine_window_frac: f64,
    /// Half-width of the bands around the two edge lines that feed the refinement, as a
    /// fraction of the local square size. Default 0.25.
    pub refine_band_frac: f64,
    /// Whether the board has a light margin at least 0.4 squares wide around the squares.
    /// Then a board edge counts as seen only where the band beyond the outer squares is as
    /// light as the light squares, so an occluder ending on a corner line is not mistaken for
    /// the edge. Set false for a board printed to its edge. Default true.
    pub light_margin: bool,
    /// Refinement method. Default: camera gradient orthogonality, LiDAR model fit.
    pub refine: RefineMethod,
    /// Half-size of the model-fit window in lattice units (squares). Default 0.9.
    pub model_extent: f64,
    /// Largest RMS residual of the X-junction model fit around a refined corner, relative to
    /// half the contrast; corners above it are dropped (something else is in the window).
    /// Default: camera 0.2, LiDAR 0.6 (grain alone gives ~0.3 there).
    pub max_model_residual: f64,
    /// Camera path: largest distance (full-resolution px) between the gradient estimate and
    /// the model-fit estimate of a corner. Default 0.5: on clean renders the two agree within
    /// 0.08 px, but on real JPEG photos (OpenCV's `left*.jpg`, squares 23-50 px, residual at
    /// most 0.13) clean corners disagree by up to 0.47 px, and 0.2 threw a fifth of them away;
    /// a foreign edge in the window shows in the residual check first.
    pub max_refine_disagreement_px: f64,
    /// When the board is not found whole, search again in the glare pass and keep its result
    /// if it has more corners: brightness ramps (a specular highlight's flank) are taken out
    /// of the corner response, the ring test and the corner model, and squares are judged
    /// against their neighbours, those washed out to white left out. A second pass rather
    /// than the default so that every board found whole, and every LiDAR intensity image, is
    /// detected exactly as without it. Default: camera true, LiDAR false.
    pub glare_pass: bool,
}

impl Default for DetectOptions {
    fn default() -> Self {
        Self::camera()
    }
}

impl DetectOptions {
    pub fn camera() -> Self {
        DetectOptions {
            kind: ImageKind::Camera,
            downsample: vec![2],
            smooth_sigma_px: 1.0,
            ring_radii_px: vec![3.0, 5.0],
            x_ring_px: 3.0,
            response_threshold: 0.4,
            min_contrast: 0.08,
            min_cnr: 5.0,
            max_candidates: 4000,
            min_square_px: 3.5,
            max_square_px: 60.0,
            min_corners: 6,
            refine_sigma_px: 0.7,
            refine_window_frac: 0.6,
            refine_band_frac: 0.25,
            light_margin: true,
            refine: RefineMethod::GradientOrthogonality,
            model_extent: 0.9,
            max_model_residual: 0.2,
            max_refine_disagreement_px: 0.5,
            glare_pass: true,
        }
    }

    pub fn lidar_intensity() -> Self {
        DetectOptions {
            kind: ImageKind::LidarIntensity,
            downsample: vec![1],
            smooth_sigma_px: 1.3,
            ring_radii_px: vec![3.0, 4.0],
            x_ring_px: 3.0,
            response_threshold: 0.3,
            min_cnr: 3.0,
            refine_sigma_px: 1.2,
            refine_window_frac: 0.95,
            refine: RefineMethod::ModelFit,
            max_model_residual: 0.6,
            glare_pass: false,
            ..Self::camera()
        }
    }

    /// Defaults for `kind`.
    pub fn for_kind(kind: ImageKind) -> Self {
        match kind {
            ImageKind::Camera => Self::camera(),
            ImageKind::LidarIntensity => Self::lidar_intensity(),
        }
    }
}

/// How corners are refined at full resolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RefineMethod {
    /// Iterated gradient orthogonality (`cornerSubPix`-style) in bands along the two edges:
    /// fast and ~0.02 px on sharp camera images.
    GradientOrthogonality,
    /// Least-squares fit of a blurred X-junction model to every pixel of the four squares
    /// around the corner: slower, but the better estimator on grainy, blurred images.
    ModelFit,
}

/// One inner corner of the chosen grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectedCorner {
    /// Local grid index (see [`Detection`]).
    pub grid: (i32, i32),
    /// Sub-pixel position, full-resolution pixels.
    pub pixel: Point2<f64>,
    /// Contrast-to-noise ratio of the corner's ring test (higher is clearer; at least
    /// [`DetectOptions::min_cnr`], except for probed corners, which pass a slightly lower bar).
    pub score: f64,
}

/// Whether the board's outer edge (the row of outer squares and what lies beyond it) was seen
/// past the last corner line on each side of the local grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EdgesSeen {
    pub min_i: bool,
    pub max_i: bool,
    pub min_j: bool,
    pub max_j: bool,
}

/// The detected grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    /// Corners with LOCAL grid indices, sorted by (j, i). The indices obey the crate's parity
    /// and handedness conventions; all found corners belong to the one chosen grid.
    pub corners: Vec<DetectedCorner>,
    /// Extent of the local indices: every corner has 0 <= i < cols, 0 <= j < rows. The box is
    /// tight except that column 0 is empty when both tight extents are even (no rotation then
    /// satisfies parity with indices starting at 0).
    pub cols: usize,
    pub rows: usize,
    /// Board edges seen beyond the grid; [`Detection::placements`] uses them.
    pub edges: EdgesSeen,
    /// Median grey level of the light and dark squares (normalised working image).
    pub light_level: f64,
    pub dark_level: f64,
    /// Working-resolution downsampling factor that found the board.
    pub downsample: usize,
}

/// One way to put the local grid on the board: `board = flip(swap(local)) + offset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Placement {
    /// Exchange local i and j first.
    pub swap_axes: bool,
    /// Then negate i and/or j.
    pub flip_i: bool,
    pub flip_j: bool,
    /// Then add this offset.
    pub offset: (i32, i32),
}

impl Placement {
    /// Board index of local index `local`.
    pub fn map(&self, local: (i32, i32)) -> (i32, i32) {
        let (mut a, mut b) = if self.swap_axes {
            (local.1, local.0)
        } else {
            local
        };
        if self.flip_i {
            a = -a;
        }
        if self.flip_j {
            b = -b;
        }
        (a + self.offset.0, b + self.offset.1)
    }
}

impl Detection {
    /// Every placement of the local grid on `board` consistent with parity, handedness, the
    /// board's extent and the board edges seen in the image (a seen edge must map onto a board
    /// edge). Exactly one for a complete board; several for a partial one, which the caller
    /// resolves from other data.
    pub fn placements(&self, board: &BoardSpec) -> Vec<Placement> {
        self.placements_inner(board, true)
    }

    /// Like [`Detection::placements`] but ignoring the seen board edges: the superset that
    /// only parity, handedness and extent allow.
    pub fn placements_ignoring_edges(&self, board: &BoardSpec) -> Vec<Placement> {
        self.placements_inner(board, false)
    }

    fn placements_inner(&self, board: &BoardSpec, use_edges: bool) -> Vec<Placement> {
        let mut out = Vec::new();
        if self.corners.is_empty() {
            return out;
        }
        let (nc, nr) = (board.inner_cols as i32, board.inner_rows as i32);
        let mut box_ = (i32::MAX, i32::MIN, i32::MAX, i32::MIN);
        for c in &self.corners {
            box_.0 = box_.0.min(c.grid.0);
            box_.1 = box_.1.max(c.grid.0);
            box_.2 = box_.2.min(c.grid.1);
            box_.3 = box_.3.max(c.grid.1);
        }
        let inside = |p: (i32, i32)| p.0 >= 0 && p.0 < nc && p.1 >= 0 && p.1 < nr;
        // Handedness-preserving maps: identity, half turn, and the two quarter turns.
        for (swap_axes, flip_i, flip_j) in [
            (false, false, false),
            (false, true, true),
            (true, true, false),
            (true, false, true),
        ] {
            let base = Placement {
                swap_axes,
                flip_i,
                flip_j,
                offset: (0, 0),
            };
            let corners_box = [
                (box_.0, box_.2),
                (box_.1, box_.2),
                (box_.0, box_.3),
                (box_.1, box_.3),
            ]
            .map(|p| base.map(p));
            let min_a = corners_box.iter().map(|p| p.0).min().unwrap_or(0);
            let max_a = corners_box.iter().map(|p| p.0).max().unwrap_or(0);
            let min_b = corners_box.iter().map(|p| p.1).min().unwrap_or(0);
            let max_b = corners_box.iter().map(|p| p.1).max().unwrap_or(0);
            for oa in -min_a..=(nc - 1 - max_a) {
                for ob in -min_b..=(nr - 1 - max_b) {
                    let pl = Placement {
                        offset: (oa, ob),
                        ..base
                    };
                    // Parity: the local square with lowest corner (0, 0) is dark, so its board
                    // image must have an even lowest corner.
                    let sq = [(0, 0), (1, 0), (0, 1), (1, 1)].map(|p| pl.map(p));
                    let lo_a = sq.iter().map(|p| p.0).min().unwrap_or(0);
                    let lo_b = sq.iter().map(|p| p.1).min().unwrap_or(0);
                    if (lo_a + lo_b).rem_euclid(2) != 0 {
                        continue;
                    }
                    if use_edges {
                        let e = &self.edges;
                        let checks = [
                            (e.min_i, (box_.0, box_.2), (box_.0 - 1, box_.2)),
                            (e.max_i, (box_.1, box_.2), (box_.1 + 1, box_.2)),
                            (e.min_j, (box_.0, box_.2), (box_.0, box_.2 - 1)),
                            (e.max_j, (box_.0, box_.3), (box_.0, box_.3 + 1)),
                        ];
                        if checks.iter().any(|&(seen, on, out)| {
                            seen && inside(pl.map(on)) && inside(pl.map(out))
                        }) {
                            continue;
                        }
                    }
                    out.push(pl);
                }
            }
        }
        out
    }
}

/// Why no board was reported.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DetectError {
    /// The image cannot be searched at all.
    #[error("image {width}x{height} is unusable: {reason}")]
    UnusableImage {
        width: u32,
        height: u32,
        reason: &'static str,
    },
    /// The board spec itself is invalid.
    #[error(
        "board spec needs at least 2x2 inner corners and a positive square, got {inner_cols}x{inner_rows}, {square_m} m"
    )]
    BadBoard {
        inner_cols: usize,
        inner_rows: usize,
        square_m: f64,
    },
    /// No verified grid at all.
    #[error(
        "no checkerboard found: {candidates} corner candidates passed the X-junction test, {grids} grids were grown, none verified"
    )]
    NoBoard { candidates: usize, grids: usize },
    /// A verified grid, but smaller than `required` corners.
    #[error("checkerboard grid too small: {found} corners found, at least {required} required")]
    TooFewCorners { found: usize, required: usize },
    /// A verified grid that cannot be the expected board: larger than it, or with board edges
    /// seen where the expected board would continue.
    #[error(
        "checkerboard of the wrong size: found a {found_cols}x{found_rows} grid of inner corners (board edges seen: {edges_seen}), expected {expected_cols}x{expected_rows}"
    )]
    WrongSize {
        found_cols: usize,
        found_rows: usize,
        edges_seen: usize,
        expected_cols: usize,
        expected_rows: usize,
    },
}

/// Converts a decoded image to single-channel `f32` in 0..1 (stored values scaled, no gamma
/// decoding: the detector only needs intensities monotone in brightness).
pub fn gray_f32(img: &DynamicImage) -> ImageBuffer<Luma<f32>, Vec<f32>> {
    img.to_luma32f()
}

/// Finds the checkerboard `board` in `image`. See the module documentation for the method
/// and the conventions of the result.
pub fn detect_checkerboard(
    image: &ImageBuffer<Luma<f32>, Vec<f32>>,
    board: &BoardSpec,
    options: &DetectOptions,
) -> Result<Detection, DetectError> {
    if board.inner_cols < 2
        || board.inner_rows < 2
        || board.square_m.is_nan()
        || board.square_m <= 0.0
    {
        return Err(DetectError::BadBoard {
            inner_cols: board.inner_cols,
            inner_rows: board.inner_rows,
            square_m: board.square_m,
        });
    }
    let (width, height) = image.dimensions();
    if width < 16 || height < 16 {
        return Err(DetectError::UnusableImage {
            width,
            height,
            reason: "smaller than 16x16 pixels",
        });
    }
    let full = normalised(image).ok_or(DetectError::UnusableImage {
        width,
        height,
        reason: "fewer than half the pixels are finite, or no contrast",
    })?;
    let mut best_err: Option<DetectError> = None;
    let factors: Vec<usize> = if options.downsample.is_empty() {
        vec![1]
    } else {
        options.downsample.clone()
    };
    let whole = board.inner_cols * board.inner_rows;
    for &f in &factors {
        let f = f.max(1);
        let first = detect_at(&full, f, board, options, false);
        let found = first.as_ref().map_or(0, |d| d.corners.len());
        let result = if options.glare_pass && found < whole {
            match detect_at(&full, f, board, options, true) {
                Ok(d) if d.corners.len() > found => Ok(d),
                _ => first,
            }
        } else {
            first
        };
        match result {
            Ok(d) => return Ok(d),
            Err(e) => {
                let rank = |e: &DetectError| match e {
                    DetectError::WrongSize { .. } => 3,
                    DetectError::TooFewCorners { .. } => 2,
                    _ => 1,
                };
                if best_err.as_ref().is_none_or(|b| rank(&e) > rank(b)) {
                    best_err = Some(e);
                }
            }
        }
    }
    Err(best_err.unwrap_or(DetectError::NoBoard {
        candidates: 0,
        grids: 0,
    }))
}

/// A grid after refinement and checks, ready to be judged against the board.
struct Judged {
    detection: Option<Detection>,
    error: DetectError,
    corners: usize,
}

fn detect_at(
    full: &Plane,
    f: usize,
    board: &BoardSpec,
    o: &DetectOptions,
    glare: bool,
) -> Result<Detection, DetectError> {
    let work = full.downsampled(f);
    if work.w < 16 || work.h < 16 {
        return Err(DetectError::NoBoard {
            candidates: 0,
            grids: 0,
        });
    }
    let smooth = work.blurred(o.smooth_sigma_px as f32);
    let resp = chess_response(&smooth, &o.ring_radii_px, glare);
    let peaks = local_maxima(&resp, o.response_threshold, 2, o.max_candidates);
    let limits = XTestLimits {
        min_contrast: o.min_contrast,
        min_cnr: o.min_cnr,
        max_bend_rad: 0.45,
        min_edge_angle_rad: 0.35,
        ramp: glare,
    };
    // X-junction test; peaks that converge onto one corner keep the strongest.
    let mut corners: Vec<XCorner> = Vec::new();
    let mut points: Vec<Vector2<f64>> = Vec::new();
    let mut buckets = Buckets::new(&[], work.w, work.h, 8.0);
    for (p, r) in peaks {
        if let Some(c) = x_test(&smooth, p, o.x_ring_px, &limits, r) {
            if !buckets.within(&points, &c.pos, 1.5).is_empty() {
                continue;
            }
            buckets.insert(points.len(), &c.pos);
            points.push(c.pos);
            corners.push(c);
        }
    }
    let n_candidates = corners.len();
    let mut order: Vec<usize> = (0..corners.len()).collect();
    order.sort_by(|&a, &b| {
        (corners[b].cnr * corners[b].contrast).total_cmp(&(corners[a].cnr * corners[a].contrast))
    });
    let max_extent = (board.inner_cols.max(board.inner_rows) + 3) as i32;
    let n = corners.len();
    let mut ctx = GrowContext {
        smooth: &smooth,
        resp: &resp,
        corners,
        points,
        buckets,
        used: vec![false; n],
        params: GrowParams {
            min_step_px: o.min_square_px,
            max_step_px: o.max_square_px,
            tol_frac: 0.3,
            edge_tol_rad: 0.26,
            probe_threshold: 0.5 * o.response_threshold,
            probe_limits: XTestLimits {
                min_cnr: 0.8 * o.min_cnr,
                ..limits
            },
            max_extent,
        },
    };
    let mut grids: Vec<Grid> = Vec::new();
    let mut grown = 0;
    for &seed in order.iter().take(400) {
        if ctx.used[seed] {
            continue;
        }
        let Some(mut g) = ctx.grow(seed) else {
            continue;
        };
        grown += 1;
        remove_outliers(&mut g.cells, &ctx.points, 0.25);
        let ok = g.cells.len() >= 4
            && check_squares(&smooth, &g, &ctx.points, glare)
                .is_some_and(|s| square_check_ok(&s, o.min_contrast));
        if ok {
            for &k in g.cells.values() {
                ctx.used[k] = true;
            }
            grids.push(g);
        } else {
            // Release the corners for other seeds; the seed itself stays used.
            for &k in g.cells.values() {
                ctx.used[k] = false;
            }
            ctx.used[seed] = true;
        }
    }
    // Join grids separated by an occluder (largest first, until nothing joins).
    grids.sort_by_key(|g| std::cmp::Reverse(g.cells.len()));
    'merge: loop {
        for i in 0..grids.len() {
            for j in 0..grids.len() {
                if i == j || grids[j].cells.len() > grids[i].cells.len() {
                    continue;
                }
                if let Some(mut m) = try_merge(&grids[i], &grids[j], &ctx.points) {
                    remove_outliers(&mut m.cells, &ctx.points, 0.25);
                    if check_squares(&smooth, &m, &ctx.points, glare)
                        .is_some_and(|s| square_check_ok(&s, o.min_contrast))
                    {
                        grids[i] = m;
                        grids.remove(j);
                        continue 'merge;
                    }
                }
            }
        }
        break;
    }
    if grids.is_empty() {
        return Err(DetectError::NoBoard {
            candidates: n_candidates,
            grids: grown,
        });
    }
    let mut judged: Vec<Judged> = grids
        .iter()
        .map(|g| judge(full, &smooth, f, g, &ctx, board, o, glare))
        .collect();
    judged.sort_by_key(|j| std::cmp::Reverse((j.detection.is_some(), j.corners)));
    let first = judged.swap_remove(0);
    match first.detection {
        Some(d) => Ok(d),
        None => Err(first.error),
    }
}

fn square_check_ok(s: &grid::SquareCheck, min_contrast: f64) -> bool {
    s.squares >= 2
        && s.contrast() >= min_contrast.max(0.05)
        && s.mismatches <= s.squares / 10
        && s.spread <= 0.3 * s.contrast()
}

/// Refines a grid at full resolution, re-checks it, orients it and sets it against the board.
#[allow(clippy::too_many_arguments)]
fn judge(
    full: &Plane,
    smooth: &Plane,
    f: usize,
    g: &Grid,
    ctx: &GrowContext,
    board: &BoardSpec,
    o: &DetectOptions,
    glare: bool,
) -> Judged {
    let fail = |error: DetectError, corners: usize| Judged {
        detection: None,
        error,
        corners,
    };
    let rp = RefineParams {
        sigma_px: o.refine_sigma_px,
        window_frac: o.refine_window_frac,
        band_frac: o.refine_band_frac,
        min_window_px: 2.5,
        max_window_px: 20.0,
    };
    let half = (f as f64 - 1.0) / 2.0;
    let mut refined: HashMap<usize, Vector2<f64>> = HashMap::new();
    let mut cells = g.cells.clone();
    for (&pos, &k) in &g.cells {
        let Some(l) = predict(&g.cells, &ctx.points, pos) else {
            cells.remove(&pos);
            continue;
        };
        let (u, v) = (l.u * f as f64, l.v * f as f64);
        let start = ctx.points[k] * f as f64 + Vector2::new(half, half);
        let open = [(1, 0), (-1, 0), (0, 1), (0, -1)]
            .map(|(di, dj)| !g.cells.contains_key(&(pos.0 + di, pos.1 + dj)));
        let reach = square_reach(full, start, u, v, open, ctx.corners[k].contrast);
        let r = match o.refine {
            // The model fit doubles as the check that the four squares around the corner are
            // what they should be: an occluder or a foreign edge inside the window raises the
            // residual and pulls the two estimates apart (clean corners: residual ~0.03 of the
            // half-contrast, estimates within 0.08 px; corners next to an occluder: >= 0.28).
            //
            // In the glare pass the check's model has a brightness ramp: on the flank of a glare blob the squares
            // ride on a steep slope, which is no foreign edge. Gradient orthogonality reads the
            // ramp's gradients as edge evidence and shifts the corner, so where the ramp is
            // strong (over a square it changes by more than 10% of the half-contrast) the
            // model's position is the one kept. Corners whose window clips to white under the
            // glare's core fit no ramp and are dropped by the residual.
            RefineMethod::GradientOrthogonality => refine_corner(full, start, u, v, &rp, &reach)
                .and_then(|c| {
                    let m = fit_corner_model(full, c, u, v, &reach.capped(0.6), 1.0, glare)?;
                    (m.rel_residual <= o.max_model_residual
                        && (m.pos - c).norm() <= o.max_refine_disagreement_px)
                        .then_some(if m.rel_ramp > 0.1 { m.pos } else { c })
                }),
            RefineMethod::ModelFit => {
                fit_corner_model(full, start, u, v, &reach.capped(o.model_extent), 1.5, false)
                    .filter(|m| m.rel_residual <= o.max_model_residual)
                    .map(|m| m.pos)
            }
        };
        match r {
            Some(p) => {
                refined.insert(k, p);
            }
            None => {
                cells.remove(&pos);
            }
        }
    }
    // Full-resolution lattice check on the refined positions (indices into a dense list).
    let mut full_pts = vec![Vector2::zeros(); ctx.points.len()];
    for (&k, p) in &refined {
        full_pts[k] = *p;
    }
    remove_outliers(&mut cells, &full_pts, 0.2);
    let g2 = Grid {
        cells,
        light_even: g.light_even,
    };
    let Some(sq) = check_squares(smooth, &g2, &ctx.points, glare)
        .filter(|s| square_check_ok(s, o.min_contrast))
    else {
        return fail(
            DetectError::NoBoard {
                candidates: ctx.corners.len(),
                grids: 1,
            },
            0,
        );
    };
    let ng = normalise(&g2, &ctx.points);
    let e = edges_seen(smooth, &ng, &ctx.points, &sq, o.light_margin);
    let (imin, imax, jmin, jmax) = extent(&ng.cells);
    let (cols, rows) = ((imax + 1).max(0) as usize, (jmax + 1).max(0) as usize);
    let (tight_c, tight_r) = ((imax - imin + 1) as usize, (jmax - jmin + 1) as usize);
    let count = ng.cells.len();
    let mut corners: Vec<DetectedCorner> = ng
        .cells
        .iter()
        .map(|(&grid, &k)| {
            let p = refined[&k];
            DetectedCorner {
                grid,
                pixel: Point2::new(p.x, p.y),
                score: ctx.corners[k].cnr,
            }
        })
        .collect();
    corners.sort_by_key(|c| (c.grid.1, c.grid.0));
    let edges = EdgesSeen {
        min_i: e[0],
        max_i: e[1],
        min_j: e[2],
        max_j: e[3],
    };
    let n_edges = e.iter().filter(|&&b| b).count();
    let wrong = DetectError::WrongSize {
        found_cols: tight_c,
        found_rows: tight_r,
        edges_seen: n_edges,
        expected_cols: board.inner_cols,
        expected_rows: board.inner_rows,
    };
    let (bc, br) = (board.inner_cols, board.inner_rows);
    let fits = (tight_c <= bc && tight_r <= br) || (tight_c <= br && tight_r <= bc);
    if !fits {
        return fail(wrong, count);
    }
    let d = Detection {
        corners,
        cols,
        rows,
        edges,
        light_level: sq.light_level,
        dark_level: sq.dark_level,
        downsample: f,
    };
    if d.placements(board).is_empty() {
        return fail(wrong, count);
    }
    if count < o.min_corners {
        return fail(
            DetectError::TooFewCorners {
                found: count,
                required: o.min_corners,
            },
            count,
        );
    }
    Judged {
        detection: Some(d),
        error: DetectError::NoBoard {
            candidates: 0,
            grids: 0,
        },
        corners: count,
    }
}
