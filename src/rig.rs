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
    #[error("cannot write rig file {path}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

fn positive<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    let v = f64::deserialize(d)?;
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(serde::de::Error::custom(format!(
            "must be a positive number, got {v}"
        )))
    }
}

fn positive_u32<'de, D: Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    let v = u32::deserialize(d)?;
    if v > 0 {
        Ok(v)
    } else {
        Err(serde::de::Error::custom(
            "must be a positive integer, got 0",
        ))
    }
}

/// The mobile base.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaseSpec {
    /// Distance between the wheels' contact points, metres.
    #[serde(deserialize_with = "positive")]
    pub wheel_base_m: f64,
    /// Encoder ticks per metre of wheel travel.
    #[serde(deserialize_with = "positive")]
    pub ticks_per_metre: f64,
    /// Serial port of the base, such as `/dev/kobuki` (the udev rule's symlink).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub port: Option<String>,
    /// Where the odometry's heading comes from: `gyro` (default, as kobuki_node) or `encoders`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading: Option<crate::kobuki::odometry::HeadingSource>,
    /// Seconds from a frame leaving the base to its bytes being readable here, besides the
    /// serial line itself. Default: 0.001 (the FTDI latency timer the Kobuki's udev rule sets).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latency_s: Option<f64>,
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
    #[serde(deserialize_with = "positive")]
    pub height_m: f64,
    /// Pose of the LiDAR on the base (nominal until calibrated).
    pub base_from_lidar: PoseRecord,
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
    pub homography: [f64; 9],
    /// `ideal` or `raw`: which pixels `homography` maps to.
    pub homography_pixels: String,
    /// The 6-DoF extrinsic, when the camera's intrinsics were known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_from_lidar: Option<PoseRecord>,
    pub poses_used: usize,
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
    #[serde(deserialize_with = "positive_u32")]
    pub width: u32,
    #[serde(deserialize_with = "positive_u32")]
    pub height: u32,
    /// Intrinsics, if known. Without them only homographies can be calibrated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intrinsics: Option<Intrinsics>,
    /// Pose of the camera's optical frame on the base (nominal).
    pub base_from_camera: PoseRecord,
    /// Where frames come from when recording: a folder of PNG or JPEG images (played in name
    /// order), or a V4L2 device such as `/dev/video0`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
    /// Frame rate when recording. Default: 10.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fps: Option<f64>,
    /// Seconds from exposure to the frame being readable (`lidarcam run` subtracts it from the
    /// arrival time). Default: 0 for an image folder, one frame period for a V4L2 device.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latency_s: Option<f64>,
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
    pub reprojection_rms_px: f64,
}

/// A printed checkerboard target. `inner_cols` x `inner_rows` count inner corners, as OpenCV
/// does (a board of 10 x 7 squares has 9 x 6).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckerboardSpec {
    pub inner_cols: usize,
    pub inner_rows: usize,
    #[serde(deserialize_with = "positive")]
    pub square_m: f64,
    /// Light border around the squares, metres. Default 0.
    #[serde(default)]
    pub margin_m: f64,
}

impl Default for CheckerboardSpec {
    /// The paper's board: 10 x 7 squares of 50 mm (9 x 6 inner corners), 30 mm margin.
    fn default() -> Self {
        CheckerboardSpec {
            inner_cols: 9,
            inner_rows: 6,
            square_m: 0.05,
            margin_m: 0.03,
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

impl Rig {
    /// Parses and checks a rig from TOML text; `path` is only used in messages.
    pub fn from_toml_str(src: &str, path: &Path) -> Result<Rig, RigError> {
        let rig: Rig = toml::from_str(src).map_err(|source| RigError::Parse {
            path: path.into(),
            source,
        })?;
        rig.validate(src, path)?;
        Ok(rig)
    }

    /// Reads and checks a rig file.
    pub fn load(path: &Path) -> Result<Rig, RigError> {
        let src = std::fs::read_to_string(path).map_err(|source| RigError::Read {
            path: path.into(),
            source,
        })?;
        Self::from_toml_str(&src, path)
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
        std::fs::write(path, text).map_err(|source| RigError::Write {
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
        if let Some(b) = &self.checkerboard
            && (b.inner_cols < 2 || b.inner_rows < 2 || b.margin_m < 0.0)
        {
            return Err(invalid(
                "checkerboard.inner_cols",
                0,
                format!(
                    "a checkerboard needs at least 2 x 2 inner corners and a margin >= 0, got {} x {}, margin {}",
                    b.inner_cols, b.inner_rows, b.margin_m
                ),
            ));
        }
        if let Some(b) = &self.vboard {
            b.check()
                .map_err(|(key, reason)| invalid(&format!("vboard.{key}"), 0, reason))?;
        }
        Ok(())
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
    fn rig_round_trips_through_toml() {
        let rig = default_rig();
        let text = toml::to_string(&rig).unwrap();
        assert_eq!(Rig::from_toml_str(&text, Path::new("x")).unwrap(), rig);
    }
}
