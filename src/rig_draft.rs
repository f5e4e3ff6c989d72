//! `rig draft`: a starting rig file from a log.
//!
//! Every `sensor_msgs/LaserScan` topic becomes a 2D LiDAR (named after its frame id, model
//! guessed from the angle increment and the scan rate), every image topic a camera (size from
//! the first frame, intrinsics from a `sensor_msgs/CameraInfo` topic where the log has one),
//! `/odom` (or another `nav_msgs/Odometry` topic) the base, a `sensor_msgs/PointCloud2` topic
//! the 3D LiDAR; mountings come from `/tf_static`, resolved to the base frame. What the log
//! does not tell is guessed, and each guessed value carries a `# guessed: ...` comment in the
//! file, so the user knows what to measure.
//!
//! The file is written here, key by key from the [`Rig`] it describes (not through
//! [`Rig::save`]): serde's TOML output has no comments, and the comments are the point.

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::camera::{Intrinsics, LensModel};
use crate::camera_info::ros_coefficients;
use crate::geometry::{Pose3, PoseRecord};
use crate::lidar2d::LidarModel;
use crate::lidar3d::Lidar3dModel;
use crate::log::convert::pose_from_msg;
use crate::log::mcap_log::{LogError, LogMessage};
use crate::log::msgs::{
    CameraInfoMsg, CompressedImageMsg, ImageMsg, LaserScanMsg, OdometryMsg, PointCloud2Msg,
    PoseMsg, RosMessage, TfMessage,
};
use crate::log::reader::{LogReader, decode};
use crate::rig::{BaseSpec, CameraSpec, CameraTopics, Lidar2dSpec, Lidar3dSpec, Rig, RigError};

/// Why no rig could be drafted.
#[derive(Debug, thiserror::Error)]
pub enum DraftError {
    #[error(transparent)]
    Log(#[from] LogError),
    #[error("{path}: cannot draft a rig: the log has no {missing}. The log has: {topics}")]
    MissingTopics {
        path: PathBuf,
        missing: String,
        topics: String,
    },
    #[error("{path} exists; pass --force to overwrite it")]
    Exists { path: PathBuf },
    #[error("cannot write {path}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The drafted text did not load back as the rig it describes (a bug here, not the log's).
    #[error("the drafted rig does not load back: {0}")]
    Invalid(#[from] RigError),
}

/// Frames a mounting may be resolved to, in order of preference: the stack's `base_link` has
/// its origin on the floor (design.md section 2), which is where REP-105 puts
/// `base_footprint`; a robot's own `base_link` is usually above it.
const BASE_FRAMES: [&str; 2] = ["base_footprint", "base_link"];

/// The models the draft chooses among (the stack's RPLiDAR figures).
const LIDAR_MODELS: [LidarModel; 4] = [
    LidarModel::A1,
    LidarModel::A2,
    LidarModel::A3,
    LidarModel::S1,
];

/// Kobuki's wheel base and encoder scale (kobuki-protocol.md), the stack's default base.
const KOBUKI_WHEEL_BASE_M: f64 = 0.230;
const KOBUKI_TICKS_PER_METRE: f64 = 11724.41658;

/// A rig drafted from a log, with the comments that go with its values.
#[derive(Debug, Clone)]
pub struct Draft {
    pub rig: Rig,
    /// Comments above a value: `(table, key)` to lines; the table is `""` for the top level,
    /// `base`, `lidar2d.<name>`, `camera.<name>` or `lidar3d`.
    pub notes: BTreeMap<(String, String), Vec<String>>,
    /// Comments at the top of the file.
    pub header: Vec<String>,
    /// `table.key` of every guessed value.
    pub guessed: Vec<String>,
}

impl Draft {
    fn note(&mut self, table: &str, key: &str, text: String) {
        self.notes
            .entry((table.to_string(), key.to_string()))
            .or_default()
            .push(text);
    }

    fn guess(&mut self, table: &str, key: &str, why: String) {
        self.note(table, key, format!("guessed: {why}"));
        self.guessed.push(if table.is_empty() {
            key.to_string()
        } else {
            format!("{table}.{key}")
        });
    }

    /// The rig file's text.
    pub fn to_toml(&self) -> String {
        let mut out = String::new();
        for l in &self.header {
            let _ = writeln!(out, "# {l}");
        }
        let mut t = TomlOut {
            out,
            notes: &self.notes,
            table: String::new(),
        };
        t.kv("name", string(&self.rig.name));
        if let Some(b) = &self.rig.base {
            t.table("[base]", "base");
            t.kv("wheel_base_m", float(b.wheel_base_m));
            t.kv("ticks_per_metre", float(b.ticks_per_metre));
            if let Some(o) = &b.odom_topic {
                t.kv("odom_topic", string(o));
            }
        }
        for l in &self.rig.lidars {
            t.table("[[lidar2d]]", &format!("lidar2d.{}", l.name));
            t.kv("name", string(&l.name));
            if let Some(topic) = &l.topic {
                t.kv("topic", string(topic));
            }
            t.kv("model", enum_name(&l.model));
            t.kv("height_m", float(l.height_m));
            t.kv("base_from_lidar", pose(&l.base_from_lidar));
        }
        for c in &self.rig.cameras {
            t.table("[[camera]]", &format!("camera.{}", c.name));
            t.kv("name", string(&c.name));
            if let Some(topic) = &c.topic {
                t.kv("topic", string(topic));
            }
            if let Some(f) = &c.frame_id {
                t.kv("frame_id", string(f));
            }
            t.kv("width", c.width.to_string());
            t.kv("height", c.height.to_string());
            t.kv("base_from_camera", pose(&c.base_from_camera));
            if let Some(k) = &c.intrinsics {
                t.kv(
                    "intrinsics",
                    format!(
                        "{{ fx = {}, fy = {}, cx = {}, cy = {}, {}distortion = {} }}",
                        float(k.fx),
                        float(k.fy),
                        float(k.cx),
                        float(k.cy),
                        if k.model == LensModel::PlumbBob {
                            String::new()
                        } else {
                            format!("model = \"{}\", ", k.model.ros_name())
                        },
                        floats(k.coefficients())
                    ),
                );
            } else {
                t.comment_only("intrinsics");
            }
        }
        if let Some(l) = &self.rig.lidar3d {
            t.table("[lidar3d]", "lidar3d");
            t.kv("name", string(&l.name));
            t.kv("model", enum_name(&l.model));
            if let Some(topic) = &l.topic {
                t.kv("topic", string(topic));
            }
            if let Some(f) = &l.frame_id {
                t.kv("frame_id", string(f));
            }
            if let Some(p) = &l.base_from_lidar {
                t.kv("base_from_lidar", pose(p));
            } else {
                t.comment_only("base_from_lidar");
            }
        }
        t.out
    }

    /// Writes the rig file (refusing to replace one unless `force`), after checking that the
    /// text loads back as the drafted rig.
    pub fn write(&self, out: &Path, force: bool) -> Result<(), DraftError> {
        let text = self.to_toml();
        let loaded = Rig::from_toml_str(&text, out)?;
        if loaded != self.rig {
            return Err(DraftError::Invalid(RigError::Invalid {
                path: out.to_path_buf(),
                key: "(whole file)".into(),
                line: 1,
                reason: "reads back as a different rig".into(),
            }));
        }
        if out.exists() && !force {
            return Err(DraftError::Exists {
                path: out.to_path_buf(),
            });
        }
        crate::output_file::write_atomic(out, text).map_err(|source| DraftError::Write {
            path: out.to_path_buf(),
            source,
        })
    }
}

/// TOML text with the notes above their keys.
struct TomlOut<'a> {
    out: String,
    notes: &'a BTreeMap<(String, String), Vec<String>>,
    table: String,
}

impl TomlOut<'_> {
    fn table(&mut self, header: &str, table: &str) {
        self.table = table.to_string();
        let _ = write!(self.out, "\n{header}\n");
    }

    fn comments(&mut self, key: &str) {
        if let Some(lines) = self.notes.get(&(self.table.clone(), key.to_string())) {
            for l in lines {
                let _ = writeln!(self.out, "# {l}");
            }
        }
    }

    fn kv(&mut self, key: &str, value: String) {
        self.comments(key);
        let _ = writeln!(self.out, "{key} = {value}");
    }

    /// The notes of a value left out.
    fn comment_only(&mut self, key: &str) {
        self.comments(key);
    }
}

fn string(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

fn float(x: f64) -> String {
    toml::Value::Float(x).to_string()
}

fn floats(xs: &[f64]) -> String {
    let parts: Vec<String> = xs.iter().map(|&x| float(x)).collect();
    format!("[{}]", parts.join(", "))
}

fn pose(p: &PoseRecord) -> String {
    format!(
        "{{ translation_m = {}, quaternion_xyzw = {} }}",
        floats(&p.translation_m),
        floats(&p.quaternion_xyzw)
    )
}

/// A unit enum's name as serde writes it (`a1`, `spinning-32`).
fn enum_name<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_value(v)
        .ok()
        .and_then(|v| v.as_str().map(string))
        .expect("a unit enum serialises to its name")
}

/// What the log says about one topic.
#[derive(Default)]
struct TopicSeen {
    type_name: String,
    count: u64,
    first_ns: u64,
    last_ns: u64,
    /// The first message that decoded (and for images, whose size could be read).
    first: Option<LogMessage>,
    /// Why the first messages could not be used, when none could.
    problem: Option<String>,
    /// Messages tried for `first`.
    tried: u32,
}

/// Image topics try this many frames for one whose size can be read.
const IMAGE_TRIES: u32 = 5;

/// The mounting tree of `/tf_static`: child frame to (parent, parent_from_child).
struct TfTree(HashMap<String, (String, Pose3)>);

fn bare_frame(f: &str) -> String {
    f.trim_start_matches('/').to_string()
}

impl TfTree {
    /// `(base frame, base_from_frame, chain)` for `frame`, preferring [`BASE_FRAMES`] in order.
    fn resolve(&self, frame: &str) -> Option<(String, Pose3, Vec<String>)> {
        let mut cur = bare_frame(frame);
        let mut pose = Pose3::identity();
        let mut chain = vec![cur.clone()];
        let mut found: Vec<(String, Pose3, Vec<String>)> = Vec::new();
        // A tree has no cycles, but a log can: stop after as many steps as there are frames.
        for _ in 0..=self.0.len() {
            if BASE_FRAMES.contains(&cur.as_str()) {
                found.push((cur.clone(), pose, chain.clone()));
            }
            let Some((parent, parent_from_cur)) = self.0.get(&cur) else {
                break;
            };
            pose = parent_from_cur * pose;
            cur = parent.clone();
            chain.push(cur.clone());
        }
        BASE_FRAMES
            .iter()
            .find_map(|b| found.iter().find(|(f, _, _)| f == b).cloned())
    }
}

/// A sensor name from a frame id or topic: letters, digits and `_`.
fn sanitize(s: &str) -> String {
    let name: String = s
        .trim_matches('/')
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect();
    name.trim_matches('_').to_string()
}

/// `want`, or `want_2`, `want_3`... (or `fallback` when `want` is empty), not in `taken`.
fn unique_name(want: &str, fallback: &str, taken: &mut Vec<String>) -> String {
    let base = if want.is_empty() { fallback } else { want };
    let mut name = base.to_string();
    let mut i = 2;
    while taken.contains(&name) {
        name = format!("{base}_{i}");
        i += 1;
    }
    taken.push(name.clone());
    name
}

/// A camera's name from its raw topic: the namespace (`/usb_cam/image_raw` -> `usb_cam`,
/// `/camera/color/image_raw` -> `camera_color`).
fn camera_name(raw_topic: &str) -> String {
    let parts: Vec<&str> = raw_topic.split('/').filter(|p| !p.is_empty()).collect();
    let ns = match parts.split_last() {
        Some((last, ns)) if last.starts_with("image") => ns,
        _ => &parts[..],
    };
    sanitize(&ns.join("_"))
}

/// The nearest model by angular step and (when known) scan rate, relative differences.
fn guess_lidar_model(step_deg: f64, rate_hz: Option<f64>) -> LidarModel {
    let cost = |m: &LidarModel| {
        let s = m.spec();
        let mut c = (step_deg / s.angular_step_deg).ln().abs();
        if let Some(r) = rate_hz {
            c += (r / s.scan_rate_hz).ln().abs();
        }
        c
    };
    LIDAR_MODELS
        .iter()
        .copied()
        .min_by(|a, b| cost(a).total_cmp(&cost(b)))
        .expect("a non-empty list")
}

fn list_topics(seen: &BTreeMap<String, TopicSeen>) -> String {
    if seen.is_empty() {
        return "no messages".into();
    }
    seen.iter()
        .map(|(t, s)| format!("{t} ({}, {})", s.type_name, s.count))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The size of a PNG or JPEG from its header, without decoding the pixels.
fn compressed_size(data: &[u8]) -> Result<(u32, u32), String> {
    image::ImageReader::new(std::io::Cursor::new(data))
        .with_guessed_format()
        .map_err(|e| e.to_string())?
        .into_dimensions()
        .map_err(|e| e.to_string())
}

/// Raw image encodings that are depth, not a colour or grey camera.
fn is_depth_encoding(encoding: &str) -> bool {
    matches!(encoding, "16UC1" | "32FC1")
}

/// Reads the whole log once: per topic its type, count, times, first usable message, and
/// the `/tf_static` tree.
fn survey(reader: &mut LogReader) -> (BTreeMap<String, TopicSeen>, TfTree) {
    let mut seen: BTreeMap<String, TopicSeen> = BTreeMap::new();
    let mut tf = HashMap::new();
    while let Some(msg) = reader.next_message() {
        let s = seen.entry(msg.topic.clone()).or_default();
        if s.count == 0 {
            // Schemaless channels (the simulator's JSON truth) are named by their encoding.
            s.type_name = if msg.type_name.is_empty() {
                msg.encoding.clone()
            } else {
                msg.type_name.clone()
            };
            s.first_ns = msg.log_time_ns;
        }
        s.count += 1;
        s.last_ns = msg.log_time_ns;
        if msg.type_name == TfMessage::ROS2_TYPE && msg.topic == "/tf_static" {
            if let Ok(m) = decode::<TfMessage>(&msg) {
                for t in m.transforms {
                    let p = pose_from_msg(&PoseMsg {
                        position: t.transform.translation,
                        orientation: t.transform.rotation,
                    });
                    tf.insert(
                        bare_frame(&t.child_frame_id),
                        (bare_frame(&t.header.frame_id), p),
                    );
                }
            }
            continue;
        }
        if s.first.is_some() || s.tried >= IMAGE_TRIES {
            continue;
        }
        s.tried += 1;
        let usable: Result<(), String> = match msg.type_name.as_str() {
            LaserScanMsg::ROS2_TYPE => decode::<LaserScanMsg>(&msg)
                .map(|_| ())
                .map_err(|e| e.to_string()),
            CompressedImageMsg::ROS2_TYPE => decode::<CompressedImageMsg>(&msg)
                .map_err(|e| e.to_string())
                .and_then(|m| compressed_size(&m.data).map(|_| ())),
            ImageMsg::ROS2_TYPE => decode::<ImageMsg>(&msg)
                .map(|_| ())
                .map_err(|e| e.to_string()),
            CameraInfoMsg::ROS2_TYPE => decode::<CameraInfoMsg>(&msg)
                .map(|_| ())
                .map_err(|e| e.to_string()),
            OdometryMsg::ROS2_TYPE => decode::<OdometryMsg>(&msg)
                .map(|_| ())
                .map_err(|e| e.to_string()),
            PointCloud2Msg::ROS2_TYPE => decode::<PointCloud2Msg>(&msg)
                .map(|_| ())
                .map_err(|e| e.to_string()),
            _ => {
                s.tried = IMAGE_TRIES;
                continue;
            }
        };
        match usable {
            Ok(()) => s.first = Some(msg),
            Err(e) => s.problem = Some(e),
        }
    }
    (seen, TfTree(tf))
}

/// Drafts a rig from the log at `path`.
pub fn draft_rig(path: &Path) -> Result<Draft, DraftError> {
    let mut reader = LogReader::open(path)?;
    let format = reader.format();
    let (seen, tf) = survey(&mut reader);
    let damage = reader.damage();

    let of_type = |ty: &str| -> Vec<&String> {
        seen.iter()
            .filter(|(_, s)| s.type_name == ty)
            .map(|(t, _)| t)
            .collect()
    };
    let scans = of_type(LaserScanMsg::ROS2_TYPE);
    // Image topics, grouped by camera (image_transport's raw and /compressed pair), leaving
    // out depth streams.
    let mut cameras: BTreeMap<String, Vec<&String>> = BTreeMap::new();
    let mut left_out: Vec<String> = Vec::new();
    for t in of_type(CompressedImageMsg::ROS2_TYPE)
        .into_iter()
        .chain(of_type(ImageMsg::ROS2_TYPE))
    {
        if t.ends_with("/compressedDepth") {
            left_out.push(format!("{t} (depth)"));
            continue;
        }
        if let Some(m) = seen[t]
            .first
            .as_ref()
            .filter(|m| m.type_name == ImageMsg::ROS2_TYPE)
            && let Ok(img) = decode::<ImageMsg>(m)
            && is_depth_encoding(&img.encoding)
        {
            left_out.push(format!("{t} (depth, {})", img.encoding));
            continue;
        }
        cameras
            .entry(CameraTopics::from_topic(t).raw)
            .or_default()
            .push(t);
    }
    let mut missing = Vec::new();
    if scans.is_empty() {
        missing.push("sensor_msgs/LaserScan topic (for a 2D LiDAR)");
    }
    if cameras.is_empty() {
        missing.push("image topic (sensor_msgs/Image or CompressedImage, for a camera)");
    }
    if !missing.is_empty() {
        return Err(DraftError::MissingTopics {
            path: path.to_path_buf(),
            missing: missing.join(" and no "),
            topics: list_topics(&seen),
        });
    }

    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut d = Draft {
        rig: Rig {
            name: format!("drafted from {stem}"),
            base: None,
            lidars: Vec::new(),
            cameras: Vec::new(),
            lidar3d: None,
            vboard: None,
            checkerboard: None,
        },
        notes: BTreeMap::new(),
        header: vec![
            format!("Drafted by `lidarcam rig draft` from {} ({format}).", path.display()),
            "Values marked `guessed:` are not in the log: measure or check them before calibrating.".into(),
            "Frames and units: design.md section 2 (base_link on the floor; poses `a_from_b`).".into(),
        ],
        guessed: Vec::new(),
    };
    if !damage.is_empty() {
        d.header.push(format!(
            "The log is damaged in {} places; what could be read was used.",
            damage.len()
        ));
    }
    let mut taken: Vec<String> = Vec::new();

    // 2D LiDARs.
    for (i, topic) in scans.iter().enumerate() {
        let s = &seen[*topic];
        let Some(msg) = s
            .first
            .as_ref()
            .and_then(|m| decode::<LaserScanMsg>(m).ok())
        else {
            left_out.push(format!(
                "{topic} (no scan decodes: {})",
                s.problem.as_deref().unwrap_or("?")
            ));
            continue;
        };
        let frame = bare_frame(&msg.header.frame_id);
        let name = unique_name(&sanitize(&frame), &sanitize(topic), &mut taken);
        let table = format!("lidar2d.{name}");
        let step_deg = f64::from(msg.angle_increment).abs().to_degrees();
        let span_s = (s.last_ns.saturating_sub(s.first_ns)) as f64 * 1e-9;
        let rate = if s.count >= 3 && span_s > 0.0 {
            Some((s.count - 1) as f64 / span_s)
        } else if msg.scan_time > 0.0 {
            Some(1.0 / f64::from(msg.scan_time))
        } else {
            None
        };
        let model = guess_lidar_model(step_deg, rate);
        let spec = model.spec();
        d.guess(
            &table,
            "model",
            format!(
                "angle increment {step_deg:.3} deg{} is nearest the {}'s {:.3} deg at {} Hz",
                rate.map_or(String::new(), |r| format!(" at {r:.2} Hz")),
                enum_name(&model).trim_matches('"').to_uppercase(),
                spec.angular_step_deg,
                spec.scan_rate_hz
            ),
        );
        let (height_m, base_from_lidar) = match tf.resolve(&frame) {
            Some((base, p, chain)) if p.translation.vector.z > 0.0 => {
                let z = p.translation.vector.z;
                d.note(
                    &table,
                    "height_m",
                    format!("from /tf_static: the height of `{frame}` above {base}"),
                );
                d.note(
                    &table,
                    "base_from_lidar",
                    format!("from /tf_static: {}", chain_text(&chain)),
                );
                (z, PoseRecord::from(&p))
            }
            found => {
                let h = 0.12 + 0.30 * i as f64;
                let why = match found {
                    Some((base, p, _)) => format!(
                        "/tf_static puts `{frame}` at z = {:.3} m in {base}, not above the floor",
                        p.translation.vector.z
                    ),
                    None => format!(
                        "/tf_static does not place frame `{frame}` on {}",
                        BASE_FRAMES.join(" or ")
                    ),
                };
                d.guess(
                    &table,
                    "height_m",
                    format!("{why}; measure the scan plane's height"),
                );
                d.guess(
                    &table,
                    "base_from_lidar",
                    "facing forward above the base origin; measure the mounting".into(),
                );
                (
                    h,
                    PoseRecord {
                        translation_m: [0.0, 0.0, h],
                        quaternion_xyzw: [0.0, 0.0, 0.0, 1.0],
                    },
                )
            }
        };
        d.rig.lidars.push(Lidar2dSpec {
            name,
            model,
            port: None,
            baud: None,
            serial: None,
            height_m,
            base_from_lidar,
            topic: Some((*topic).clone()),
            calibration: None,
        });
    }

    // Cameras.
    let infos = of_type(CameraInfoMsg::ROS2_TYPE);
    let mut infos_used: Vec<String> = Vec::new();
    let n_cameras = cameras.len();
    for (raw, topics) in &cameras {
        // The topic to name: the raw one when the log has it, else the one it has.
        let topic = topics
            .iter()
            .find(|t| **t == raw)
            .copied()
            .unwrap_or(topics[0]);
        let name = unique_name(&camera_name(raw), "camera", &mut taken);
        let table = format!("camera.{name}");
        // Size and frame from the first frame whose size reads.
        let mut size = None;
        let mut frame = String::new();
        let mut problem = None;
        for t in topics {
            let s = &seen[*t];
            match s.first.as_ref() {
                Some(m) if m.type_name == ImageMsg::ROS2_TYPE => {
                    if let Ok(img) = decode::<ImageMsg>(m) {
                        size = Some((img.width, img.height));
                        frame = bare_frame(&img.header.frame_id);
                    }
                }
                Some(m) => {
                    if let Ok(img) = decode::<CompressedImageMsg>(m) {
                        size = compressed_size(&img.data).ok();
                        frame = bare_frame(&img.header.frame_id);
                    }
                }
                None => problem = s.problem.clone(),
            }
            if size.is_some_and(|(w, h)| w > 0 && h > 0) {
                break;
            }
        }
        // CameraInfo: beside the image topic, else with the same frame, else the only one.
        let ns = raw.rsplit_once('/').map_or("", |(ns, _)| ns);
        let info_topic = infos
            .iter()
            .find(|t| **t == &format!("{ns}/camera_info"))
            .or_else(|| {
                infos.iter().find(|t| {
                    seen[**t]
                        .first
                        .as_ref()
                        .and_then(|m| decode::<CameraInfoMsg>(m).ok())
                        .is_some_and(|i| {
                            !frame.is_empty() && bare_frame(&i.header.frame_id) == frame
                        })
                })
            })
            .or_else(|| (n_cameras == 1 && infos.len() == 1).then(|| &infos[0]))
            .copied();
        let info = info_topic.and_then(|t| {
            seen[t]
                .first
                .as_ref()
                .and_then(|m| decode::<CameraInfoMsg>(m).ok())
                .map(|i| (t, i))
        });
        if let Some((t, _)) = &info {
            infos_used.push((*t).clone());
        }
        let (width, height) = match (size, &info) {
            (Some((w, h)), _) if w > 0 && h > 0 => {
                d.note(&table, "width", format!("from the first frame on {topic}"));
                (w, h)
            }
            (_, Some((t, i))) if i.width > 0 && i.height > 0 => {
                d.note(
                    &table,
                    "width",
                    format!("from {t} (no frame's size could be read)"),
                );
                (i.width, i.height)
            }
            _ => {
                d.guess(
                    &table,
                    "width",
                    format!(
                        "no frame's size could be read ({}); 640 x 480",
                        problem.as_deref().unwrap_or("empty frames")
                    ),
                );
                d.guess(&table, "height", "as width".into());
                (640, 480)
            }
        };
        let intrinsics = match &info {
            None => {
                d.note(
                    &table,
                    "intrinsics",
                    "intrinsics left out: the log has no CameraInfo for this camera (`calibrate intrinsics` finds them)".into(),
                );
                None
            }
            Some((t, i)) => intrinsics_from_info(&mut d, &table, t, i, (width, height)),
        };
        let base_from_camera = match tf.resolve(&frame) {
            Some((_, p, chain)) => {
                d.note(
                    &table,
                    "base_from_camera",
                    format!("from /tf_static: {}", chain_text(&chain)),
                );
                if !frame.contains("optical") {
                    d.note(
                        &table,
                        "base_from_camera",
                        format!("check: `{frame}` must be the optical frame (x right, y down, z forward)"),
                    );
                }
                PoseRecord::from(&p)
            }
            None => {
                d.guess(
                    &table,
                    "base_from_camera",
                    format!(
                        "/tf_static does not place frame `{frame}` on {}; looking forward 0.27 m up, measure it",
                        BASE_FRAMES.join(" or ")
                    ),
                );
                PoseRecord {
                    translation_m: [0.08, 0.0, 0.27],
                    quaternion_xyzw: [-0.5, 0.5, -0.5, 0.5],
                }
            }
        };
        if topics.len() > 1 {
            d.note(
                &table,
                "topic",
                format!(
                    "the log has both {}",
                    topics
                        .iter()
                        .map(|t| t.as_str())
                        .collect::<Vec<_>>()
                        .join(" and ")
                ),
            );
        }
        d.rig.cameras.push(CameraSpec {
            name,
            frame_id: (!frame.is_empty()).then_some(frame),
            width,
            height,
            intrinsics,
            intrinsics_file: None,
            tone_curve: None,
            base_from_camera,
            source: None,
            fps: None,
            latency_s: None,
            topic: Some(topic.clone()),
        });
    }

    // The base.
    let odoms = of_type(OdometryMsg::ROS2_TYPE);
    let odom = odoms
        .iter()
        .find(|t| t.as_str() == "/odom")
        .or_else(|| odoms.iter().find(|t| !t.starts_with("/sim/")))
        .or_else(|| odoms.first())
        .copied();
    match odom {
        Some(topic) => {
            d.guess("base", "wheel_base_m", "a Kobuki's (not in the log)".into());
            d.guess(
                "base",
                "ticks_per_metre",
                "a Kobuki's (not in the log)".into(),
            );
            if odoms.len() > 1 {
                d.note(
                    "base",
                    "odom_topic",
                    format!(
                        "the log's Odometry topics: {}",
                        odoms
                            .iter()
                            .map(|t| t.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                );
            }
            d.rig.base = Some(BaseSpec {
                wheel_base_m: KOBUKI_WHEEL_BASE_M,
                ticks_per_metre: KOBUKI_TICKS_PER_METRE,
                port: None,
                heading: None,
                latency_s: None,
                odom_topic: Some(topic.clone()),
                max_linear_m_s: None,
                max_angular_rad_s: None,
            });
        }
        None => d.header.push(
            "No nav_msgs/Odometry topic: no [base]; the map then reads /tf (odom to base_link)."
                .into(),
        ),
    }

    // The 3D LiDAR: the first PointCloud2 topic that decodes.
    let clouds = of_type(PointCloud2Msg::ROS2_TYPE);
    for topic in &clouds {
        if d.rig.lidar3d.is_some() {
            left_out.push(format!("{topic} (a rig has one 3D LiDAR)"));
            continue;
        }
        let Some(cloud) = seen[*topic]
            .first
            .as_ref()
            .and_then(|m| decode::<PointCloud2Msg>(m).ok())
        else {
            left_out.push(format!("{topic} (no cloud decodes)"));
            continue;
        };
        let frame = bare_frame(&cloud.header.frame_id);
        let name = unique_name(&sanitize(&frame), "lidar3d", &mut taken);
        let has_ring = cloud.fields.iter().any(|f| f.name == "ring");
        let model = match (has_ring, cloud.height) {
            // 16 rings: most often a VLP-16, whose board is found by its panel.
            (true, 16) => Lidar3dModel::Vlp16,
            (true, h) if h >= 64 => Lidar3dModel::Spinning128,
            (true, _) => Lidar3dModel::Spinning32,
            (false, _) => Lidar3dModel::Avia,
        };
        d.guess(
            "lidar3d",
            "model",
            if has_ring {
                format!(
                    "the cloud has a `ring` field and {} rows: a spinning LiDAR",
                    cloud.height
                )
            } else {
                "the cloud has no `ring` field: a Livox-style non-repetitive pattern".into()
            },
        );
        let base_from_lidar = match tf.resolve(&frame) {
            Some((_, p, chain)) => {
                d.note(
                    "lidar3d",
                    "base_from_lidar",
                    format!("from /tf_static: {}", chain_text(&chain)),
                );
                Some(PoseRecord::from(&p))
            }
            None => {
                d.note(
                    "lidar3d",
                    "base_from_lidar",
                    format!("mounting left out: /tf_static does not place frame `{frame}` (the checkerboard calibration does not need it)"),
                );
                None
            }
        };
        d.rig.lidar3d = Some(Lidar3dSpec {
            name,
            model,
            frame_id: (!frame.is_empty()).then_some(frame),
            base_from_lidar,
            topic: Some((*topic).clone()),
            calibration: None,
        });
    }

    let mut used: Vec<String> = d.rig.topics().into_iter().map(|(_, t)| t).collect();
    used.extend(infos_used);
    used.push("/tf_static".into());
    let unused: Vec<String> = seen
        .iter()
        .filter(|(t, _)| !used.contains(t))
        .map(|(t, s)| format!("{t} ({})", s.type_name))
        .collect();
    d.header
        .push(format!("The log has: {}.", list_topics(&seen)));
    if !left_out.is_empty() {
        d.header.push(format!("Left out: {}.", left_out.join(", ")));
    }
    if !unused.is_empty() {
        d.header
            .push(format!("Not used by the rig: {}.", unused.join(", ")));
    }
    Ok(d)
}

fn chain_text(chain: &[String]) -> String {
    // chain runs from the sensor up to the base; print it base first.
    chain.iter().rev().cloned().collect::<Vec<_>>().join(" -> ")
}

/// The rig's intrinsics from a CameraInfo, with notes; `None` (with the reason noted) when
/// the camera model is not one the rig holds.
fn intrinsics_from_info(
    d: &mut Draft,
    table: &str,
    topic: &str,
    info: &CameraInfoMsg,
    size: (u32, u32),
) -> Option<Intrinsics> {
    let k = &info.k;
    let (fx, fy, cx, cy) = (k[0], k[4], k[2], k[5]);
    if !(fx > 0.0 && fy > 0.0 && fx.is_finite() && fy.is_finite()) {
        d.note(
            table,
            "intrinsics",
            format!("intrinsics left out: {topic} has no calibration (K has fx {fx}, fy {fy})"),
        );
        return None;
    }
    let name = info.distortion_model.as_str();
    let model = if name.is_empty() && info.d.len() <= 5 {
        Some(LensModel::PlumbBob)
    } else {
        LensModel::from_ros_name(name)
    };
    let fitted = model.and_then(|m| Some((m, ros_coefficients(m, &info.d)?)));
    let (model, coefficients, note) = match fitted {
        Some((m, c)) if c.len() == info.d.len() => (
            m,
            c,
            format!(
                "from {topic} (K, D, {})",
                if name.is_empty() {
                    "no distortion model"
                } else {
                    name
                }
            ),
        ),
        Some((m, c)) => (
            m,
            c,
            format!(
                "from {topic} (K, D, plumb_bob; its zero coefficients past the fifth left out)"
            ),
        ),
        None => {
            d.note(
                table,
                "intrinsics",
                format!(
                    "intrinsics left out: {topic} uses the `{name}` model with {} coefficients, which the rig does not hold (plumb_bob 5, rational_polynomial 8, equidistant 4)",
                    info.d.len()
                ),
            );
            return None;
        }
    };
    d.note(table, "intrinsics", note);
    if (info.width, info.height) != size && info.width > 0 {
        d.note(
            table,
            "intrinsics",
            format!(
                "check: {topic} is for {} x {} images, the frames are {} x {}",
                info.width, info.height, size.0, size.1
            ),
        );
    }
    Intrinsics::with_model(fx, fy, cx, cy, model, coefficients).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lidar_models_from_their_own_figures() {
        for m in LIDAR_MODELS {
            let s = m.spec();
            assert_eq!(
                guess_lidar_model(s.angular_step_deg, Some(s.scan_rate_hz)),
                m
            );
            assert_eq!(guess_lidar_model(s.angular_step_deg * 1.03, None), m);
        }
    }

    #[test]
    fn camera_names_from_topics() {
        assert_eq!(camera_name("/usb_cam/image_raw"), "usb_cam");
        assert_eq!(camera_name("/camera/color/image_raw"), "camera_color");
        assert_eq!(camera_name("/image_raw"), "");
        assert_eq!(camera_name("/front/rgb"), "front_rgb");
        let mut taken = vec!["camera".to_string()];
        assert_eq!(unique_name("", "camera", &mut taken), "camera_2");
    }

    #[test]
    fn tf_chains_resolve_to_the_floor_frame_first() {
        let t = |x: f64, z: f64| {
            Pose3::from_parts(
                nalgebra::Translation3::new(x, 0.0, z),
                nalgebra::UnitQuaternion::identity(),
            )
        };
        let tree = TfTree(HashMap::from([
            ("base_link".into(), ("base_footprint".into(), t(0.0, 0.05))),
            ("laser_mount".into(), ("base_link".into(), t(0.1, 0.2))),
            (
                "laser".into(),
                ("/laser_mount".trim_start_matches('/').into(), t(0.02, 0.03)),
            ),
            ("loop_a".into(), ("loop_b".into(), t(0.0, 0.0))),
            ("loop_b".into(), ("loop_a".into(), t(0.0, 0.0))),
        ]));
        let (base, p, chain) = tree.resolve("/laser").unwrap();
        assert_eq!(base, "base_footprint");
        assert!((p.translation.vector - nalgebra::Vector3::new(0.12, 0.0, 0.28)).norm() < 1e-12);
        assert_eq!(
            chain_text(&chain),
            "base_footprint -> base_link -> laser_mount -> laser"
        );
        assert!(tree.resolve("loop_a").is_none());
        assert!(tree.resolve("nowhere").is_none());
    }
}
