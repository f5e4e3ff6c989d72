//! The whole map job over a log, streaming: messages in file order into the pairing, each
//! paired frame through the contour detector and the frame geometry, the results into the
//! voxel map and the object tracker; at the end, the objects' outlines from all their hits and,
//! when the log carries the truth, the errors.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::{Point2, Vector2};
use serde::Serialize;

use crate::contour::detect::{ContourDetector, DetectedObject};
use crate::log::mcap_log::{Damage, LogError, LogMessage};
use crate::log::msgs::{CompressedImageMsg, ImageMsg, OdometryMsg, TfMessage};
use crate::log::reader::{LogReader, MessageSource, decode, decode_scan};
use crate::map::footprint::{FootprintGrid, fit_outline};
use crate::map::frame::{EdgeMap, FrameConfig, MapRig, place_scan, process_frame};
use crate::map::fuse::{ObjectTracker, TrackerConfig, VoxelGrid};
use crate::map::pairing::{
    ImagePayload, OdomSample, PairedFrame, Pairer, PairingConfig, PairingCounts,
};
use crate::map::truth::{DriveTruth, TruthEvaluation, TruthFrame, evaluate};
use crate::map::{MapObject, MapPoint, PathPose, PointSource};
use crate::rig::Rig;

/// Errors that stop the map.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error(transparent)]
    Log(#[from] LogError),
    #[error("{path}: nothing could be mapped: {reason}. The log has: {topics}")]
    NothingMapped {
        path: PathBuf,
        reason: String,
        topics: String,
    },
    #[error("contour detector: {0}")]
    Contour(#[from] crate::contour::detect::ContourError),
}

/// Settings of the map job.
#[derive(Debug, Clone)]
pub struct MapConfig {
    pub pairing: PairingConfig,
    pub frame: FrameConfig,
    /// Voxel side of the merged point map, metres.
    pub voxel_m: f64,
    /// An object must be seen in this many frames to be kept.
    pub min_frames: usize,
    /// Odometry topic (`nav_msgs/msg/Odometry`) instead of the rig's (its base's
    /// `odom_topic`, default `/odom`); without it in the log, `/tf` (odom to base_link)
    /// stands in.
    pub odom_topic: Option<String>,
    /// Stop after this many frames (a quick look at a long log).
    pub max_frames: Option<usize>,
    /// Write every `n`-th frame with its contours and projected hits into this folder.
    pub frames_dir: Option<(PathBuf, usize)>,
}

impl Default for MapConfig {
    fn default() -> Self {
        MapConfig {
            pairing: PairingConfig::default(),
            frame: FrameConfig::default(),
            voxel_m: 0.02,
            min_frames: 3,
            odom_topic: None,
            max_frames: None,
            frames_dir: None,
        }
    }
}

/// Milliseconds spent per stage, summed over the frames.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StageTimes {
    pub read_ms: f64,
    pub decode_ms: f64,
    pub contour_ms: f64,
    pub geometry_ms: f64,
    pub fusion_ms: f64,
}

/// Topic, type and count of one topic of the log.
#[derive(Debug, Clone, Serialize)]
pub struct TopicCount {
    pub topic: String,
    #[serde(rename = "type")]
    pub type_name: String,
    pub count: u64,
}

/// What the map job found and counted.
#[derive(Debug, Clone, Serialize)]
pub struct MapReport {
    pub log: PathBuf,
    pub format: &'static str,
    /// Frames mapped.
    pub frames: u64,
    /// Camera frames that could not be mapped (no odometry, no scan, undecodable image, or
    /// a failed detection).
    pub frames_skipped: u64,
    pub pairing: PairingCounts,
    /// Camera frames whose image could not be decoded (or was not the rig camera's size);
    /// they are not counted as unpaired.
    pub images_undecodable: u64,
    /// The same frames by reason (see [`crate::image_decode::ImageDecodeError::reason`], plus
    /// `wrong_size`).
    pub undecodable_reasons: BTreeMap<String, UndecodableReason>,
    pub messages_undecodable: u64,
    pub objects: Vec<MapObject>,
    pub lidar_points: usize,
    pub virtual_points: usize,
    pub contours: u64,
    pub contours_unplaced: u64,
    pub topics: Vec<TopicCount>,
    /// Needed topics the log lacks.
    pub missing_topics: Vec<String>,
    pub damage: Vec<Damage>,
    pub times: StageTimes,
    pub seconds: f64,
    pub truth: Option<TruthEvaluation>,
}

/// Camera frames that could not be decoded for one reason.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UndecodableReason {
    pub count: u64,
    /// The first such frame's topic, stamp and error.
    pub first_error: String,
}

/// The map itself.
pub struct MapResult {
    pub report: MapReport,
    pub points: Vec<MapPoint>,
    pub path: Vec<PathPose>,
    pub truth_objects: Vec<crate::sim::drive::SimObject>,
}

/// How far the job has got, for progress bars.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub bytes: u64,
    pub total_bytes: u64,
    pub frames: u64,
}

/// Given contours of a frame: the outlines and, optionally, the detector's thinned outline
/// pixels (see [`crate::contour::detect::Detection`]).
pub type GivenContours = (Vec<DetectedObject>, Option<image::GrayImage>);

/// Where the contours come from: the CNN, or (for benchmarks and tests of the rest) a given
/// function of the frame index and image.
pub enum ContourSource<'a> {
    Cnn(&'a ContourDetector),
    Given(&'a dyn Fn(usize, &image::RgbImage) -> GivenContours),
}

struct Topics {
    scans: Vec<String>,
    compressed: String,
    raw: String,
    odom: String,
}

/// Builds the map of a log.
pub fn build_map(
    rig: &Rig,
    rig_path: &Path,
    log_path: &Path,
    contours: &ContourSource,
    config: &MapConfig,
    progress: &mut dyn FnMut(Progress),
) -> Result<MapResult, MapError> {
    let mut reader = LogReader::open(log_path)?;
    build_map_from(
        rig,
        rig_path,
        log_path,
        &mut reader,
        contours,
        config,
        progress,
    )
}

/// [`build_map`] over any message source (a live run hands over what it records); `log_path`
/// names the source in the report and in errors.
pub fn build_map_from(
    rig: &Rig,
    rig_path: &Path,
    log_path: &Path,
    reader: &mut dyn MessageSource,
    contours: &ContourSource,
    config: &MapConfig,
    progress: &mut dyn FnMut(Progress),
) -> Result<MapResult, MapError> {
    let started = Instant::now();
    let map_rig = MapRig::from_rig(rig, &rig_path.display().to_string()).map_err(|e| {
        MapError::NothingMapped {
            path: rig_path.to_path_buf(),
            reason: e.to_string(),
            topics: "(not read)".into(),
        }
    })?;
    // The rig names the topics (or defaults them); MapRig came from the same rig, so its
    // sensors are there.
    let camera_topics = rig
        .cameras
        .iter()
        .find(|c| c.name == map_rig.camera_name)
        .map(|c| c.topics())
        .expect("MapRig's camera is the rig's");
    let topics = Topics {
        scans: map_rig
            .lidars
            .iter()
            .map(|l| {
                rig.lidars
                    .iter()
                    .find(|s| s.name == l.name)
                    .map(|s| s.topic())
                    .expect("MapRig's LiDARs are the rig's")
            })
            .collect(),
        compressed: camera_topics.compressed,
        raw: camera_topics.raw,
        odom: config
            .odom_topic
            .clone()
            .unwrap_or_else(|| rig.odom_topic()),
    };
    let noise: Vec<f64> = map_rig
        .lidars
        .iter()
        .map(|l| {
            rig.lidars
                .iter()
                .find(|s| s.name == l.name)
                .map_or(0.005, |s| s.model.spec().typical_noise.sigma_m(2.0))
        })
        .collect();
    let mut state = State {
        pairer: Pairer::new(map_rig.lidars.len(), config.pairing.clone()),
        voxels: VoxelGrid::new(config.voxel_m),
        tracker: ObjectTracker::new(TrackerConfig::default()),
        footprints: FootprintGrid::new(0.01),
        path: Vec::new(),
        truth_frames: Vec::new(),
        truth: None,
        seen: BTreeMap::new(),
        times: StageTimes::default(),
        image_size: (map_rig.width, map_rig.height),
        undecodable: BTreeMap::new(),
        messages_undecodable: 0,
        frames_failed: 0,
        frames_beyond_max: 0,
        detector_failures: None,
        contours: 0,
        contours_unplaced: 0,
        odom_from_topic: false,
    };
    let mut frames_out: Vec<PairedFrame> = Vec::new();
    let mut last_progress = Instant::now();
    let mut read_started = Instant::now();
    while let Some(msg) = reader.next_message() {
        state.times.read_ms += read_started.elapsed().as_secs_f64() * 1e3;
        let e = state
            .seen
            .entry(msg.topic.clone())
            .or_insert_with(|| (msg.type_name.clone(), 0));
        e.1 += 1;
        state.route(&msg, &topics, &mut frames_out);
        for frame in frames_out.drain(..) {
            if config.max_frames.is_some_and(|m| frame.index >= m) {
                state.frames_beyond_max += 1;
                continue;
            }
            state.map_frame(&map_rig, config, contours, &noise, frame);
        }
        if last_progress.elapsed().as_millis() >= 100 {
            let (bytes, total_bytes) = reader.progress();
            progress(Progress {
                bytes,
                total_bytes,
                frames: state.pairer.counts.frames,
            });
            last_progress = Instant::now();
        }
        if config
            .max_frames
            .is_some_and(|m| state.pairer.counts.frames as usize >= m)
        {
            break;
        }
        read_started = Instant::now();
    }
    state.pairer.finish_into(&mut frames_out);
    for frame in frames_out.drain(..) {
        if config.max_frames.is_some_and(|m| frame.index >= m) {
            state.frames_beyond_max += 1;
            continue;
        }
        state.map_frame(&map_rig, config, contours, &noise, frame);
    }
    let (bytes, total_bytes) = reader.progress();
    progress(Progress {
        bytes,
        total_bytes,
        frames: state.pairer.counts.frames,
    });

    let topics_list: Vec<TopicCount> = state
        .seen
        .iter()
        .map(|(t, (ty, n))| TopicCount {
            topic: t.clone(),
            type_name: ty.clone(),
            count: *n,
        })
        .collect();
    let has = |t: &str| state.seen.contains_key(t);
    let mut missing: Vec<String> = topics.scans.iter().filter(|t| !has(t)).cloned().collect();
    if !has(&topics.compressed) && !has(&topics.raw) {
        missing.push(format!("{} (or {})", topics.compressed, topics.raw));
    }
    if !has(&topics.odom) && !has("/tf") {
        missing.push(format!("{} (or /tf)", topics.odom));
    }
    // Frames paired past --max-frames were not mapped: they count as neither mapped nor failed.
    let mapped = state.pairer.counts.frames - state.frames_failed - state.frames_beyond_max;
    let images_undecodable: u64 = state.undecodable.values().map(|r| r.count).sum();
    if mapped == 0 {
        // A topic of the expected name but another type (`--odom-topic /tf`) is its own cause.
        let wrong_type = state.seen.get(&topics.odom).and_then(|(ty, _)| {
            (!ty.ends_with("Odometry")).then(|| {
                let hint = if ty.contains("TFMessage") {
                    " (leave --odom-topic out: /tf is read when the log has no odometry topic)"
                } else {
                    ""
                };
                format!(
                    "the odometry topic {} is of type {ty}, not nav_msgs/msg/Odometry{hint}",
                    topics.odom
                )
            })
        });
        let reason = if let Some(wrong) = wrong_type {
            wrong
        } else if let Some((count, first)) = &state.detector_failures {
            format!(
                "the contour detector failed on {count} of {} paired camera frames, first: {first}",
                state.pairer.counts.frames - state.frames_beyond_max
            )
        } else if images_undecodable > 0 {
            let why: Vec<String> = state
                .undecodable
                .iter()
                .map(|(reason, r)| format!("{} {reason}, first: {}", r.count, r.first_error))
                .collect();
            let of = state.pairer.counts.images;
            if images_undecodable == of {
                format!(
                    "no camera frame could be decoded ({images_undecodable} of {of}: {})",
                    why.join("; ")
                )
            } else {
                format!(
                    "{images_undecodable} of {of} camera frames could not be decoded ({}), and the others could not be paired with odometry and a scan ({} without odometry, {} without a scan within {} s)",
                    why.join("; "),
                    state.pairer.counts.frames_without_odometry,
                    state.pairer.counts.frames_without_scans,
                    config.pairing.max_scan_gap_s
                )
            }
        } else if missing.is_empty() {
            format!(
                "no camera frame could be paired with odometry and a scan ({} images, {} without odometry, {} without a scan within {} s)",
                state.pairer.counts.images,
                state.pairer.counts.frames_without_odometry,
                state.pairer.counts.frames_without_scans,
                config.pairing.max_scan_gap_s
            )
        } else {
            format!("it lacks {}", missing.join(", "))
        };
        return Err(MapError::NothingMapped {
            path: log_path.to_path_buf(),
            reason,
            topics: topics_list
                .iter()
                .map(|t| format!("{} ({}, {})", t.topic, t.type_name, t.count))
                .collect::<Vec<_>>()
                .join(", "),
        });
    }

    let t_fuse = Instant::now();
    let mut objects = state.tracker.finish(config.min_frames);
    refine_outlines(&mut objects, &state.footprints);
    let mut points = state.voxels.points();
    // Virtual points of observations that never became an object (seen too rarely), or that
    // stand beyond an object's footprint or above its height, are dropped: each virtual point
    // must belong to an object of the map.
    points.retain(|p| p.source == PointSource::Lidar || belongs_to_an_object(p, &objects));
    state.times.fusion_ms += t_fuse.elapsed().as_secs_f64() * 1e3;
    let truth_eval = match (&state.truth, map_rig.camera.as_ref()) {
        (Some(truth), Some(camera)) if !state.truth_frames.is_empty() => {
            let base_from_camera = rig.cameras[0].base_from_camera();
            Some(evaluate(
                truth,
                &state.truth_frames,
                &objects,
                camera,
                &base_from_camera,
                config.min_frames,
            ))
        }
        _ => None,
    };
    let counts = state.pairer.counts.clone();
    let report = MapReport {
        log: log_path.to_path_buf(),
        format: reader.format(),
        frames: mapped,
        frames_skipped: counts.images - mapped,
        images_undecodable,
        undecodable_reasons: state.undecodable,
        messages_undecodable: state.messages_undecodable,
        pairing: counts,
        lidar_points: points
            .iter()
            .filter(|p| p.source == PointSource::Lidar)
            .count(),
        virtual_points: points
            .iter()
            .filter(|p| p.source == PointSource::Virtual)
            .count(),
        objects,
        contours: state.contours,
        contours_unplaced: state.contours_unplaced,
        topics: topics_list,
        missing_topics: missing,
        damage: reader.damage(),
        times: state.times,
        seconds: started.elapsed().as_secs_f64(),
        truth: truth_eval,
    };
    Ok(MapResult {
        report,
        points,
        path: state.path,
        truth_objects: state.truth.map(|t| t.objects).unwrap_or_default(),
    })
}

fn belongs_to_an_object(p: &MapPoint, objects: &[MapObject]) -> bool {
    objects.iter().any(|o| {
        let reach = 0.5 * o.width_m.max(o.depth_m.unwrap_or(0.0)) * std::f64::consts::SQRT_2 + 0.1;
        let d =
            ((p.xyz[0] - o.position_m[0]).powi(2) + (p.xyz[1] - o.position_m[1]).powi(2)).sqrt();
        let top = o
            .height_ray_m
            .or(o.height_m)
            .map_or(f64::INFINITY, |h| h * 1.1 + 0.05);
        d <= reach && p.xyz[2] <= top
    })
}

/// Each object's position, size and orientation from the outline of all its hits (the robot
/// passing an object sees its front, its side and its back), where there are enough of them.
fn refine_outlines(objects: &mut [MapObject], footprints: &FootprintGrid) {
    for o in objects.iter_mut() {
        let radius = (0.75 * o.width_m).max(0.3);
        let pts = footprints.cluster_near(o.position_m, radius, 0.04);
        let Some(outline) = fit_outline(&pts) else {
            continue;
        };
        if outline.points < 10
            || (outline.centre - Point2::new(o.position_m[0], o.position_m[1])).norm() > radius
        {
            continue;
        }
        o.position_m = [outline.centre.x, outline.centre.y];
        o.width_m = outline.sides.0;
        o.depth_m = Some(outline.sides.1);
        if !outline.round {
            // Keep the fused face direction's sense, snapped to the outline's long side.
            let n = Vector2::new(o.yaw_rad.cos(), o.yaw_rad.sin());
            let m = Vector2::new(outline.yaw_rad.cos(), outline.yaw_rad.sin());
            o.yaw_rad = if n.dot(&m) >= 0.0 {
                outline.yaw_rad
            } else {
                outline.yaw_rad - std::f64::consts::PI
            };
        }
    }
}

struct State {
    pairer: Pairer,
    voxels: VoxelGrid,
    tracker: ObjectTracker,
    footprints: FootprintGrid,
    path: Vec<PathPose>,
    truth_frames: Vec<TruthFrame>,
    truth: Option<DriveTruth>,
    seen: BTreeMap<String, (String, u64)>,
    times: StageTimes,
    /// The rig camera's width and height: frames of another size are not mapped.
    image_size: (u32, u32),
    undecodable: BTreeMap<String, UndecodableReason>,
    messages_undecodable: u64,
    frames_failed: u64,
    /// Frames paired past `max_frames`, not mapped.
    frames_beyond_max: u64,
    /// Frames the contour detector failed on, and the first error.
    detector_failures: Option<(u64, String)>,
    contours: u64,
    contours_unplaced: u64,
    odom_from_topic: bool,
}

impl State {
    fn route(&mut self, msg: &LogMessage, topics: &Topics, out: &mut Vec<PairedFrame>) {
        if let Some(l) = topics.scans.iter().position(|t| *t == msg.topic) {
            match decode_scan(msg) {
                Some(Ok(scan)) => self.pairer.push_scan(l, scan, out),
                _ => self.messages_undecodable += 1,
            }
        } else if msg.topic == topics.compressed {
            match decode::<CompressedImageMsg>(msg) {
                Ok(m) => self.push_image(&msg.topic, ImagePayload::Compressed(m), out),
                Err(_) => self.messages_undecodable += 1,
            }
        } else if msg.topic == topics.raw {
            match decode::<ImageMsg>(msg) {
                Ok(m) => self.push_image(&msg.topic, ImagePayload::Raw(m), out),
                Err(_) => self.messages_undecodable += 1,
            }
        } else if msg.topic == topics.odom {
            match decode::<OdometryMsg>(msg) {
                Ok(m) => {
                    self.odom_from_topic = true;
                    let pose = crate::log::convert::pose_from_msg(&m.pose.pose);
                    self.pairer.push_odometry(
                        OdomSample::from_pose(m.header.stamp.to_secs_f64(), &pose),
                        out,
                    );
                }
                Err(_) => self.messages_undecodable += 1,
            }
        } else if msg.topic == "/tf" && !self.odom_from_topic {
            match decode::<TfMessage>(msg) {
                Ok(m) => {
                    for t in m.transforms.iter().filter(|t| {
                        t.child_frame_id == crate::log::convert::BASE_FRAME
                            && (t.header.frame_id == "odom" || t.header.frame_id == "map")
                    }) {
                        let pose = crate::log::convert::pose_from_msg(&crate::log::msgs::PoseMsg {
                            position: t.transform.translation,
                            orientation: t.transform.rotation,
                        });
                        self.pairer.push_odometry(
                            OdomSample::from_pose(t.header.stamp.to_secs_f64(), &pose),
                            out,
                        );
                    }
                }
                Err(_) => self.messages_undecodable += 1,
            }
        }
        if msg.topic == "/sim/ground_truth/odom" {
            if let Ok(m) = decode::<OdometryMsg>(msg) {
                let pose = crate::log::convert::pose_from_msg(&m.pose.pose);
                self.pairer
                    .push_truth(OdomSample::from_pose(m.header.stamp.to_secs_f64(), &pose));
            }
        } else if msg.topic == "/sim/truth" {
            match DriveTruth::parse(&msg.data) {
                Ok(t) => self.truth = Some(t),
                Err(_) => self.messages_undecodable += 1,
            }
        }
    }

    /// Checks a camera frame (format, encoding, headers, size) before it is paired: a frame
    /// that cannot be decoded is counted under its reason, never as unpaired.
    fn push_image(&mut self, topic: &str, image: ImagePayload, out: &mut Vec<PairedFrame>) {
        let stamp = match &image {
            ImagePayload::Compressed(m) => m.header.stamp.to_secs_f64(),
            ImagePayload::Raw(m) => m.header.stamp.to_secs_f64(),
        };
        let t0 = Instant::now();
        let checked = image.check();
        self.times.decode_ms += t0.elapsed().as_secs_f64() * 1e3;
        match checked {
            Ok(size) if size == self.image_size => self.pairer.push_image(stamp, image, out),
            Ok((w, h)) => {
                self.pairer.count_image_not_paired();
                self.note_undecodable(
                    topic,
                    stamp,
                    "wrong_size",
                    format!(
                        "the frame is {w}x{h}, the rig's camera is {}x{}",
                        self.image_size.0, self.image_size.1
                    ),
                );
            }
            Err(e) => {
                self.pairer.count_image_not_paired();
                self.note_undecodable(topic, stamp, e.reason(), e.to_string());
            }
        }
    }

    fn note_undecodable(&mut self, topic: &str, stamp: f64, reason: &str, error: String) {
        let r = self
            .undecodable
            .entry(reason.to_string())
            .or_insert_with(|| UndecodableReason {
                count: 0,
                first_error: format!("{topic} at {stamp:.3} s: {error}"),
            });
        r.count += 1;
    }

    fn map_frame(
        &mut self,
        rig: &MapRig,
        config: &MapConfig,
        contours: &ContourSource,
        noise: &[f64],
        frame: PairedFrame,
    ) {
        let t0 = Instant::now();
        let topic = match &frame.image {
            ImagePayload::Compressed(_) => "compressed camera frame",
            ImagePayload::Raw(_) => "raw camera frame",
        };
        // The headers passed `push_image`; the pixel data can still be corrupt.
        let image = match frame.image.decode() {
            Ok(i) if (i.width(), i.height()) == (rig.width, rig.height) => i,
            Ok(i) => {
                let error = format!(
                    "the frame decodes to {}x{}, the rig's camera is {}x{}",
                    i.width(),
                    i.height(),
                    rig.width,
                    rig.height
                );
                self.note_undecodable(topic, frame.stamp_s, "wrong_size", error);
                self.frames_failed += 1;
                return;
            }
            Err(e) => {
                self.note_undecodable(topic, frame.stamp_s, e.reason(), e.to_string());
                self.frames_failed += 1;
                return;
            }
        };
        let t1 = Instant::now();
        let (detected, edge_image) = match contours {
            ContourSource::Cnn(d) => match d.detect(&image) {
                Ok(d) => (d.objects, Some(d.edges)),
                Err(e) => {
                    let failures = self
                        .detector_failures
                        .get_or_insert_with(|| (0, format!("at {:.3} s: {e}", frame.stamp_s)));
                    failures.0 += 1;
                    self.frames_failed += 1;
                    return;
                }
            },
            ContourSource::Given(f) => f(frame.index, &image),
        };
        let edge_map = edge_image.as_ref().map(|e| EdgeMap {
            edges: e,
            scale: (
                image.width() as f64 / e.width() as f64,
                image.height() as f64 / e.height() as f64,
            ),
        });
        let t2 = Instant::now();
        let cfg = &config.pairing;
        let pose_at = |t: f64| frame.odometry.at(t, cfg).map(|s| s.pose());
        let Some(at_image) = frame.odometry.at(frame.stamp_s, cfg) else {
            self.frames_failed += 1;
            return;
        };
        let placed: Vec<_> = frame
            .scans
            .iter()
            .zip(&rig.lidars)
            .map(|(s, l)| {
                s.as_ref()
                    .map(|s| place_scan(s, l, &pose_at, frame.stamp_s))
            })
            .collect();
        let noise_m = noise.first().copied().unwrap_or(0.005);
        let result = process_frame(
            rig,
            &config.frame,
            frame.index,
            frame.stamp_s,
            &image,
            &detected,
            edge_map.as_ref(),
            &placed,
            &at_image.pose(),
            noise_m,
        );
        let t3 = Instant::now();
        if let Some((dir, every)) = &config.frames_dir
            && frame.index.is_multiple_of((*every).max(1))
        {
            let hits: Vec<Vec<nalgebra::Point2<f64>>> = placed
                .iter()
                .map(|s| {
                    s.iter()
                        .flat_map(|s| s.points.iter())
                        .filter_map(|p| p.pixel.map(|px| rig.raw_from_geometry(&px)))
                        .collect()
                })
                .collect();
            let polys: Vec<Vec<[f32; 2]>> = detected.iter().map(|d| d.polygon.clone()).collect();
            let objects: Vec<(usize, String)> = result
                .objects
                .iter()
                .map(|o| (o.contour, String::new()))
                .collect();
            let img = crate::overlay::draw_map_frame(
                &image,
                &polys,
                &objects,
                &hits,
                edge_image.as_ref(),
            );
            let _ = std::fs::create_dir_all(dir);
            let _ = img.save(dir.join(format!("frame_{:05}.png", frame.index)));
        }
        self.contours += detected.len() as u64;
        self.contours_unplaced += result.contours_unplaced as u64;
        for p in &result.lidar_points {
            self.voxels.insert(p);
        }
        let observations: Vec<_> = result
            .objects
            .iter()
            .map(|o| o.observation.clone())
            .collect();
        self.tracker.observe_frame(&observations);
        for o in &result.objects {
            for p in &o.virtual_points {
                self.voxels.insert(p);
            }
        }
        // Every LiDAR hit: an object's outline is seen long after the camera lost it (the
        // LiDARs see all round), and the outline fit at the end takes the cluster around each
        // object. Upright objects have one outline at every height; a higher LiDAR adds the
        // faces the lower one saw at grazing angles only (a cone's tip is too thin for it).
        for p in &result.lidar_points {
            self.footprints.insert([p.xyz[0], p.xyz[1]]);
        }
        let keep = self.path.last().is_none_or(|last| {
            let d = ((at_image.x - last.x).powi(2) + (at_image.y - last.y).powi(2)).sqrt();
            d > 0.05 || (at_image.yaw - last.yaw).abs() > 0.05 || frame.stamp_s - last.stamp_s > 5.0
        });
        if keep {
            self.path.push(PathPose {
                stamp_s: frame.stamp_s,
                x: at_image.x,
                y: at_image.y,
                yaw: at_image.yaw,
            });
        }
        if let Some(truth) = frame.truth.at(frame.stamp_s, cfg) {
            self.truth_frames.push(TruthFrame {
                odom: at_image,
                truth,
            });
        }
        let t4 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        self.times.decode_ms += ms(t0, t1);
        self.times.contour_ms += ms(t1, t2);
        self.times.geometry_ms += ms(t2, t3);
        self.times.fusion_ms += ms(t3, t4);
    }
}
