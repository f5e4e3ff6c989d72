//! The shots of `calibrate checkerboard --log LOG --at T1,T2,...`: for each time, the 3D
//! LiDAR's `PointCloud2` nearest it (or, with a window, every cloud stamped in it, merged) and
//! the camera frame nearest it, from any log lidarcam reads (MCAP, rosbag2, ROS 1 bags).
//!
//! Times are read on the sensors' clock (header stamps). A time before the log's start (as
//! `lidarcam log info` prints it) counts from the start, as `rosbag play -s` and
//! `ros2 bag play --start-offset` count, so `--at 12.5` means 12.5 s into a log recorded on a
//! robot's Unix clock and 12.5 s on a simulator's clock that starts at zero.
//!
//! Two passes over the log: the first reads every cloud's and frame's stamp, the second
//! decodes only the chosen ones, so memory holds the shots, never the whole log.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use crate::calib::from_log::image_topics;
use crate::log::convert::cloud_from_msg;
use crate::log::mcap_log::{LogError, LogMessage};
use crate::log::msgs::{CompressedImageMsg, ImageMsg, PointCloud2Msg};
use crate::log::reader::{LogReader, decode};
use crate::map::pairing::ImagePayload;
use crate::pointcloud::PointCloud;
use crate::rig::Rig;

/// The most a chosen cloud or frame may be from the shot's time: a board held still for a
/// shot is still within a second of the time given; further off, the time is wrong or the
/// sensor was not publishing, and the shot would pair a board with another pose.
pub const MAX_GAP_S: f64 = 1.0;

/// Errors that stop the whole log from giving shots; each names the log.
#[derive(Debug, thiserror::Error)]
pub enum CheckerboardLogError {
    #[error(transparent)]
    Log(#[from] LogError),
    #[error("the rig has no [lidar3d] section: the 3D LiDAR to calibrate")]
    NoLidar3d,
    #[error("the rig has no camera")]
    NoCamera,
    #[error("no shot times: give --at T1,T2,... (seconds)")]
    NoTimes,
    #[error(
        "{path}: no PointCloud2 messages of LiDAR `{lidar}` on {topic} ({undecodable} undecodable); the log's topics: {topics}"
    )]
    NoClouds {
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
}

/// Why one shot could not be taken from the log.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LogShotError {
    #[error(
        "no cloud on {topic} within {MAX_GAP_S} s of {time_s:.3} s (nearest at {nearest_s:.3} s)"
    )]
    NoCloudNear {
        topic: String,
        time_s: f64,
        nearest_s: f64,
    },
    #[error("no cloud on {topic} stamped from {time_s:.3} s to {end_s:.3} s (--window)")]
    NoCloudInWindow {
        topic: String,
        time_s: f64,
        end_s: f64,
    },
    #[error(
        "no frame on {topics} within {MAX_GAP_S} s of {time_s:.3} s (nearest at {nearest_s:.3} s)"
    )]
    NoFrameNear {
        topics: String,
        time_s: f64,
        nearest_s: f64,
    },
    #[error("the cloud on {topic} at {stamp_s:.3} s cannot be read: {reason}")]
    BadCloud {
        topic: String,
        stamp_s: f64,
        reason: String,
    },
    #[error("the frame on {topic} at {stamp_s:.3} s cannot be decoded: {reason}")]
    BadFrame {
        topic: String,
        stamp_s: f64,
        reason: String,
    },
}

/// One shot taken from a log.
#[derive(Debug)]
pub struct LogShot {
    /// The time as given.
    pub at_s: f64,
    /// The time on the sensors' clock.
    pub time_s: f64,
    /// The stamps of the clouds merged into the shot.
    pub cloud_stamps_s: Vec<f64>,
    /// The stamp of the frame.
    pub image_stamp_s: Option<f64>,
    /// The shot's cloud and frame, or why it could not be taken.
    pub data: Result<(PointCloud, image::RgbImage), LogShotError>,
}

/// The shots of a log, with what was read around.
#[derive(Debug)]
pub struct LogShots {
    /// The log's container (`mcap`, `rosbag2`, ...).
    pub format: String,
    /// The cloud topic and the camera topics read.
    pub cloud_topic: String,
    pub image_topics: [String; 2],
    /// The log's start on the log clock (seconds), from which early times count.
    pub start_s: f64,
    pub shots: Vec<LogShot>,
    /// Damage read around, clouds or frames that could not be decoded.
    pub warnings: Vec<String>,
}

/// Where each stamp of pass 1 came from: the message's place in the log.
#[derive(Debug, Clone, Copy)]
struct Stamped {
    ordinal: u64,
    stamp_s: f64,
}

/// Reads the shots at `at_s` (see the module docs for the clock); `window_s` merges every
/// cloud stamped from the shot's time to `window_s` after it, for a non-repetitive LiDAR whose
/// one message holds too few points.
pub fn shots_from_log(
    log: &Path,
    rig: &Rig,
    at_s: &[f64],
    window_s: Option<f64>,
) -> Result<LogShots, CheckerboardLogError> {
    let lidar = rig
        .lidar3d
        .as_ref()
        .ok_or(CheckerboardLogError::NoLidar3d)?;
    let camera = rig.cameras.first().ok_or(CheckerboardLogError::NoCamera)?;
    if at_s.is_empty() {
        return Err(CheckerboardLogError::NoTimes);
    }
    let cloud_topic = lidar.topic();
    let cam_topics = image_topics(rig, &camera.name);

    // Pass 1: the stamps.
    let mut reader = LogReader::open(log)?;
    let format = reader.format().to_string();
    let mut clouds: Vec<Stamped> = Vec::new();
    let mut frames: Vec<Stamped> = Vec::new();
    let (mut undecodable_clouds, mut undecodable_frames) = (0u64, 0u64);
    let mut seen: BTreeMap<String, String> = BTreeMap::new();
    let mut start_ns = u64::MAX;
    let mut ordinal = 0u64;
    while let Some(m) = reader.next_message() {
        start_ns = start_ns.min(m.log_time_ns);
        if !seen.contains_key(&m.topic) {
            seen.insert(m.topic.clone(), m.type_name.clone());
        }
        if m.topic == cloud_topic {
            match decode::<PointCloud2Msg>(&m) {
                Ok(c) => clouds.push(Stamped {
                    ordinal,
                    stamp_s: c.header.stamp.to_secs_f64(),
                }),
                Err(_) => undecodable_clouds += 1,
            }
        } else if let Some(frame) = image_of(&m, &cam_topics) {
            match frame {
                Ok((stamp_s, _)) => frames.push(Stamped { ordinal, stamp_s }),
                Err(_) => undecodable_frames += 1,
            }
        }
        ordinal += 1;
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
    let topics = || {
        seen.iter()
            .map(|(t, ty)| format!("{t} ({ty})"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    if clouds.is_empty() {
        return Err(CheckerboardLogError::NoClouds {
            path: log.into(),
            lidar: lidar.name.clone(),
            topic: cloud_topic,
            undecodable: undecodable_clouds,
            topics: topics(),
        });
    }
    if frames.is_empty() {
        return Err(CheckerboardLogError::NoImages {
            path: log.into(),
            camera: camera.name.clone(),
            topics_wanted: cam_topics.join(" or "),
            undecodable: undecodable_frames,
            topics: topics(),
        });
    }
    if undecodable_clouds > 0 {
        warnings.push(format!(
            "{undecodable_clouds} messages on {cloud_topic} could not be decoded and were left out"
        ));
    }
    if undecodable_frames > 0 {
        warnings.push(format!(
            "{undecodable_frames} frames on {} could not be decoded and were left out",
            cam_topics.join(" or ")
        ));
    }
    let start_s = start_ns as f64 * 1e-9;

    // The choice for each shot.
    let nearest = |list: &[Stamped], t: f64| -> Stamped {
        *list
            .iter()
            .min_by(|a, b| (a.stamp_s - t).abs().total_cmp(&(b.stamp_s - t).abs()))
            .expect("not empty")
    };
    struct Plan {
        time_s: f64,
        clouds: Result<Vec<Stamped>, LogShotError>,
        frame: Result<Stamped, LogShotError>,
    }
    let plans: Vec<Plan> = at_s
        .iter()
        .map(|&at| {
            let time_s = if at < start_s { start_s + at } else { at };
            let clouds = match window_s {
                None => {
                    let c = nearest(&clouds, time_s);
                    if (c.stamp_s - time_s).abs() <= MAX_GAP_S {
                        Ok(vec![c])
                    } else {
                        Err(LogShotError::NoCloudNear {
                            topic: cloud_topic.clone(),
                            time_s,
                            nearest_s: c.stamp_s,
                        })
                    }
                }
                Some(w) => {
                    let inside: Vec<Stamped> = clouds
                        .iter()
                        .copied()
                        .filter(|c| c.stamp_s >= time_s && c.stamp_s <= time_s + w)
                        .collect();
                    if inside.is_empty() {
                        Err(LogShotError::NoCloudInWindow {
                            topic: cloud_topic.clone(),
                            time_s,
                            end_s: time_s + w,
                        })
                    } else {
                        Ok(inside)
                    }
                }
            };
            // The frame nearest the middle of the clouds taken.
            let middle = window_s.map_or(time_s, |w| time_s + w / 2.0);
            let f = nearest(&frames, middle);
            let frame = if (f.stamp_s - middle).abs() <= MAX_GAP_S {
                Ok(f)
            } else {
                Err(LogShotError::NoFrameNear {
                    topics: cam_topics.join(" or "),
                    time_s: middle,
                    nearest_s: f.stamp_s,
                })
            };
            Plan {
                time_s,
                clouds,
                frame,
            }
        })
        .collect();

    // Pass 2: decode what the shots need.
    let mut wanted_clouds: HashMap<u64, Option<Result<PointCloud, LogShotError>>> = HashMap::new();
    let mut wanted_frames: HashMap<u64, Option<Result<image::RgbImage, LogShotError>>> =
        HashMap::new();
    for p in &plans {
        for c in p.clouds.iter().flatten() {
            wanted_clouds.insert(c.ordinal, None);
        }
        if let Ok(f) = &p.frame {
            wanted_frames.insert(f.ordinal, None);
        }
    }
    let mut reader = LogReader::open(log)?;
    let mut ordinal = 0u64;
    while let Some(m) = reader.next_message() {
        if let Some(slot) = wanted_clouds.get_mut(&ordinal) {
            *slot = Some(read_cloud(&m));
        } else if let Some(slot) = wanted_frames.get_mut(&ordinal) {
            *slot = Some(read_frame(&m, &cam_topics));
        }
        ordinal += 1;
    }
    let lost = |topic: &str, stamp_s: f64| LogShotError::BadCloud {
        topic: topic.to_string(),
        stamp_s,
        reason: "the message was not found on the second read of the log".into(),
    };
    let shots = at_s
        .iter()
        .zip(plans)
        .map(|(&at, plan)| {
            let cloud_stamps_s: Vec<f64> =
                plan.clouds.iter().flatten().map(|c| c.stamp_s).collect();
            let image_stamp_s = plan.frame.as_ref().ok().map(|f| f.stamp_s);
            let data = (|| {
                let mut cloud = PointCloud::default();
                for c in plan.clouds? {
                    let part = wanted_clouds
                        .get(&c.ordinal)
                        .and_then(Option::as_ref)
                        .cloned()
                        .unwrap_or_else(|| Err(lost(&cloud_topic, c.stamp_s)))?;
                    if cloud.is_empty() {
                        cloud = part;
                    } else {
                        cloud.append(&part).map_err(|e| LogShotError::BadCloud {
                            topic: cloud_topic.clone(),
                            stamp_s: c.stamp_s,
                            reason: format!("its fields differ from the shot's first cloud: {e}"),
                        })?;
                    }
                }
                let f = plan.frame?;
                let image = wanted_frames
                    .get(&f.ordinal)
                    .and_then(Option::as_ref)
                    .cloned()
                    .unwrap_or_else(|| Err(lost(&cam_topics.join(" or "), f.stamp_s)))?;
                Ok((cloud, image))
            })();
            LogShot {
                at_s: at,
                time_s: plan.time_s,
                cloud_stamps_s,
                image_stamp_s,
                data,
            }
        })
        .collect();
    Ok(LogShots {
        format,
        cloud_topic,
        image_topics: cam_topics,
        start_s,
        shots,
        warnings,
    })
}

/// The frame's stamp and payload, if the message is on one of the camera's topics.
fn image_of(
    m: &LogMessage,
    topics: &[String; 2],
) -> Option<Result<(f64, ImagePayload), crate::log::msgs::MsgError>> {
    if m.topic == topics[0] {
        Some(
            decode::<CompressedImageMsg>(m)
                .map(|c| (c.header.stamp.to_secs_f64(), ImagePayload::Compressed(c))),
        )
    } else if m.topic == topics[1] {
        Some(decode::<ImageMsg>(m).map(|i| (i.header.stamp.to_secs_f64(), ImagePayload::Raw(i))))
    } else {
        None
    }
}

/// A chosen cloud message's points, no-return points (NaN, as organised clouds mark them)
/// left out.
fn read_cloud(m: &LogMessage) -> Result<PointCloud, LogShotError> {
    let msg = decode::<PointCloud2Msg>(m).map_err(|e| LogShotError::BadCloud {
        topic: m.topic.clone(),
        stamp_s: m.log_time_ns as f64 * 1e-9,
        reason: e.to_string(),
    })?;
    let stamp_s = msg.header.stamp.to_secs_f64();
    let name = format!("{} at {stamp_s:.3} s", m.topic);
    let cloud = cloud_from_msg(&msg, &name).map_err(|e| LogShotError::BadCloud {
        topic: m.topic.clone(),
        stamp_s,
        reason: e.to_string(),
    })?;
    Ok(cloud.filter(|i| cloud.points[i].coords.iter().all(|v| v.is_finite())))
}

fn read_frame(m: &LogMessage, topics: &[String; 2]) -> Result<image::RgbImage, LogShotError> {
    let (stamp_s, payload) = match image_of(m, topics) {
        Some(Ok(f)) => f,
        Some(Err(e)) => {
            return Err(LogShotError::BadFrame {
                topic: m.topic.clone(),
                stamp_s: m.log_time_ns as f64 * 1e-9,
                reason: e.to_string(),
            });
        }
        // Pass 1 chose a frame here: only a log changed between the passes lands here.
        None => {
            return Err(LogShotError::BadFrame {
                topic: m.topic.clone(),
                stamp_s: m.log_time_ns as f64 * 1e-9,
                reason: "the log changed while it was read: this is no longer a camera frame"
                    .into(),
            });
        }
    };
    payload.decode().map_err(|e| LogShotError::BadFrame {
        topic: m.topic.clone(),
        stamp_s,
        reason: e.to_string(),
    })
}
