//! The rig file: which sensors a robot carries, where they are, and the calibration targets.
//!
//! A rig is a TOML file (`calib/*.toml`, design.md section 3) with any number of `[[lidar2d]]`
//! and `[[camera]]` tables, an optional `[base]` and an optional `[vboard]`. Sensors are referred
//! to by `name` everywhere else. Calibration results are written back into the same format, in
//! an optional `calibration` table per LiDAR. Poses follow [`crate::geometry`].
//!
//! Errors name the file, the key and the line.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Deserializer, Serialize};

use crate::camera::{Intrinsics, PinholeCamera};
use crate::geometry::{Pose3, PoseRecord};
use crate::lidar2d::LidarModel;
use crate::lidar3d::Lidar3dModel;
use crate::vboard::VBoard;

/// Errors from reading or checking a rig file.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error("cannot read rig file {path}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Syntax errors, unknown or missing keys, bad values: toml's message names the line,
    /// column and key.
    #[error("rig file {path}: {source}")]
    Parse {
        path: PathBuf,
        #[source]
        source: toml::de::Error,
    },
    #[error("rig file {path}, line {line}: key `{key}`: {reason}")]
    Invalid {
        path: PathBuf,
        key: String,
        line: usize,
        reason: String,
    },
    #[error("rig file {path} has no {kind} named `{name}` (it has: {available})")]
    NoSuchSensor {
        path: PathBuf,
        kind: &'static str,
        name: String,
        available: String,
    },
    #[error(
        "rig file {path} declares nothing (no [base], [[lidar2d]], [[camera]] or [lidar3d]): \
         is it a rig file?"
    )]
    NoSensors { path: PathBuf },
    #[error("rig file {path}, camera `{camera}`: intrinsics_file {file}: {reason}")]
    IntrinsicsFile {
        path: PathBuf,
        camera: String,
        file: PathBuf,
        reason: String,
    },
    #[error("cannot write rig file {path}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// The largest rig file read: real ones are a few kB.
pub const MAX_RIG_BYTES: u64 = 16 << 20;

/// Widest or tallest camera image, pixels: beyond 16K a size is a typo, and every image
/// buffer is allocated from it.
pub const MAX_CAMERA_SIDE: u32 = 16384;
/// Most pixels of a camera image (50 megapixels: an 8K sensor is 33).
pub const MAX_CAMERA_PIXELS: u64 = 50_000_000;
/// Longest latency a sensor may declare, seconds: more is not a latency but a wrong unit.
pub const MAX_LATENCY_S: f64 = 60.0;
/// Highest camera frame rate a rig may declare.
pub const MAX_CAMERA_FPS: f64 = 1000.0;
/// Fastest serial line a rig may declare, baud.
pub const MAX_BAUD: u32 = 4_000_000;
/// Most inner corners of a checkerboard along one side.
pub const MAX_BOARD_CORNERS: usize = 64;

fn camera_side<'de, D: Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    let v = u32::deserialize(d)?;
    if (1..=MAX_CAMERA_SIDE).contains(&v) {
        Ok(v)
    } else {
        Err(serde::de::Error::custom(format!(
            "must be a whole number of pixels from 1 to {MAX_CAMERA_SIDE}, got {v}"
        )))
    }
}

/// The mobile base.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaseSpec {
    /// Distance between the wheels' contact points, metres.
    #[serde(deserialize_with = "crate::checked::positive")]
    pub wheel_base_m: f64,
    /// Encoder ticks per metre of wheel travel.
    #[serde(deserialize_with = "crate::checked::positive")]
    pub ticks_per_metre: f64,
    /// Serial port of the base, such as `/dev/kobuki` (the udev rule's symlink).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub port: Option<String>,
    /// Where the odometry's heading comes from: `gyro` (default, as kobuki_node) or `encoders`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading: Option<crate::kobuki::odometry::HeadingSource>,
    /// Seconds from a frame leaving the base to its bytes being readable here, besides the
    /// serial line itself. Default: 0.001 (the FTDI latency timer the Kobuki's udev rule sets).
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::checked::non_negative_opt"
    )]
    pub latency_s: Option<f64>,
    /// Odometry topic (`nav_msgs/Odometry`), as the driver names it. Default: `/odom`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub odom_topic: Option<String>,
    /// The fastest the base may be driven, m/s: faster commands are clamped to it, with a
    /// warning. Default: a Kobuki's 0.7.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::checked::positive_opt"
    )]
    pub max_linear_m_s: Option<f64>,
    /// The fastest the base may turn, rad/s. Default: a Kobuki's 180 deg/s (pi).
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::checked::positive_opt"
    )]
    pub max_angular_rad_s: Option<f64>,
}

/// The odometry topic of a rig without a `[base]` or without `odom_topic` (kobuki_node's).
pub const DEFAULT_ODOM_TOPIC: &str = "/odom";

impl BaseSpec {
    /// The odometry topic: the rig's `odom_topic`, or [`DEFAULT_ODOM_TOPIC`].
    pub fn odom_topic(&self) -> String {
        self.odom_topic
            .clone()
            .unwrap_or_else(|| DEFAULT_ODOM_TOPIC.to_string())
    }
}

/// A 2D LiDAR on the rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Lidar2dSpec {
    pub name: String,
    /// `a1`, `a2`, `a3` or `s1`. Default: `a1`.
    #[serde(default)]
    pub model: LidarModel,
    /// Serial port, such as `/dev/ttyUSB0` or a udev symlink.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub port: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub baud: Option<u32>,
    /// Device serial number, to tell identical LiDARs apart.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub serial: Option<String>,
    /// Height of the scan plane above the floor, metres (measured by the user).
    #[serde(deserialize_with = "crate::checked::positive")]
    pub height_m: f64,
    /// Pose of the LiDAR on the base (nominal until calibrated).
    pub base_from_lidar: PoseRecord,
    /// Scan topic (`sensor_msgs/LaserScan`), as the driver names it (`/scan`, `/scan_front`).
    /// Default: `/<name>/scan`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub topic: Option<String>,
    /// Result of a LiDAR-to-camera calibration, when one was made.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<LidarCalibration>,
}

/// What a V-board calibration found for one LiDAR.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LidarCalibration {
    /// The camera the LiDAR was calibrated to.
    pub camera: String,
    /// Scan plane (x, y, 1) in metres to pixels, row-major, last element 1. When the camera
    /// has intrinsics, it maps to ideal (undistorted) pixels: apply the lens distortion after
    /// it. Without intrinsics it maps to raw pixels.
    #[serde(deserialize_with = "crate::checked::finite_array")]
    pub homography: [f64; 9],
    /// `ideal` or `raw`: which pixels `homography` maps to.
    pub homography_pixels: String,
    /// The 6-DoF extrinsic, when the camera's intrinsics were known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_from_lidar: Option<PoseRecord>,
    pub poses_used: usize,
    #[serde(deserialize_with = "crate::checked::non_negative")]
    pub heldout_rms_px: f64,
}

/// A camera on the rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    pub name: String,
    /// TF frame of the optical frame. Default: `<name>_optical_frame`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_id: Option<String>,
    #[serde(deserialize_with = "camera_side")]
    pub width: u32,
    #[serde(deserialize_with = "camera_side")]
    pub height: u32,
    /// Intrinsics, if known. Without them only homographies can be calibrated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intrinsics: Option<Intrinsics>,
    /// Or the intrinsics from a file, relative to the rig's folder: a ROS camera_info YAML
    /// (as camera_calibration and `lidarcam calibrate intrinsics` write it) or a Kalibr
    /// camchain YAML. [`Rig::load`] reads it into `intrinsics` (and clears this, so a rig
    /// saved from it stands alone).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intrinsics_file: Option<PathBuf>,
    /// How the camera encodes light: `srgb` (what cameras and JPEG files carry) or `linear`
    /// (the default: linear data, as the simulator's `--camera linear` writes). The V-board's
    /// sub-pixel edges measure how much of a pixel the board covers, which needs linear light.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tone_curve: Option<crate::camera::ToneCurve>,
    /// Pose of the camera's optical frame on the base (nominal).
    pub base_from_camera: PoseRecord,
    /// Where frames come from when recording: a folder of PNG or JPEG images (played in name
    /// order), or a V4L2 device such as `/dev/video0`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
    /// Frame rate when recording. Default: 10.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::checked::positive_opt"
    )]
    pub fps: Option<f64>,
    /// Seconds from exposure to the frame being readable (`lidarcam run` subtracts it from the
    /// arrival time). Default: 0 for an image folder, one frame period for a V4L2 device.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::checked::non_negative_opt"
    )]
    pub latency_s: Option<f64>,
    /// Image topic as `ros2 topic list` shows it: the raw one (`/camera/color/image_raw`) or
    /// its `/compressed` sibling (`/usb_cam/image_raw/compressed`); either names both (see
    /// [`CameraSpec::topics`]). Default: `/<name>/image_raw`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub topic: Option<String>,
}

/// The two topics of one camera, as image_transport names them: raw `sensor_msgs/Image` on
/// `raw`, `sensor_msgs/CompressedImage` on `compressed` (`raw` + `/compressed`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraTopics {
    pub raw: String,
    pub compressed: String,
}

impl CameraTopics {
    /// From either topic of the pair.
    pub fn from_topic(topic: &str) -> CameraTopics {
        match topic.strip_suffix("/compressed") {
            Some(raw) => CameraTopics {
                raw: raw.to_string(),
                compressed: topic.to_string(),
            },
            None => CameraTopics {
                raw: topic.to_string(),
                compressed: format!("{topic}/compressed"),
            },
        }
    }

    /// Whether `topic` is one of the pair.
    pub fn contains(&self, topic: &str) -> bool {
        topic == self.raw || topic == self.compressed
    }
}

impl CameraSpec {
    pub fn frame_id(&self) -> String {
        self.frame_id
            .clone()
            .unwrap_or_else(|| format!("{}_optical_frame", self.name))
    }

    /// The camera model, when intrinsics are known.
    pub fn model(&self) -> Option<PinholeCamera> {
        self.intrinsics
            .map(|i| PinholeCamera::new(self.width, self.height, i))
    }

    /// The camera's image topics: from the rig's `topic`, or `/<name>/image_raw` and
    /// `/<name>/image_raw/compressed`.
    pub fn topics(&self) -> CameraTopics {
        match &self.topic {
            Some(t) => CameraTopics::from_topic(t),
            None => CameraTopics::from_topic(&format!("/{}/image_raw", self.name)),
        }
    }
}

/// A 3D LiDAR on the rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Lidar3dSpec {
    pub name: String,
    /// `avia`, `spinning-32` or `spinning-128`.
    pub model: Lidar3dModel,
    /// TF frame of the point clouds. Default: the name.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_id: Option<String>,
    /// Nominal mounting on the base, if known (the calibration does not use it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_from_lidar: Option<PoseRecord>,
    /// Point cloud topic (`sensor_msgs/PointCloud2`), as the driver names it
    /// (`/livox/lidar`, `/velodyne_points`). Default: `/<name>/points`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub topic: Option<String>,
    /// Result of a checkerboard calibration to a camera, when one was made.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<Lidar3dCalibration>,
}

/// What a checkerboard calibration found for the 3D LiDAR.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Lidar3dCalibration {
    pub camera: String,
    pub camera_from_lidar: PoseRecord,
    pub shots_used: usize,
    pub corners_used: usize,
    /// Reprojection error of the matched corners under the fit.
    #[serde(deserialize_with = "crate::checked::non_negative")]
    pub reprojection_rms_px: f64,
}

/// A printed checkerboard target. `inner_cols` x `inner_rows` count inner corners, as OpenCV
/// does (a board of 10 x 7 squares has 9 x 6).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckerboardSpec {
    pub inner_cols: usize,
    pub inner_rows: usize,
    #[serde(deserialize_with = "crate::checked::positive")]
    pub square_m: f64,
    /// Light border around the squares, metres. Default 0.
    #[serde(default, deserialize_with = "crate::checked::non_negative")]
    pub margin_m: f64,
    /// The panel the print is mounted on: its size along the pattern's columns (the long
    /// side, corner index i) and rows, metres. Default: the print itself (squares plus
    /// margin). A sparse LiDAR (VLP-16) finds the board by this outline.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::checked::positive_opt"
    )]
    pub board_width_m: Option<f64>,
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::checked::positive_opt"
    )]
    pub board_height_m: Option<f64>,
    /// The pattern's centre from the panel's centre, along the pattern's columns and rows,
    /// metres. Default [0, 0].
    #[serde(default, skip_serializing_if = "is_zero_offset")]
    pub pattern_offset_m: [f64; 2],
}

fn is_zero_offset(o: &[f64; 2]) -> bool {
    *o == [0.0, 0.0]
}

impl CheckerboardSpec {
    /// The pattern's extent, squares and margin, in board coordinates (corner (i, j) at
    /// (i s, j s)): (x0, y0, x1, y1).
    pub fn print_outline(&self) -> [f64; 4] {
        let (s, m) = (self.square_m, self.margin_m);
        [
            -s - m,
            -s - m,
            self.inner_cols as f64 * s + m,
            self.inner_rows as f64 * s + m,
        ]
    }

    /// The panel's extent in board coordinates (x0, y0, x1, y1): the print's when the rig
    /// gives no panel size.
    pub fn panel_outline(&self) -> [f64; 4] {
        let print = self.print_outline();
        let (w, h) = (
            self.board_width_m.unwrap_or(print[2] - print[0]),
            self.board_height_m.unwrap_or(print[3] - print[1]),
        );
        let s = self.square_m;
        let pattern_centre = [
            (self.inner_cols - 1) as f64 * s / 2.0,
            (self.inner_rows - 1) as f64 * s / 2.0,
        ];
        let cx = pattern_centre[0] - self.pattern_offset_m[0];
        let cy = pattern_centre[1] - self.pattern_offset_m[1];
        [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0]
    }

    /// Whether the rig says the print sits on a larger panel.
    pub fn has_panel(&self) -> bool {
        self.board_width_m.is_some() || self.board_height_m.is_some()
    }
}

impl Default for CheckerboardSpec {
    /// The paper's board: 10 x 7 squares of 50 mm (9 x 6 inner corners), 30 mm margin.
    fn default() -> Self {
        CheckerboardSpec {
            inner_cols: 9,
            inner_rows: 6,
            square_m: 0.05,
            margin_m: 0.03,
            board_width_m: None,
            board_height_m: None,
            pattern_offset_m: [0.0, 0.0],
        }
    }
}

/// A whole rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rig {
    #[serde(default)]
    pub name: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base: Option<BaseSpec>,
    #[serde(default, rename = "lidar2d")]
    pub lidars: Vec<Lidar2dSpec>,
    #[serde(default, rename = "camera")]
    pub cameras: Vec<CameraSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lidar3d: Option<Lidar3dSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vboard: Option<VBoard>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkerboard: Option<CheckerboardSpec>,
}

/// The line (1-based) of the `nth` (0-based) occurrence of `key = ...` in a TOML source.
fn line_of_key(src: &str, key: &str, nth: usize) -> usize {
    src.lines()
        .enumerate()
        .filter(|(_, l)| {
            let t = l.trim_start();
            t.strip_prefix(key)
                .is_some_and(|rest| rest.trim_start().starts_with('='))
                || t.starts_with(&format!("[{key}]"))
                || t.starts_with(&format!("[[{key}]]"))
        })
        .nth(nth)
        .map(|(i, _)| i + 1)
        .unwrap_or(1)
}

/// The line (1-based) of the first `key = "value"` in a TOML source (inline tables too), or
/// of the first `key = ...` when the value is not found as written.
fn line_of_value(src: &str, key: &str, value: &str) -> usize {
    find_value_line(src, key, value, 0).unwrap_or_else(|| line_of_key(src, key, 0))
}

/// As [`line_of_value`], searching from line `after` + 1 on, without the fallback.
fn find_value_line(src: &str, key: &str, value: &str, after: usize) -> Option<usize> {
    let quoted = toml::Value::String(value.to_string()).to_string();
    src.lines()
        .enumerate()
        .skip(after)
        .find(|(_, l)| {
            l.split([',', '{']).any(|part| {
                part.trim_start()
                    .strip_prefix(key)
                    .and_then(|rest| rest.trim_start().strip_prefix('='))
                    .is_some_and(|v| v.trim().trim_end_matches('}').trim() == quoted)
            })
        })
        .map(|(i, _)| i + 1)
}

/// Why a topic name cannot be one a ROS driver publishes, if it cannot (ROS name rules:
/// absolute as logs store it, parts of letters, digits and `_`).
fn topic_problem(topic: &str) -> Option<String> {
    if !topic.starts_with('/') {
        return Some(format!(
            "topic `{topic}` must be absolute (start with `/`), as logs store it"
        ));
    }
    if topic.len() < 2 || topic.ends_with('/') || topic.contains("//") {
        return Some(format!("topic `{topic}` has an empty name part"));
    }
    topic
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '/')))
        .map(|c| format!("topic `{topic}` has `{c}`; ROS names use letters, digits, `_` and `/`"))
}

impl Rig {
    /// States `curve` as the tone curve of every camera (a simulated rig whose camera profile
    /// is known).
    pub fn set_tone_curve(&mut self, curve: crate::camera::ToneCurve) {
        for camera in &mut self.cameras {
            camera.tone_curve = Some(curve);
        }
    }

    /// Parses and checks a rig from TOML text; `path` is only used in messages.
    pub fn from_toml_str(src: &str, path: &Path) -> Result<Rig, RigError> {
        let rig: Rig = toml::from_str(src).map_err(|source| {
            // A value one of the number checks refused: say which key, on which line.
            let at_key = source
                .span()
                .filter(|_| crate::checked::is_value_check(source.message()))
                .and_then(|span| crate::checked::toml_key_at(src, span.start));
            match at_key {
                Some((key, line)) => RigError::Invalid {
                    path: path.into(),
                    key,
                    line,
                    reason: source.message().trim().to_string(),
                },
                None => RigError::Parse {
                    path: path.into(),
                    source,
                },
            }
        })?;
        rig.validate(src, path)?;
        Ok(rig)
    }

    /// Reads and checks a rig file.
    pub fn load(path: &Path) -> Result<Rig, RigError> {
        // Bounded: a rig is a few kB, and `/dev/zero` given as one must not be read to its end.
        let bytes =
            crate::input::read_bounded(path, MAX_RIG_BYTES).map_err(|source| RigError::Read {
                path: path.into(),
                source,
            })?;
        let src = String::from_utf8(bytes).map_err(|e| RigError::Read {
            path: path.into(),
            source: std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!(
                    "not UTF-8 text (byte {} is not valid UTF-8): a rig is a TOML file",
                    e.utf8_error().valid_up_to()
                ),
            ),
        })?;
        let mut rig = Self::from_toml_str(&src, path)?;
        rig.read_intrinsics_files(&src, path)?;
        if rig.lidars.is_empty()
            && rig.cameras.is_empty()
            && rig.lidar3d.is_none()
            && rig.base.is_none()
        {
            return Err(RigError::NoSensors { path: path.into() });
        }
        Ok(rig)
    }

    /// Reads each camera's `intrinsics_file` (relative to the rig's folder) into its
    /// `intrinsics`.
    fn read_intrinsics_files(&mut self, src: &str, path: &Path) -> Result<(), RigError> {
        for (i, cam) in self.cameras.iter_mut().enumerate() {
            let Some(file) = cam.intrinsics_file.take() else {
                continue;
            };
            if cam.intrinsics.is_some() {
                return Err(RigError::Invalid {
                    path: path.into(),
                    key: "intrinsics_file".into(),
                    line: line_of_key(src, "intrinsics_file", i),
                    reason: format!(
                        "camera `{}` has both `intrinsics` and `intrinsics_file`: give one",
                        cam.name
                    ),
                });
            }
            let full = match path.parent() {
                Some(dir) if file.is_relative() => dir.join(&file),
                _ => file.clone(),
            };
            let err = |reason: String| RigError::IntrinsicsFile {
                path: path.into(),
                camera: cam.name.clone(),
                file: full.clone(),
                reason,
            };
            // Bounded as the rig is: a calibration file is a few hundred bytes.
            let bytes = crate::input::read_bounded(&full, 1 << 20)
                .map_err(|e| err(format!("cannot read it: {e}")))?;
            let text = String::from_utf8(bytes)
                .map_err(|_| err("not UTF-8 text: a YAML file is expected".into()))?;
            let topics = cam.topics();
            let calibration = crate::camera_info::parse_calibration_yaml(
                &text,
                &[topics.raw.as_str(), topics.compressed.as_str()],
            )
            .map_err(err)?;
            if (calibration.width, calibration.height) != (cam.width, cam.height) {
                return Err(err(format!(
                    "it is for {} x {} images ({}), the rig's camera is {} x {}",
                    calibration.width,
                    calibration.height,
                    calibration.format,
                    cam.width,
                    cam.height
                )));
            }
            cam.intrinsics = Some(calibration.intrinsics);
        }
        Ok(())
    }

    /// Writes the rig as TOML, with a header comment.
    pub fn save(&self, path: &Path, header: &str) -> Result<(), RigError> {
        let body = toml::to_string(self).expect("a rig always serialises");
        let text: String = header
            .lines()
            .map(|l| format!("# {l}\n"))
            .collect::<String>()
            + "\n"
            + &body;
        crate::output_file::write_atomic(path, text).map_err(|source| RigError::Write {
            path: path.into(),
            source,
        })
    }

    fn validate(&self, src: &str, path: &Path) -> Result<(), RigError> {
        let invalid = |key: &str, nth: usize, reason: String| RigError::Invalid {
            path: path.into(),
            key: key.into(),
            line: line_of_key(src, key.rsplit('.').next().unwrap_or(key), nth),
            reason,
        };
        let mut names: Vec<&str> = Vec::new();
        let sensors = self
            .lidars
            .iter()
            .map(|l| &l.name)
            .chain(self.cameras.iter().map(|c| &c.name))
            .chain(self.lidar3d.iter().map(|l| &l.name));
        for (i, name) in sensors.enumerate() {
            if name.is_empty() {
                return Err(invalid("name", i, "sensor names must not be empty".into()));
            }
            if names.contains(&name.as_str()) {
                return Err(invalid(
                    "name",
                    i,
                    format!("sensor name `{name}` is used twice"),
                ));
            }
            names.push(name);
        }
        for (i, l) in self.lidars.iter().enumerate() {
            l.base_from_lidar.to_pose().map_err(|e| {
                invalid(
                    &format!("lidar2d.{}.base_from_lidar", l.name),
                    i,
                    e.to_string(),
                )
            })?;
        }
        for (i, c) in self.cameras.iter().enumerate() {
            c.base_from_camera.to_pose().map_err(|e| {
                invalid(
                    &format!("camera.{}.base_from_camera", c.name),
                    i,
                    e.to_string(),
                )
            })?;
            if let Some(k) = &c.intrinsics
                && !(k.fx > 0.0 && k.fy > 0.0 && k.fx.is_finite() && k.fy.is_finite())
            {
                return Err(invalid(
                    "fx",
                    i,
                    format!(
                        "focal lengths must be positive, got fx {} fy {}",
                        k.fx, k.fy
                    ),
                ));
            }
            let pixels = c.width as u64 * c.height as u64;
            if pixels > MAX_CAMERA_PIXELS {
                return Err(invalid(
                    &format!("camera.{}.width", c.name),
                    i,
                    format!(
                        "{} x {} is {pixels} pixels; at most {MAX_CAMERA_PIXELS} (50 megapixels)",
                        c.width, c.height
                    ),
                ));
            }
        }
        // Upper bounds the deserialiser does not know: the nth occurrence of the key among
        // the sensors that give it, for its line.
        let camera_fps = self.cameras.iter().filter_map(|c| c.fps.map(|v| (c, v)));
        for (nth, (c, fps)) in camera_fps.enumerate() {
            if fps > MAX_CAMERA_FPS {
                return Err(invalid(
                    &format!("camera.{}.fps", c.name),
                    nth,
                    format!("must be at most {MAX_CAMERA_FPS} frames per second, got {fps}"),
                ));
            }
        }
        let latencies = self
            .base
            .iter()
            .filter_map(|b| b.latency_s.map(|v| ("base".to_string(), v)))
            .chain(
                self.cameras
                    .iter()
                    .filter_map(|c| c.latency_s.map(|v| (format!("camera.{}", c.name), v))),
            );
        for (nth, (owner, latency)) in latencies.enumerate() {
            if latency > MAX_LATENCY_S {
                return Err(invalid(
                    &format!("{owner}.latency_s"),
                    nth,
                    format!("must be at most {MAX_LATENCY_S} seconds, got {latency}"),
                ));
            }
        }
        let bauds = self.lidars.iter().filter_map(|l| l.baud.map(|b| (l, b)));
        for (nth, (l, baud)) in bauds.enumerate() {
            if !(1..=MAX_BAUD).contains(&baud) {
                return Err(invalid(
                    &format!("lidar2d.{}.baud", l.name),
                    nth,
                    format!("must be from 1 to {MAX_BAUD}, got {baud}"),
                ));
            }
        }
        if let Some(l) = &self.lidar3d {
            for (key, pose) in [
                ("base_from_lidar", l.base_from_lidar.as_ref()),
                (
                    "camera_from_lidar",
                    l.calibration.as_ref().map(|c| &c.camera_from_lidar),
                ),
            ] {
                if let Some(p) = pose {
                    p.to_pose()
                        .map_err(|e| invalid(&format!("lidar3d.{key}"), 0, e.to_string()))?;
                }
            }
        }
        // Topics: well formed, and no two sensors on one topic.
        let given = self
            .lidars
            .iter()
            .filter_map(|l| l.topic.as_ref().map(|t| ("topic", t)))
            .chain(
                self.cameras
                    .iter()
                    .filter_map(|c| c.topic.as_ref().map(|t| ("topic", t))),
            )
            .chain(
                self.lidar3d
                    .iter()
                    .filter_map(|l| l.topic.as_ref().map(|t| ("topic", t))),
            )
            .chain(
                self.base
                    .iter()
                    .filter_map(|b| b.odom_topic.as_ref().map(|t| ("odom_topic", t))),
            );
        for (key, topic) in given {
            if let Some(reason) = topic_problem(topic) {
                return Err(RigError::Invalid {
                    path: path.into(),
                    key: key.into(),
                    line: line_of_value(src, key, topic),
                    reason,
                });
            }
        }
        let all = self.topics();
        for (i, (key, topic)) in all.iter().enumerate() {
            if let Some((other, _)) = all[..i].iter().find(|(k, t)| t == topic && k != key) {
                // The later sensor's line: where it names the topic (either of a camera's
                // pair) after its `name`, else its `name` (its topic is the default).
                let (table, rest) = key.split_once('.').unwrap_or((key, ""));
                let (sensor, bare) = rest.rsplit_once('.').unwrap_or(("", rest));
                let start = if table == "base" {
                    line_of_key(src, "base", 0)
                } else {
                    find_value_line(src, "name", sensor, 0).unwrap_or(1)
                };
                let pair = CameraTopics::from_topic(topic);
                let line = [topic.as_str(), pair.raw.as_str(), pair.compressed.as_str()]
                    .iter()
                    .find_map(|t| find_value_line(src, bare, t, start - 1))
                    .unwrap_or(start);
                return Err(RigError::Invalid {
                    path: path.into(),
                    key: key.clone(),
                    line,
                    reason: format!(
                        "topic `{topic}` is also `{other}`'s; each sensor needs its own"
                    ),
                });
            }
        }
        if let Some(b) = &self.checkerboard {
            for (key, n) in [("inner_cols", b.inner_cols), ("inner_rows", b.inner_rows)] {
                if !(2..=MAX_BOARD_CORNERS).contains(&n) {
                    return Err(invalid(
                        &format!("checkerboard.{key}"),
                        0,
                        format!(
                            "a checkerboard needs 2 to {MAX_BOARD_CORNERS} inner corners a side, got {} x {}",
                            b.inner_cols, b.inner_rows
                        ),
                    ));
                }
            }
            // The print must lie on its panel (a millimetre of slack for rounded sizes).
            let (print, panel) = (b.print_outline(), b.panel_outline());
            let inside = panel[0] <= print[0] + 1e-3
                && panel[1] <= print[1] + 1e-3
                && panel[2] >= print[2] - 1e-3
                && panel[3] >= print[3] - 1e-3;
            if !inside || !b.pattern_offset_m.iter().all(|v| v.is_finite()) {
                let key = if b.pattern_offset_m != [0.0, 0.0] {
                    "checkerboard.pattern_offset_m"
                } else if b.board_width_m.is_some() {
                    "checkerboard.board_width_m"
                } else {
                    "checkerboard.board_height_m"
                };
                return Err(invalid(
                    key,
                    0,
                    format!(
                        "the print ({:.3} x {:.3} m: squares and margin) does not fit on the {:.3} x {:.3} m panel at offset [{}, {}]",
                        print[2] - print[0],
                        print[3] - print[1],
                        panel[2] - panel[0],
                        panel[3] - panel[1],
                        b.pattern_offset_m[0],
                        b.pattern_offset_m[1]
                    ),
                ));
            }
        }
        if let Some(b) = &self.vboard {
            b.check()
                .map_err(|(key, reason)| invalid(&format!("vboard.{key}"), 0, reason))?;
        }
        Ok(())
    }

    /// The odometry topic: the base's `odom_topic`, or [`DEFAULT_ODOM_TOPIC`].
    pub fn odom_topic(&self) -> String {
        self.base
            .as_ref()
            .map_or_else(|| DEFAULT_ODOM_TOPIC.to_string(), BaseSpec::odom_topic)
    }

    /// Every topic the rig names or defaults to, with the key that names it (for messages):
    /// `(key, topic)`, a camera once per topic of its pair.
    pub fn topics(&self) -> Vec<(String, String)> {
        let mut out = Vec::new();
        for l in &self.lidars {
            out.push((format!("lidar2d.{}.topic", l.name), l.topic()));
        }
        for c in &self.cameras {
            let t = c.topics();
            out.push((format!("camera.{}.topic", c.name), t.raw));
            out.push((format!("camera.{}.topic", c.name), t.compressed));
        }
        if let Some(l) = &self.lidar3d {
            out.push((format!("lidar3d.{}.topic", l.name), l.topic()));
        }
        out.push(("base.odom_topic".to_string(), self.odom_topic()));
        out
    }

    fn names<'a>(it: impl Iterator<Item = &'a String>) -> String {
        it.map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
    }

    /// The LiDAR named `name`.
    pub fn lidar(&self, name: &str, path: &Path) -> Result<&Lidar2dSpec, RigError> {
        self.lidars
            .iter()
            .find(|l| l.name == name)
            .ok_or_else(|| RigError::NoSuchSensor {
                path: path.into(),
                kind: "lidar2d",
                name: name.into(),
                available: Self::names(self.lidars.iter().map(|l| &l.name)),
            })
    }

    /// The camera named `name`.
    pub fn camera(&self, name: &str, path: &Path) -> Result<&CameraSpec, RigError> {
        self.cameras
            .iter()
            .find(|c| c.name == name)
            .ok_or_else(|| RigError::NoSuchSensor {
                path: path.into(),
                kind: "camera",
                name: name.into(),
                available: Self::names(self.cameras.iter().map(|c| &c.name)),
            })
    }
}

impl Lidar2dSpec {
    pub fn base_from_lidar(&self) -> Pose3 {
        self.base_from_lidar
            .to_pose()
            .expect("checked when the rig was loaded")
    }

    /// The scan topic: the rig's `topic`, or `/<name>/scan`.
    pub fn topic(&self) -> String {
        self.topic
            .clone()
            .unwrap_or_else(|| format!("/{}/scan", self.name))
    }
}

impl Lidar3dSpec {
    /// The point cloud topic: the rig's `topic`, or `/<name>/points`.
    pub fn topic(&self) -> String {
        self.topic
            .clone()
            .unwrap_or_else(|| format!("/{}/points", self.name))
    }
}

impl CameraSpec {
    pub fn base_from_camera(&self) -> Pose3 {
        self.base_from_camera
            .to_pose()
            .expect("checked when the rig was loaded")
    }
}

/// The default rig, embedded so that the demo runs anywhere.
pub const DEFAULT_RIG_TOML: &str = include_str!("../calib/kobuki-two-rplidar.toml");

/// Parses the embedded default rig.
pub fn default_rig() -> Rig {
    Rig::from_toml_str(DEFAULT_RIG_TOML, Path::new("calib/kobuki-two-rplidar.toml"))
        .expect("the embedded rig is valid")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_rig_has_the_named_sensors() {
        let rig = default_rig();
        let p = Path::new("x");
        assert!((rig.lidar("lidar_low", p).unwrap().height_m - 0.12).abs() < 1e-12);
        assert!((rig.lidar("lidar_high", p).unwrap().height_m - 0.42).abs() < 1e-12);
        let cam = rig.camera("camera", p).unwrap();
        assert_eq!((cam.width, cam.height), (640, 480));
        assert!(cam.intrinsics.is_some());
        assert!((cam.base_from_camera().translation.vector.z - 0.27).abs() < 0.02);
        assert!(rig.vboard.is_some());
        assert!(
            rig.lidar("nope", p)
                .unwrap_err()
                .to_string()
                .contains("lidar_low, lidar_high")
        );
    }

    #[test]
    fn unknown_key_names_key_and_line() {
        let src = DEFAULT_RIG_TOML.replacen("height_m = 0.42", "heigth_m = 0.42", 1);
        let line = src.lines().position(|l| l.contains("heigth_m")).unwrap() + 1;
        let msg = Rig::from_toml_str(&src, Path::new("rig.toml"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("heigth_m"), "{msg}");
        assert!(msg.contains(&format!("line {line}")), "{msg}");
    }

    #[test]
    fn bad_value_names_line() {
        let src = DEFAULT_RIG_TOML.replacen("height_m = 0.12", "height_m = -0.12", 1);
        let line = src
            .lines()
            .position(|l| l.contains("height_m = -0.12"))
            .unwrap()
            + 1;
        let msg = Rig::from_toml_str(&src, Path::new("rig.toml"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("positive"), "{msg}");
        assert!(msg.contains(&format!("line {line}")), "{msg}");
    }

    #[test]
    fn duplicate_name_and_bad_board_are_refused() {
        let src = DEFAULT_RIG_TOML.replacen("name = \"lidar_high\"", "name = \"lidar_low\"", 1);
        let err = Rig::from_toml_str(&src, Path::new("rig.toml")).unwrap_err();
        assert!(
            matches!(&err, RigError::Invalid { key, line, .. } if key == "name" && *line > 1),
            "{err}"
        );
        let src = DEFAULT_RIG_TOML.replacen("top_width_m = 1.0", "top_width_m = 0.18", 1);
        let msg = Rig::from_toml_str(&src, Path::new("rig.toml"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("vboard.top_width_m"), "{msg}");
    }

    #[test]
    fn topics_default_to_the_sensor_names() {
        let rig = default_rig();
        let p = Path::new("x");
        assert_eq!(
            rig.lidar("lidar_low", p).unwrap().topic(),
            "/lidar_low/scan"
        );
        let t = rig.camera("camera", p).unwrap().topics();
        assert_eq!(t.raw, "/camera/image_raw");
        assert_eq!(t.compressed, "/camera/image_raw/compressed");
        assert_eq!(rig.odom_topic(), "/odom");
        let no_base = Rig {
            base: None,
            ..rig.clone()
        };
        assert_eq!(no_base.odom_topic(), "/odom");
    }

    /// The default rig with each sensor's topic set as a real driver names it.
    fn renamed(camera_topic: &str) -> String {
        DEFAULT_RIG_TOML
            .replacen(
                "heading = \"gyro\"",
                "heading = \"gyro\"\nodom_topic = \"/kobuki/odom\"",
                1,
            )
            .replacen(
                "height_m = 0.12",
                "height_m = 0.12\ntopic = \"/scan_front\"",
                1,
            )
            .replacen("height_m = 0.42", "height_m = 0.42\ntopic = \"/scan\"", 1)
            .replacen(
                "height = 480",
                &format!("height = 480\ntopic = \"{camera_topic}\""),
                1,
            )
    }

    #[test]
    fn topics_as_the_rig_names_them() {
        let p = Path::new("x");
        for given in ["/usb_cam/image_raw/compressed", "/usb_cam/image_raw"] {
            let rig = Rig::from_toml_str(&renamed(given), p).unwrap();
            assert_eq!(rig.lidar("lidar_low", p).unwrap().topic(), "/scan_front");
            assert_eq!(rig.lidar("lidar_high", p).unwrap().topic(), "/scan");
            assert_eq!(rig.odom_topic(), "/kobuki/odom");
            let t = rig.camera("camera", p).unwrap().topics();
            assert_eq!(
                t,
                CameraTopics {
                    raw: "/usb_cam/image_raw".into(),
                    compressed: "/usb_cam/image_raw/compressed".into()
                },
                "{given}"
            );
            assert!(t.contains(given));
            // The topics survive a save and load.
            let text = toml::to_string(&rig).unwrap();
            assert_eq!(Rig::from_toml_str(&text, p).unwrap(), rig);
        }
    }

    #[test]
    fn bad_or_shared_topics_name_key_and_line() {
        let line_of =
            |src: &str, needle: &str| src.lines().position(|l| l.contains(needle)).unwrap() + 1;
        for (bad, why) in [
            ("scan", "absolute"),
            ("/scan/", "empty name part"),
            ("/scan front", "has ` `"),
        ] {
            let src = renamed("/cam/image_raw").replacen("\"/scan\"", &format!("\"{bad}\""), 1);
            let err = Rig::from_toml_str(&src, Path::new("rig.toml")).unwrap_err();
            let msg = err.to_string();
            assert!(msg.contains(why), "{msg}");
            let want = line_of(&src, &format!("topic = \"{bad}\""));
            assert!(
                matches!(&err, RigError::Invalid { key, line, .. } if key == "topic" && *line == want),
                "{msg} (want line {want})"
            );
        }
        // Two LiDARs on one topic: the second one's line.
        let src = renamed("/cam/image_raw").replacen("\"/scan_front\"", "\"/scan\"", 1);
        let err = Rig::from_toml_str(&src, Path::new("rig.toml")).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("`/scan`") && msg.contains("lidar2d.lidar_low.topic"),
            "{msg}"
        );
        let second = src.match_indices("topic = \"/scan\"").nth(1).unwrap().0;
        let want = src[..second].lines().count() + 1;
        assert!(
            msg.contains(&format!("line {want}")),
            "{msg} (want line {want})"
        );
        // A camera whose compressed topic is a LiDAR's default one is refused too.
        let src = DEFAULT_RIG_TOML.replacen(
            "height = 480",
            "height = 480\ntopic = \"/lidar_low/scan/compressed\"",
            1,
        );
        let msg = Rig::from_toml_str(&src, Path::new("rig.toml"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("`/lidar_low/scan`"), "{msg}");
        assert!(
            msg.contains(&format!("line {}", line_of(&src, "topic = "))),
            "{msg}"
        );
        // An unknown key next to the topics is still refused.
        let src = renamed("/cam/image_raw").replacen("topic = \"/scan\"", "topics = \"/scan\"", 1);
        let msg = Rig::from_toml_str(&src, Path::new("rig.toml"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("topics"), "{msg}");
    }

    #[test]
    fn rig_round_trips_through_toml() {
        let rig = default_rig();
        let text = toml::to_string(&rig).unwrap();
        assert_eq!(Rig::from_toml_str(&text, Path::new("x")).unwrap(), rig);
    }
}
