//! Taking V-board calibration poses from a log: the user records while moving the board, the
//! board stands still for a while at each pose, and the calibration needs one pose per stand.
//!
//! 1. Every scan of each LiDAR is searched for the V on its own (the session's scan detector,
//!    on one scan). A still stretch is a run of scans whose apex stays within
//!    `apex_tolerance_m` and whose wing directions stay within `direction_tolerance_deg` of
//!    the stretch's median (scans in which the V is not found are skipped over), trimmed at
//!    both ends while the end scan is off by more than half the tolerance (the last
//!    centimetres of the board being set down or picked up), then while a scan's wing points
//!    lie off the wing's line through the middle of the stretch (the last millimetres: see
//!    `settled`).
//! 2. A still interval is where every LiDAR's stretches overlap for at least `min_still_s`.
//! 3. Each interval takes, per LiDAR, up to `scans_per_pose` of its scans nearest the
//!    interval's middle (wholly inside it, `edge_margin_s` from its ends, default none; also
//!    those in which the V was not found on its own, as a session pose takes every scan), and
//!    its sharpest
//!    camera frame (from the middle half of the interval): the one with the largest variance
//!    of the Laplacian of its grey image (frames that see the board move are
//!    blurred, so they lose; frames of a still board differ only by noise).
//!
//! The poses are then calibrated exactly as a session's ([`crate::calib::session`]).
//! A simulated log (`sim vboard --log`) carries its truth in a `/sim/truth` message
//! ([`crate::sim::vboard_log::VBoardLogTruth`]): each interval is matched to the true still
//! period it overlaps, so the errors against the truth are reported as for a session.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Point2, Vector2};
use serde::Serialize;

use crate::geometry::{Line2, median};
use crate::lidar2d::LaserScan;
use crate::log::mcap_log::{LogError, LogMessage};
use crate::log::msgs::{CompressedImageMsg, ImageMsg};
use crate::log::reader::{LogReader, decode, decode_scan};
use crate::map::pairing::ImagePayload;
use crate::rig::Rig;
use crate::session::{BoardPoseTruth, PoseData, VBoardTruth};
use crate::sim::vboard_log::{TRUTH_TOPIC, VBoardLogTruth};
use crate::vboard::VBoard;
use crate::vboard::scan::{ScanDetectorConfig, detect_in_scans};

/// Tunables of the still-interval search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogPosesConfig {
    /// Scans per LiDAR taken from each interval (at most). Default 30, as a session pose.
    pub scans_per_pose: usize,
    /// Shortest still interval, seconds. Default 1.
    pub min_still_s: f64,
    /// Largest distance of a scan's apex from the median apex of a still stretch, metres.
    /// Default 0.025 (a single-scan apex scatters by about 5 mm at 2.5 m; a board carried at
    /// walking speed moves 10 cm or more between scans).
    pub apex_tolerance_m: f64,
    /// Largest turn of a wing from the stretch's median direction, degrees. Default 8 (a
    /// single scan's wing direction scatters by about 3 degrees at 2.5 m).
    pub direction_tolerance_deg: f64,
    /// Longest run of scans without the V found inside a still stretch, seconds. Default 0.8.
    pub max_gap_s: f64,
    /// Scans within this of an interval's ends are not taken, seconds. Default 0: the
    /// settled trim (`settled_tolerance_m`) already ends the interval where the board stands.
    pub edge_margin_s: f64,
    /// Largest mean offset of a scan's wing points from the wing's line through the middle of
    /// the stretch for the board to count as settled, metres (or four times the scatter of
    /// those offsets, if larger). Default 0.002.
    pub settled_tolerance_m: f64,
}

impl Default for LogPosesConfig {
    fn default() -> Self {
        LogPosesConfig {
            scans_per_pose: 30,
            min_still_s: 1.0,
            apex_tolerance_m: 0.025,
            direction_tolerance_deg: 8.0,
            max_gap_s: 0.8,
            edge_margin_s: 0.0,
            settled_tolerance_m: 0.002,
        }
    }
}

/// Errors of taking poses from a log; each names the log.
#[derive(Debug, thiserror::Error)]
pub enum FromLogError {
    #[error(transparent)]
    Log(#[from] LogError),
    #[error("the rig has no [vboard] table: the board's geometry is needed")]
    NoBoard,
    #[error("the rig has no camera")]
    NoCamera,
    #[error("the rig has no [[lidar2d]]")]
    NoLidar,
    #[error(
        "{path}: no scans of LiDAR `{lidar}` on {topic} ({undecodable} undecodable); the log's topics: {topics}"
    )]
    NoScans {
        path: PathBuf,
        lidar: String,
        topic: String,
        undecodable: u64,
        topics: String,
    },
    #[error(
        "{path}: no frames of camera `{camera}` on {topics_wanted} ({undecodable} undecodable); the log's topics: {topics}"
    )]
    NoImages {
        path: PathBuf,
        camera: String,
        topics_wanted: String,
        undecodable: u64,
        topics: String,
    },
    #[error(
        "{path}: no interval where every LiDAR sees the board stand still for {min_s} s or more ({details}): hold the board still longer at each pose"
    )]
    NoStill {
        path: PathBuf,
        min_s: f64,
        details: String,
    },
    #[error("{path}: the V-board log truth on {TRUTH_TOPIC} is not valid: {source}")]
    Truth {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
}

/// The scan topic of a rig LiDAR: the rig's `topic`, or `/<lidar>/scan` as `record` and
/// `sim drive` write it.
pub fn scan_topic(rig: &Rig, lidar: &str) -> String {
    rig.lidars
        .iter()
        .find(|l| l.name == lidar)
        .map_or_else(|| format!("/{lidar}/scan"), |l| l.topic())
}

/// The image topics of a rig camera, compressed first: from the rig's `topic`, or
/// `/<camera>/image_raw/compressed` and `/<camera>/image_raw`.
pub fn image_topics(rig: &Rig, camera: &str) -> [String; 2] {
    let topics = rig.cameras.iter().find(|c| c.name == camera).map_or_else(
        || crate::rig::CameraTopics::from_topic(&format!("/{camera}/image_raw")),
        |c| c.topics(),
    );
    [topics.compressed, topics.raw]
}

/// The scans of one LiDAR an interval took.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IntervalScans {
    pub lidar: String,
    /// Scans taken, and the stamps of the first and last.
    pub taken: usize,
    pub first_stamp_s: f64,
    pub last_stamp_s: f64,
    /// Scans of this LiDAR wholly inside the interval (less its edge margins).
    pub available: usize,
}

/// One still interval and what was taken from it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StillInterval {
    /// The session pose it became (`None`: left out, see `skipped`).
    pub pose: Option<usize>,
    pub start_s: f64,
    pub end_s: f64,
    pub duration_s: f64,
    pub scans: Vec<IntervalScans>,
    /// The frame taken (the sharpest inside the interval) and its sharpness (variance of the
    /// Laplacian of the grey image).
    pub frame_stamp_s: Option<f64>,
    pub sharpness: Option<f64>,
    /// Frames inside the interval, and the sharpness of the least sharp of them.
    pub frames: usize,
    pub least_sharpness: Option<f64>,
    /// For a simulated log: the true pose whose still period this interval overlaps.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth_pose: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skipped: Option<String>,
}

/// What was read from the log.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LogSummary {
    pub path: PathBuf,
    pub format: String,
    /// Scans read per LiDAR, and in how many the V was found on its own.
    pub scans: Vec<(String, usize)>,
    pub scans_with_board: Vec<(String, usize)>,
    pub frames: usize,
    pub undecodable: u64,
    /// For a simulated log: the true still periods.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub true_still_periods: Option<usize>,
    pub warnings: Vec<String>,
}

/// Poses taken from a log, ready for [`crate::calib::session::calibrate_poses`].
#[derive(Debug, Clone)]
pub struct LogPoses {
    pub camera: String,
    pub lidars: Vec<String>,
    pub poses: Vec<PoseData>,
    /// The truth, poses renumbered as taken (only for a simulated log).
    pub truth: Option<VBoardTruth>,
    pub intervals: Vec<StillInterval>,
    pub summary: LogSummary,
}

/// One scan's own view of the V: the apex and each wing's unit direction from it.
#[derive(Debug, Clone, Copy)]
struct ScanV {
    apex: Point2<f64>,
    directions: [Vector2<f64>; 2],
}

/// The points of each wing one scan saw (the single-scan detection's inliers).
type WingPoints = [Vec<Point2<f64>>; 2];

struct TrackedScan {
    scan: LaserScan,
    /// Times of its first and last rays.
    span: (f64, f64),
    v: Option<ScanV>,
    wings: Option<WingPoints>,
}

fn ray_span(scan: &LaserScan) -> (f64, f64) {
    let last = scan.stamp + scan.time_increment * scan.ranges.len().saturating_sub(1) as f64;
    (scan.stamp.min(last), scan.stamp.max(last))
}

fn single_scan_v(scan: &LaserScan, board: &VBoard) -> Option<(ScanV, WingPoints)> {
    let cfg = ScanDetectorConfig {
        min_scans: 1,
        ..ScanDetectorConfig::default()
    };
    let d = detect_in_scans(std::slice::from_ref(scan), board, &cfg).ok()?;
    let dir = |w: usize| (d.ends[w] - d.apex).try_normalize(1e-9);
    Some((
        ScanV {
            apex: d.apex,
            directions: [dir(0)?, dir(1)?],
        },
        d.wing_points,
    ))
}

/// The component-wise median of the Vs of `members`: robust to a scan or two that are off.
fn median_v(track: &[TrackedScan], members: &[usize]) -> ScanV {
    let m = |f: &dyn Fn(&ScanV) -> f64| {
        median(
            &members
                .iter()
                .filter_map(|&i| track[i].v.as_ref().map(f))
                .collect::<Vec<_>>(),
        )
        .unwrap_or(0.0)
    };
    let dir = |w: usize| {
        Vector2::new(m(&|v| v.directions[w].x), m(&|v| v.directions[w].y))
            .try_normalize(1e-9)
            .unwrap_or_else(Vector2::x)
    };
    ScanV {
        apex: Point2::new(m(&|v| v.apex.x), m(&|v| v.apex.y)),
        directions: [dir(0), dir(1)],
    }
}

fn close(a: &ScanV, b: &ScanV, apex_tolerance_m: f64, cfg: &LogPosesConfig) -> bool {
    let cos_tol = cfg.direction_tolerance_deg.to_radians().cos();
    (a.apex - b.apex).norm() < apex_tolerance_m
        && (0..2).all(|w| a.directions[w].dot(&b.directions[w]) > cos_tol)
}

/// Time spans where one LiDAR sees the board still: scans whose V lies within the tolerance of
/// the median V of the scans before it in the same stretch (a scan in which the V is not found
/// does not end a stretch unless the gap grows past `max_gap_s`), then trimmed at both ends
/// while the end scan is farther than half the tolerance from the whole stretch's median (the
/// last centimetres of the board being set down or picked up).
fn steady_spans(track: &[TrackedScan], cfg: &LogPosesConfig) -> Vec<(f64, f64)> {
    let mut stretches: Vec<Vec<usize>> = Vec::new();
    let mut current: Vec<usize> = Vec::new();
    for (i, t) in track.iter().enumerate() {
        let Some(v) = t.v else {
            continue;
        };
        let joins = current.last().is_some_and(|&last| {
            t.span.0 - track[last].span.1 <= cfg.max_gap_s
                && close(&v, &median_v(track, &current), cfg.apex_tolerance_m, cfg)
        });
        if !joins && !current.is_empty() {
            stretches.push(std::mem::take(&mut current));
        }
        current.push(i);
    }
    stretches.push(current);
    let mut spans = Vec::new();
    for members in stretches {
        if members.len() < 3 {
            continue;
        }
        let centre = median_v(track, &members);
        let half = 0.5 * cfg.apex_tolerance_m;
        let ok = |i: usize| close(&track[i].v.expect("members have a V"), &centre, half, cfg);
        let (mut a, mut b) = (0, members.len());
        while a < b && !ok(members[a]) {
            a += 1;
        }
        while b > a && !ok(members[b - 1]) {
            b -= 1;
        }
        if b - a >= 3 {
            let (a, b) =
                settled(track, &members[a..b], cfg).map_or((a, b), |(fa, fb)| (a + fa, a + fb));
            spans.push((track[members[a]].span.0, track[members[b - 1]].span.1));
        }
    }
    spans
}

/// The scans of a still stretch (indices into `members`, `start..end`) where the board has
/// settled: each wing's points lie on the wing's line through the middle half of the stretch.
///
/// A single scan's apex scatters by about 5 mm, too much to tell the last millimetres of the
/// board being set down; but the mean offset of a scan's 20-60 points on a wing from a line is
/// good to well under a millimetre, and any move of the board shifts at least one wing's line
/// (the wings are not parallel). So the stretch is trimmed at both ends while a scan's wing
/// lies farther off its line than `settled_tolerance_m` or four times the scatter of the
/// middle half's offsets, whichever is larger. `None` when the middle half is too small to
/// fit the lines.
fn settled(
    track: &[TrackedScan],
    members: &[usize],
    cfg: &LogPosesConfig,
) -> Option<(usize, usize)> {
    let n = members.len();
    let core = &members[n / 4..n - n / 4];
    let wings = |i: usize| track[i].wings.as_ref();
    let mut lines = Vec::with_capacity(2);
    for w in 0..2 {
        let pooled: Vec<Point2<f64>> = core
            .iter()
            .filter_map(|&i| wings(i))
            .flat_map(|ws| ws[w].iter().copied())
            .collect();
        lines.push(Line2::fit(&pooled)?.0);
    }
    // Per scan, the mean signed offset of each wing's points from its line.
    let offset = |i: usize, w: usize| -> Option<f64> {
        let pts = &wings(i)?[w];
        (!pts.is_empty()).then(|| {
            pts.iter().map(|p| lines[w].signed_distance(p)).sum::<f64>() / pts.len() as f64
        })
    };
    let mut tolerance = [cfg.settled_tolerance_m; 2];
    let mut centre = [0.0; 2];
    for w in 0..2 {
        let core_offsets: Vec<f64> = core.iter().filter_map(|&i| offset(i, w)).collect();
        centre[w] = median(&core_offsets)?;
        let deviations: Vec<f64> = core_offsets.iter().map(|o| (o - centre[w]).abs()).collect();
        // 1.4826 MAD: the standard deviation of normal scatter, robust to a stray scan.
        let sigma = 1.4826 * median(&deviations)?;
        tolerance[w] = tolerance[w].max(4.0 * sigma);
    }
    let settled_at = |i: usize| {
        (0..2).all(|w| offset(i, w).is_some_and(|o| (o - centre[w]).abs() <= tolerance[w]))
    };
    let (mut a, mut b) = (0, n);
    while a < b && !settled_at(members[a]) {
        a += 1;
    }
    while b > a && !settled_at(members[b - 1]) {
        b -= 1;
    }
    (b - a >= 3).then_some((a, b))
}

/// Variance of the Laplacian of the grey image, smoothed first by a Gaussian of 1 px so that
/// pixel noise counts little: high for sharp edges, low for blurred ones.
pub fn sharpness(image: &image::RgbImage) -> f64 {
    let grey = imageproc::filter::gaussian_blur_f32(&image::imageops::grayscale(image), 1.0);
    let lap = imageproc::filter::laplacian_filter(&grey);
    let n = lap.as_raw().len().max(1) as f64;
    let mean = lap.as_raw().iter().map(|&v| v as f64).sum::<f64>() / n;
    lap.as_raw()
        .iter()
        .map(|&v| (v as f64 - mean).powi(2))
        .sum::<f64>()
        / n
}

fn topics_list(seen: &BTreeMap<String, String>) -> String {
    if seen.is_empty() {
        return "none".into();
    }
    seen.iter()
        .map(|(t, ty)| format!("{t} ({ty})"))
        .collect::<Vec<_>>()
        .join(", ")
}

fn decode_image(m: &LogMessage, topics: &[String; 2]) -> Option<Result<(f64, ImagePayload), ()>> {
    if m.topic == topics[0] {
        Some(
            decode::<CompressedImageMsg>(m)
                .map(|c| (c.header.stamp.to_secs_f64(), ImagePayload::Compressed(c)))
                .map_err(|_| ()),
        )
    } else if m.topic == topics[1] {
        Some(
            decode::<ImageMsg>(m)
                .map(|i| (i.header.stamp.to_secs_f64(), ImagePayload::Raw(i)))
                .map_err(|_| ()),
        )
    } else {
        None
    }
}

/// Finds the still intervals of the board in `log` and takes one pose from each.
pub fn poses_from_log(
    log: &Path,
    rig: &Rig,
    cfg: &LogPosesConfig,
) -> Result<LogPoses, FromLogError> {
    let board = rig.vboard.as_ref().ok_or(FromLogError::NoBoard)?;
    let camera = rig
        .cameras
        .first()
        .ok_or(FromLogError::NoCamera)?
        .name
        .clone();
    if rig.lidars.is_empty() {
        return Err(FromLogError::NoLidar);
    }
    let lidars: Vec<String> = rig.lidars.iter().map(|l| l.name.clone()).collect();
    let scan_topics: Vec<String> = lidars.iter().map(|l| scan_topic(rig, l)).collect();
    let cam_topics = image_topics(rig, &camera);

    // Pass 1: every scan, the stamp of every frame, the truth.
    let mut reader = LogReader::open(log)?;
    let format = reader.format().to_string();
    let mut tracks: Vec<Vec<TrackedScan>> = (0..lidars.len()).map(|_| Vec::new()).collect();
    let mut undecodable_scans = vec![0u64; lidars.len()];
    let mut frame_stamps: Vec<f64> = Vec::new();
    let mut undecodable_frames = 0u64;
    let mut seen: BTreeMap<String, String> = BTreeMap::new();
    let mut log_truth: Option<VBoardLogTruth> = None;
    while let Some(m) = reader.next_message() {
        if !seen.contains_key(&m.topic) {
            seen.insert(m.topic.clone(), m.type_name.clone());
        }
        if let Some(l) = scan_topics.iter().position(|t| *t == m.topic) {
            match decode_scan(&m) {
                Some(Ok(scan)) => {
                    let found = single_scan_v(&scan, board);
                    tracks[l].push(TrackedScan {
                        span: ray_span(&scan),
                        v: found.as_ref().map(|f| f.0),
                        wings: found.map(|f| f.1),
                        scan,
                    })
                }
                _ => undecodable_scans[l] += 1,
            }
        } else if let Some(image) = decode_image(&m, &cam_topics) {
            match image {
                Ok((stamp, _)) => frame_stamps.push(stamp),
                Err(()) => undecodable_frames += 1,
            }
        } else if m.topic == TRUTH_TOPIC
            && let Some(t) = VBoardLogTruth::parse(&m.data)
        {
            log_truth = Some(t.map_err(|source| FromLogError::Truth {
                path: log.into(),
                source,
            })?);
        }
    }
    let mut warnings: Vec<String> = reader
        .damage()
        .iter()
        .map(|d| {
            format!(
                "damaged at byte {}: {} ({} bytes skipped); what could be read was used",
                d.offset, d.message, d.skipped_bytes
            )
        })
        .collect();
    for (l, name) in lidars.iter().enumerate() {
        if tracks[l].is_empty() {
            return Err(FromLogError::NoScans {
                path: log.into(),
                lidar: name.clone(),
                topic: scan_topics[l].clone(),
                undecodable: undecodable_scans[l],
                topics: topics_list(&seen),
            });
        }
        if undecodable_scans[l] > 0 {
            warnings.push(format!(
                "{} scans on {} could not be decoded and were left out",
                undecodable_scans[l], scan_topics[l]
            ));
        }
        // Log order is normally time order; make sure.
        tracks[l].sort_by(|a, b| a.span.0.total_cmp(&b.span.0));
    }
    if frame_stamps.is_empty() {
        return Err(FromLogError::NoImages {
            path: log.into(),
            camera: camera.clone(),
            topics_wanted: cam_topics.join(" or "),
            undecodable: undecodable_frames,
            topics: topics_list(&seen),
        });
    }
    if undecodable_frames > 0 {
        warnings.push(format!(
            "{undecodable_frames} frames on {} could not be decoded and were left out",
            cam_topics.join(" or ")
        ));
    }

    // Still intervals: where every LiDAR's steady spans overlap.
    let steady: Vec<Vec<(f64, f64)>> = tracks.iter().map(|t| steady_spans(t, cfg)).collect();
    for (l, name) in lidars.iter().enumerate() {
        for t in &tracks[l] {
            log::trace!(
                "{name}: scan {:.3}: {:?}",
                t.span.0,
                t.v.map(|v| (v.apex, v.directions))
            );
        }
        for (a, b) in &steady[l] {
            log::debug!("{name}: steady {a:.3}-{b:.3} s");
        }
    }
    let mut spans: Vec<(f64, f64)> = steady[0].clone();
    for other in &steady[1..] {
        let mut next = Vec::new();
        for &(a, b) in &spans {
            for &(c, d) in other {
                let (s, e) = (a.max(c), b.min(d));
                if e > s {
                    next.push((s, e));
                }
            }
        }
        spans = next;
    }
    spans.sort_by(|x, y| x.0.total_cmp(&y.0));
    // A stand that one LiDAR's missed scans cut in two is one pose: merge neighbours a short
    // gap apart where every LiDAR sees the same V on both sides.
    let median_in = |l: usize, (a, b): (f64, f64)| {
        let members: Vec<usize> = (0..tracks[l].len())
            .filter(|&i| {
                tracks[l][i].v.is_some() && tracks[l][i].span.0 >= a && tracks[l][i].span.1 <= b
            })
            .collect();
        (!members.is_empty()).then(|| median_v(&tracks[l], &members))
    };
    // A longer gap is bridged too when the board demonstrably stayed put across it: some
    // LiDAR saw the V all through the gap (no run without it longer than `max_gap_s`) and
    // every V any LiDAR found in the gap is where it stood before. (A single-scan detector
    // can miss the V in several scans in a row on one LiDAR while the other sees it steady.)
    let stayed_put = |l: usize, (a, b): (f64, f64), centre: &ScanV| {
        let in_gap: Vec<&TrackedScan> = tracks[l]
            .iter()
            .filter(|t| t.v.is_some() && t.span.1 > a && t.span.0 < b)
            .collect();
        let all_close = in_gap.iter().all(|t| {
            close(
                t.v.as_ref().expect("filtered on a V"),
                centre,
                cfg.apex_tolerance_m,
                cfg,
            )
        });
        let mut seen_to = a;
        let mut seen_throughout = true;
        for t in &in_gap {
            seen_throughout &= t.span.0 - seen_to <= cfg.max_gap_s;
            seen_to = seen_to.max(t.span.1);
        }
        seen_throughout &= b - seen_to <= cfg.max_gap_s;
        (all_close, seen_throughout)
    };
    let mut merged: Vec<(f64, f64)> = Vec::new();
    for span in spans {
        if let Some(last) = merged.last_mut()
            && let Some(centres) = (0..lidars.len())
                .map(|l| match (median_in(l, *last), median_in(l, span)) {
                    (Some(x), Some(y)) if close(&x, &y, cfg.apex_tolerance_m, cfg) => Some(x),
                    _ => None,
                })
                .collect::<Option<Vec<ScanV>>>()
            && (span.0 - last.1 <= cfg.max_gap_s || {
                let gap = (last.1, span.0);
                let seen: Vec<(bool, bool)> = (0..lidars.len())
                    .map(|l| stayed_put(l, gap, &centres[l]))
                    .collect();
                seen.iter().all(|s| s.0) && seen.iter().any(|s| s.1)
            })
        {
            last.1 = last.1.max(span.1);
            continue;
        }
        merged.push(span);
    }
    let mut spans = merged;
    spans.retain(|(a, b)| b - a >= cfg.min_still_s);
    let with_board: Vec<(String, usize)> = lidars
        .iter()
        .zip(&tracks)
        .map(|(n, t)| (n.clone(), t.iter().filter(|s| s.v.is_some()).count()))
        .collect();
    if spans.is_empty() {
        return Err(FromLogError::NoStill {
            path: log.into(),
            min_s: cfg.min_still_s,
            details: lidars
                .iter()
                .enumerate()
                .map(|(l, n)| {
                    format!(
                        "{n}: the V found in {} of {} scans, {} steady stretches",
                        with_board[l].1,
                        tracks[l].len(),
                        steady[l].len()
                    )
                })
                .collect::<Vec<_>>()
                .join("; "),
        });
    }

    // Scans per interval: steady, wholly inside, nearest the middle.
    let mut intervals = Vec::new();
    let mut taken_scans: Vec<BTreeMap<String, Vec<LaserScan>>> = Vec::new();
    for &(start, end) in &spans {
        let middle = 0.5 * (start + end);
        let mut per_lidar = BTreeMap::new();
        let mut reports = Vec::new();
        for (l, name) in lidars.iter().enumerate() {
            let (from, to) = (start + cfg.edge_margin_s, end - cfg.edge_margin_s);
            let mut inside: Vec<usize> = (0..tracks[l].len())
                .filter(|&i| tracks[l][i].span.0 >= from && tracks[l][i].span.1 <= to)
                .collect();
            let available = inside.len();
            let mid = |i: &usize| {
                let s = tracks[l][*i].span;
                (0.5 * (s.0 + s.1) - middle).abs()
            };
            inside.sort_by(|a, b| mid(a).total_cmp(&mid(b)));
            inside.truncate(cfg.scans_per_pose);
            inside.sort();
            let scans: Vec<LaserScan> = inside.iter().map(|&i| tracks[l][i].scan.clone()).collect();
            reports.push(IntervalScans {
                lidar: name.clone(),
                taken: scans.len(),
                first_stamp_s: scans.first().map_or(f64::NAN, |s| s.stamp),
                last_stamp_s: scans.last().map_or(f64::NAN, |s| s.stamp),
                available,
            });
            per_lidar.insert(name.clone(), scans);
        }
        let truth_pose = log_truth.as_ref().and_then(|t| {
            t.still
                .iter()
                .find(|s| s.start_s.max(start) < s.end_s.min(end))
                .map(|s| s.pose)
        });
        let skipped = reports
            .iter()
            .find(|r| r.taken == 0)
            .map(|r| format!("no scan of {} lies wholly inside the interval", r.lidar));
        intervals.push(StillInterval {
            pose: None,
            start_s: start,
            end_s: end,
            duration_s: end - start,
            scans: reports,
            frame_stamp_s: None,
            sharpness: None,
            frames: 0,
            least_sharpness: None,
            truth_pose,
            skipped,
        });
        taken_scans.push(per_lidar);
    }

    // Pass 2: the sharpest frame of each interval.
    let mut best: Vec<Option<(f64, f64, image::RgbImage, bool)>> = vec![None; intervals.len()];
    let mut reader = LogReader::open(log)?;
    while let Some(m) = reader.next_message() {
        let Some(Ok((stamp, payload))) = decode_image(&m, &cam_topics) else {
            continue;
        };
        let Some(k) = intervals
            .iter()
            .position(|iv| stamp >= iv.start_s && stamp <= iv.end_s)
        else {
            continue;
        };
        // The frame is taken from the middle half of the interval (any frame of it when the
        // middle has none): near its ends the board may still be settling by a few
        // millimetres, which blurs too little to lose on sharpness.
        let iv = &intervals[k];
        let quarter = 0.25 * iv.duration_s;
        let middle = stamp >= iv.start_s + quarter && stamp <= iv.end_s - quarter;
        let image = match payload.decode() {
            Ok(i) => i,
            Err(e) => {
                warnings.push(format!(
                    "frame at {stamp:.3} s on {} cannot be decoded ({e}); left out",
                    m.topic
                ));
                continue;
            }
        };
        let s = sharpness(&image);
        let iv = &mut intervals[k];
        iv.frames += 1;
        iv.least_sharpness = Some(iv.least_sharpness.map_or(s, |x: f64| x.min(s)));
        // (middle, sharpness): a frame of the middle half beats any other.
        let better = best[k].as_ref().is_none_or(|b| (middle, s) > (b.3, b.1));
        if better {
            best[k] = Some((stamp, s, image, middle));
        }
    }

    let mut poses = Vec::new();
    let mut truth_poses = Vec::new();
    for (k, (iv, scans)) in intervals.iter_mut().zip(taken_scans).enumerate() {
        if iv.skipped.is_some() {
            continue;
        }
        let Some((stamp, s, image, _)) = best[k].take() else {
            iv.skipped = Some("no camera frame inside the interval".into());
            continue;
        };
        let index = poses.len();
        iv.pose = Some(index);
        iv.frame_stamp_s = Some(stamp);
        iv.sharpness = Some(s);
        if let (Some(p), Some(t)) = (iv.truth_pose, &log_truth)
            && let Some(bp) = t.session.poses.iter().find(|b| b.index == p)
        {
            truth_poses.push(BoardPoseTruth {
                index,
                base_from_board: bp.base_from_board,
            });
        }
        poses.push(PoseData {
            index,
            image,
            scans,
        });
    }
    let truth = log_truth.as_ref().map(|t| VBoardTruth {
        poses: truth_poses,
        ..t.session.clone()
    });
    Ok(LogPoses {
        camera,
        lidars: lidars.clone(),
        poses,
        truth,
        intervals,
        summary: LogSummary {
            path: log.into(),
            format,
            scans: lidars
                .iter()
                .zip(&tracks)
                .map(|(n, t)| (n.clone(), t.len()))
                .collect(),
            scans_with_board: with_board,
            frames: frame_stamps.len(),
            undecodable: undecodable_frames + undecodable_scans.iter().sum::<u64>(),
            true_still_periods: log_truth.as_ref().map(|t| t.still.len()),
            warnings,
        },
    })
}
