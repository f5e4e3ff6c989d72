//! Finding the V-board in 2D scans of a stationary board.
//!
//! Each scan is cut into segments at range jumps; a segment whose points fit two lines meeting
//! at about the board's opening angle is a candidate V. Candidates from the pose's scans are
//! clustered by apex, the largest cluster is the board, and its points from all scans are pooled
//! for the final two-line fit: the apex is the intersection of the fitted lines (not the nearest
//! raw point), the outer ends are estimated on the fitted lines from each scan's last point on
//! the wing, corrected for the known bias of the last point (on average half a sample spacing
//! short of the edge, since the start phase of a free-running LiDAR is random).
//!
//! All positions are in the LiDAR frame (metres, see [`crate::geometry`]).

use nalgebra::{Point2, Vector2};

use crate::geometry::{Line2, median};
use crate::lidar2d::{LaserScan, ScanPoint};
use crate::vboard::{VBoard, Wing};

/// Tunables of the scan detector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanDetectorConfig {
    /// Fewest points per wing in one scan for a candidate. Default 3.
    pub min_wing_points: usize,
    /// Largest difference between the fitted and the nominal opening angle, degrees. Default 20.
    pub angle_tolerance_deg: f64,
    /// Largest orthogonal RMS of a pooled wing fit, metres. Default 0.02.
    pub max_line_rms_m: f64,
    /// Fewest scans in which the board must be found. Default 3.
    pub min_scans: usize,
}

impl Default for ScanDetectorConfig {
    fn default() -> Self {
        ScanDetectorConfig {
            min_wing_points: 3,
            angle_tolerance_deg: 20.0,
            max_line_rms_m: 0.02,
            min_scans: 3,
        }
    }
}

/// The board as the scans of one pose see it.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanBoardDetection {
    /// Intersection of the two fitted wing lines.
    pub apex: Point2<f64>,
    /// Outer end of each wing on its fitted line, `[left, right]` (left: counter-clockwise side).
    pub ends: [Point2<f64>; 2],
    pub lines: [Line2; 2],
    /// Apex-to-end distance per wing, metres.
    pub lengths_m: [f64; 2],
    /// Standard error of each end estimate along its wing, metres.
    pub end_std_m: [f64; 2],
    /// Orthogonal RMS of each pooled wing fit, metres.
    pub line_rms_m: [f64; 2],
    pub opening_angle_deg: f64,
    /// Pooled inlier points of each wing from all scans used.
    pub wing_points: [Vec<Point2<f64>>; 2],
    pub scans_used: usize,
    pub scans_total: usize,
}

/// Why the board was not found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScanDetectionFailure {
    #[error("no scans")]
    NoScans,
    #[error("no V-shaped segment of the board's size and angle in any scan")]
    NoCandidate,
    #[error("the board was found in only {found} of {total} scans (need {needed})")]
    TooFewScans {
        found: usize,
        total: usize,
        needed: usize,
    },
    #[error("the pooled wing fit is poor: {0}")]
    PoorFit(String),
}

struct Candidate {
    scan: usize,
    apex: Point2<f64>,
    /// Points of each wing (left, right) in ray order.
    wings: [Vec<ScanPoint>; 2],
}

/// Splits a scan into runs of valid returns without range jumps.
fn segments(scan: &LaserScan) -> Vec<Vec<ScanPoint>> {
    let pts = scan.points();
    let step = scan.angle_increment.abs();
    let mut out: Vec<Vec<ScanPoint>> = Vec::new();
    let mut current: Vec<ScanPoint> = Vec::new();
    for p in pts {
        if let Some(last) = current.last() {
            let gap = p.index - last.index;
            let allowed = 0.03 + 3.0 * gap as f64 * step * last.range_m.max(p.range_m);
            if gap > 3 || (p.position - last.position).norm() > allowed {
                out.push(std::mem::take(&mut current));
            }
        }
        current.push(p);
    }
    out.push(current);
    out
}

fn line_of(points: &[ScanPoint]) -> Option<(Line2, f64)> {
    let pts: Vec<Point2<f64>> = points.iter().map(|p| p.position).collect();
    Line2::fit(&pts)
}

/// Running sums of a point set's first and second moments, so that the scatter of any prefix
/// or suffix of a segment comes in constant time.
#[derive(Debug, Clone, Copy, Default)]
struct Moments {
    n: f64,
    x: f64,
    y: f64,
    xx: f64,
    xy: f64,
    yy: f64,
}

impl Moments {
    fn add(&mut self, p: Vector2<f64>) {
        self.n += 1.0;
        self.x += p.x;
        self.y += p.y;
        self.xx += p.x * p.x;
        self.xy += p.x * p.y;
        self.yy += p.y * p.y;
    }

    fn minus(&self, b: &Moments) -> Moments {
        Moments {
            n: self.n - b.n,
            x: self.x - b.x,
            y: self.y - b.y,
            xx: self.xx - b.xx,
            xy: self.xy - b.xy,
            yy: self.yy - b.yy,
        }
    }

    /// The total-least-squares line's sum of squared orthogonal residuals (the scatter
    /// matrix's smaller eigenvalue, as [`Line2::fit`] computes it); `None` for fewer than two
    /// points or points that all coincide, where [`Line2::fit`] finds no line either.
    fn residual(&self) -> Option<f64> {
        if self.n < 2.0 {
            return None;
        }
        let cxx = self.xx - self.x * self.x / self.n;
        let cxy = self.xy - self.x * self.y / self.n;
        let cyy = self.yy - self.y * self.y / self.n;
        let half_diff = 0.5 * (cxx - cyy);
        let root = (half_diff * half_diff + cxy * cxy).sqrt();
        if root < 1e-15 && cxx + cyy < 1e-15 {
            return None;
        }
        Some((0.5 * (cxx + cyy) - root).max(0.0))
    }
}

/// Best split of a segment into two lines; returns (split index, total squared residual).
///
/// Linear in the segment's length: the two parts' scatter comes from prefix sums of moments
/// (taken about the segment's mean, which keeps the sums' cancellation harmless), not from a
/// fit of each part at each split (quadratic: a 10^5-ray scan whose angles wrap the circle
/// many times is one long segment).
fn best_split(seg: &[ScanPoint], min_pts: usize) -> Option<(usize, f64)> {
    let m = seg.len();
    if m == 0 {
        return None;
    }
    let centre = seg.iter().map(|p| p.position.coords).sum::<Vector2<f64>>() / m as f64;
    let mut prefix = Vec::with_capacity(m + 1);
    let mut running = Moments::default();
    prefix.push(running);
    for p in seg {
        running.add(p.position.coords - centre);
        prefix.push(running);
    }
    let total = running;
    let mut best: Option<(usize, f64)> = None;
    for k in min_pts..=m.saturating_sub(min_pts) {
        let (Some(ra), Some(rb)) = (prefix[k].residual(), total.minus(&prefix[k]).residual())
        else {
            continue;
        };
        let cost = ra + rb;
        if best.is_none_or(|(_, c)| cost < c) {
            best = Some((k, cost));
        }
    }
    best
}

/// Opening angle at the apex between the two wing ends, degrees.
fn opening_angle_deg(apex: &Point2<f64>, ends: [&Point2<f64>; 2]) -> f64 {
    (ends[0] - apex).angle(&(ends[1] - apex)).to_degrees()
}

fn candidate(
    scan_index: usize,
    seg: &[ScanPoint],
    board: &VBoard,
    cfg: &ScanDetectorConfig,
) -> Option<Candidate> {
    if seg.len() < 2 * cfg.min_wing_points {
        return None;
    }
    let chord = (seg[seg.len() - 1].position - seg[0].position).norm();
    let max_chord = 2.0 * board.top_width_m * 1.2;
    if chord > max_chord || chord < 0.5 * board.bottom_width_m {
        return None;
    }
    let (k, _) = best_split(seg, cfg.min_wing_points)?;
    let (la, _) = line_of(&seg[..k])?;
    let (lb, _) = line_of(&seg[k..])?;
    let apex = la.intersect(&lb)?;
    // Scan order is counter-clockwise, so the second part is the left wing.
    let (right, left) = (seg[..k].to_vec(), seg[k..].to_vec());
    let (le, re) = (left[left.len() - 1].position, right[0].position);
    let angle = opening_angle_deg(&apex, [&le, &re]);
    if (angle - board.opening_angle_deg).abs() > cfg.angle_tolerance_deg {
        return None;
    }
    // The apex must be nearer the sensor than the wing ends (the fold faces the sensor) and
    // lie between the two parts.
    let (ll, rl) = ((le - apex).norm(), (re - apex).norm());
    let longest = 1.3 * board.top_width_m + 0.05;
    if apex.coords.norm() >= le.coords.norm()
        || apex.coords.norm() >= re.coords.norm()
        || ll > longest
        || rl > longest
    {
        return None;
    }
    if (apex - seg[k].position).norm() > 0.1 && (apex - seg[k - 1].position).norm() > 0.1 {
        return None;
    }
    Some(Candidate {
        scan: scan_index,
        apex,
        wings: [left, right],
    })
}

/// Along-line coordinate of a point on a wing, measured from the apex outwards.
fn along(apex: &Point2<f64>, dir: &Vector2<f64>, p: &Point2<f64>) -> f64 {
    (p - apex).dot(dir)
}

/// Finds the board in the scans of one stationary pose.
pub fn detect_in_scans(
    scans: &[LaserScan],
    board: &VBoard,
    cfg: &ScanDetectorConfig,
) -> Result<ScanBoardDetection, ScanDetectionFailure> {
    if scans.is_empty() {
        return Err(ScanDetectionFailure::NoScans);
    }
    let mut candidates: Vec<Candidate> = Vec::new();
    for (i, scan) in scans.iter().enumerate() {
        for seg in segments(scan) {
            if let Some(c) = candidate(i, &seg, board, cfg) {
                candidates.push(c);
            }
        }
    }
    if candidates.is_empty() {
        return Err(ScanDetectionFailure::NoCandidate);
    }
    // Cluster by apex: the board is where most scans agree.
    let mut best_cluster: Vec<usize> = Vec::new();
    for c in &candidates {
        let members: Vec<usize> = (0..candidates.len())
            .filter(|&j| (candidates[j].apex - c.apex).norm() < 0.15)
            .collect();
        let mut scans_in: Vec<usize> = members.iter().map(|&j| candidates[j].scan).collect();
        scans_in.dedup();
        if scans_in.len() > best_cluster.len() {
            best_cluster = members;
        }
    }
    // One candidate per scan: the one nearest the cluster's median apex.
    let median_of = |coord: fn(&Point2<f64>) -> f64| {
        median(
            &best_cluster
                .iter()
                .map(|&j| coord(&candidates[j].apex))
                .collect::<Vec<_>>(),
        )
        .unwrap_or(0.0)
    };
    let centre = Point2::new(median_of(|p| p.x), median_of(|p| p.y));
    let mut per_scan: Vec<&Candidate> = Vec::new();
    for s in 0..scans.len() {
        if let Some(c) = best_cluster
            .iter()
            .map(|&j| &candidates[j])
            .filter(|c| c.scan == s)
            .min_by(|a, b| {
                (a.apex - centre)
                    .norm()
                    .total_cmp(&(b.apex - centre).norm())
            })
        {
            per_scan.push(c);
        }
    }
    let needed = cfg.min_scans.min(scans.len()).max(1);
    if per_scan.len() < needed {
        return Err(ScanDetectionFailure::TooFewScans {
            found: per_scan.len(),
            total: scans.len(),
            needed,
        });
    }

    // Pooled fit, then relabel every point by the nearer line and drop outliers, twice.
    let mut pooled: [Vec<Point2<f64>>; 2] = [Vec::new(), Vec::new()];
    for c in &per_scan {
        for w in 0..2 {
            pooled[w].extend(c.wings[w].iter().map(|p| p.position));
        }
    }
    let fit = |pts: &[Point2<f64>]| {
        Line2::fit(pts).ok_or_else(|| ScanDetectionFailure::PoorFit("degenerate wing".into()))
    };
    let (mut lines, mut rms) = {
        let (a, ra) = fit(&pooled[0])?;
        let (b, rb) = fit(&pooled[1])?;
        ([a, b], [ra, rb])
    };
    let all: Vec<Point2<f64>> = pooled.iter().flatten().copied().collect();
    for _ in 0..3 {
        let apex = lines[0]
            .intersect(&lines[1])
            .ok_or_else(|| ScanDetectionFailure::PoorFit("parallel wings".into()))?;
        let mut next: [Vec<Point2<f64>>; 2] = [Vec::new(), Vec::new()];
        for p in &all {
            let d = [
                lines[0].signed_distance(p).abs(),
                lines[1].signed_distance(p).abs(),
            ];
            let w = if d[0] <= d[1] { 0 } else { 1 };
            // Keep points on the wing's side of the apex and near its line.
            let dir = wing_direction(&lines[w], &apex, &pooled[w]);
            let thr = (3.0 * rms[w]).max(0.004);
            if d[w] <= thr && along(&apex, &dir, p) > -0.01 {
                next[w].push(*p);
            }
        }
        let (a, ra) = fit(&next[0])?;
        let (b, rb) = fit(&next[1])?;
        lines = [a, b];
        rms = [ra, rb];
        pooled = next;
    }
    for w in 0..2 {
        if rms[w] > cfg.max_line_rms_m {
            return Err(ScanDetectionFailure::PoorFit(format!(
                "wing {w} RMS {:.1} mm",
                rms[w] * 1e3
            )));
        }
    }
    let apex = lines[0]
        .intersect(&lines[1])
        .ok_or_else(|| ScanDetectionFailure::PoorFit("parallel wings".into()))?;

    // Ends: each scan's outermost point on the wing, plus half the local sample spacing.
    let mut ends = [Point2::origin(); 2];
    let mut lengths = [0.0; 2];
    let mut end_std = [0.0; 2];
    for w in 0..2 {
        let dir = wing_direction(&lines[w], &apex, &pooled[w]);
        // Per scan: the outermost point on the wing and the local sample spacing there.
        let mut lasts: Vec<(f64, f64)> = Vec::new();
        for c in &per_scan {
            let on_line: Vec<&ScanPoint> = c.wings[w]
                .iter()
                .filter(|p| {
                    lines[w].signed_distance(&p.position).abs() <= (3.0 * rms[w]).max(0.004)
                })
                .collect();
            let Some(outer) = on_line.iter().max_by(|a, b| {
                along(&apex, &dir, &a.position).total_cmp(&along(&apex, &dir, &b.position))
            }) else {
                continue;
            };
            // Only a scan whose next ray outwards saw the background tells where the wing ends:
            // after a dropped sample the last point on the wing may be a whole spacing short.
            let scan = &scans[c.scan];
            let next = if w == 0 {
                outer.index + 1
            } else {
                outer.index.wrapping_sub(1)
            };
            let sees_background = next < scan.ranges.len()
                && scan.is_valid(next)
                && scan.ranges[next] as f64 > outer.range_m + 0.05;
            if !sees_background {
                continue;
            }
            let last = along(&apex, &dir, &outer.position);
            // The spacing of samples along the wing at its end, from the geometry: a ray at
            // angle alpha to the wing advances r * step / sin(alpha) along it per step. (The
            // spacing between the last measured points is noisier and biased short, since the
            // spacing grows towards the end.)
            let end_point = apex + dir * last;
            let ray = end_point.coords.normalize();
            let sin_alpha = ray.perp(&dir).abs().max(0.05);
            let spacing = end_point.coords.norm() * scan.angle_increment.abs() / sin_alpha;
            lasts.push((last, spacing));
        }
        if lasts.is_empty() {
            return Err(ScanDetectionFailure::PoorFit("no wing ends".into()));
        }
        // Stragglers (a return off the wing's edge, a bad range) are dropped.
        let values: Vec<f64> = lasts.iter().map(|l| l.0).collect();
        let m = median(&values).unwrap_or(0.0);
        let spacing = median(&lasts.iter().map(|l| l.1).collect::<Vec<_>>()).unwrap_or(0.0);
        let kept: Vec<(f64, f64)> = lasts
            .iter()
            .copied()
            .filter(|l| (l.0 - m).abs() <= 0.75 * spacing.max(0.004))
            .collect();
        let kept = if kept.len() >= 2 { kept } else { lasts.clone() };
        // The edge lies past every scan's last point and short of every scan's next sample:
        // with random start phases, the midpoint of the tightest such interval is far sharper
        // than the mean plus half a spacing (its error falls as 1/n, not 1/sqrt(n)). The second
        // extreme on each side keeps one noisy scan from deciding.
        let mut lows: Vec<f64> = kept.iter().map(|l| l.0).collect();
        let mut highs: Vec<f64> = kept.iter().map(|l| l.0 + l.1).collect();
        lows.sort_by(|a, b| b.total_cmp(a));
        highs.sort_by(|a, b| a.total_cmp(b));
        let k = usize::from(kept.len() >= 6);
        let mean = 0.5 * (lows[k] + highs[k]);
        let n = kept.len() as f64;
        end_std[w] = ((spacing / (n + 1.0)).powi(2) + 0.5 * rms[w].powi(2)).sqrt();
        lengths[w] = mean;
        ends[w] = apex + dir * mean;
    }
    let opening = opening_angle_deg(&apex, [&ends[0], &ends[1]]);
    if (opening - board.opening_angle_deg).abs() > cfg.angle_tolerance_deg {
        return Err(ScanDetectionFailure::PoorFit(format!(
            "opening angle {opening:.1} deg"
        )));
    }
    Ok(ScanBoardDetection {
        apex,
        ends,
        lines,
        lengths_m: lengths,
        end_std_m: end_std,
        line_rms_m: rms,
        opening_angle_deg: opening,
        wing_points: pooled,
        scans_used: per_scan.len(),
        scans_total: scans.len(),
    })
}

/// Unit direction of a wing line pointing from the apex towards the wing's points.
fn wing_direction(line: &Line2, apex: &Point2<f64>, points: &[Point2<f64>]) -> Vector2<f64> {
    let d = line.direction();
    let mean: Vector2<f64> =
        points.iter().map(|p| p - apex).sum::<Vector2<f64>>() / points.len().max(1) as f64;
    if mean.dot(&d) >= 0.0 { d } else { -d }
}

impl ScanBoardDetection {
    /// The detection's point for a wing end, by [`Wing`].
    pub fn end(&self, wing: Wing) -> Point2<f64> {
        self.ends[wing.index()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The split a fit of each part at each split finds (the quadratic way).
    fn best_split_by_fits(seg: &[ScanPoint], min_pts: usize) -> Option<(usize, f64)> {
        let m = seg.len();
        let mut best: Option<(usize, f64)> = None;
        for k in min_pts..=m.saturating_sub(min_pts) {
            let (Some((_, ra)), Some((_, rb))) = (line_of(&seg[..k]), line_of(&seg[k..])) else {
                continue;
            };
            let cost = ra * ra * k as f64 + rb * rb * (m - k) as f64;
            if best.is_none_or(|(_, c)| cost < c) {
                best = Some((k, cost));
            }
        }
        best
    }

    fn point(index: usize, x: f64, y: f64) -> ScanPoint {
        ScanPoint {
            index,
            angle_rad: y.atan2(x),
            range_m: x.hypot(y),
            position: Point2::new(x, y),
        }
    }

    #[test]
    fn the_linear_split_matches_fitting_every_split() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for trial in 0..50 {
            // A V far from the origin (where moment sums cancel worst), noisy, of random size.
            let (ox, oy) = (rng.random_range(-5.0..5.0), rng.random_range(1.0..5.0));
            let n = rng.random_range(6..80);
            let corner = rng.random_range(3..n - 3);
            let seg: Vec<ScanPoint> = (0..n)
                .map(|i| {
                    let t = i as f64 * 0.01;
                    let c = corner as f64 * 0.01;
                    let (x, y) = if i < corner {
                        (t, 0.5 * (c - t))
                    } else {
                        (t, 0.8 * (t - c))
                    };
                    let noise = rng.random_range(-0.002..0.002);
                    point(i, ox + x, oy + y + noise)
                })
                .collect();
            let (k, cost) = best_split(&seg, 3).unwrap();
            let (k_ref, cost_ref) = best_split_by_fits(&seg, 3).unwrap();
            assert_eq!(k, k_ref, "trial {trial}");
            assert!(
                (cost - cost_ref).abs() <= 1e-9 * cost_ref.max(1e-12),
                "trial {trial}"
            );
        }
        // Coincident points: neither way finds a line.
        let same: Vec<ScanPoint> = (0..8).map(|i| point(i, 1.0, 1.0)).collect();
        assert_eq!(best_split(&same, 3), best_split_by_fits(&same, 3));
    }
}
