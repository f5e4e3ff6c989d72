//! The on-disk layout of a V-board calibration session, and its truth file.
//!
//! ```text
//! DIR/session.toml          manifest: camera and LiDAR names, one [[pose]] per board pose
//! DIR/truth.toml            only for simulated sessions: true extrinsics and board poses
//! DIR/pose_000/camera.png   one image per pose, named after the camera
//! DIR/pose_000/lidar_low.json   {"scans": [LaserScan, ...]} for each LiDAR, ROS fields
//! ```
//!
//! Paths in the manifest are relative to DIR. The MCAP log of a later issue may replace this;
//! it was chosen to be readable with any tool and writable by hand from a user's own captures.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::camera::Intrinsics;
use crate::geometry::PoseRecord;
use crate::lidar2d::{LaserScan, LidarModel};
use crate::vboard::VBoard;

pub const MANIFEST: &str = "session.toml";
pub const TRUTH: &str = "truth.toml";
const FORMAT: &str = "lidarcam-vboard-session";

/// Errors reading or writing a session; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// A pose whose image or scans cannot be read: the calibration skips it (one bad view
    /// costs one view). The message holds the cause (not also a `source`, which would print
    /// it twice).
    #[error("pose {pose}: {error}")]
    PoseUnreadable {
        pose: usize,
        /// The pose's image, when it is the image that cannot be read.
        image: Option<PathBuf>,
        error: Box<SessionError>,
    },
    #[error("cannot read {path}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {path}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not a valid session manifest: {source}")]
    Manifest {
        path: PathBuf,
        #[source]
        source: toml::de::Error,
    },
    #[error("{path} is not a valid truth file: {source}")]
    Truth {
        path: PathBuf,
        #[source]
        source: toml::de::Error,
    },
    #[error("{path}: expected format `{FORMAT}` version 1, found `{format}` version {version}")]
    Format {
        path: PathBuf,
        format: String,
        version: u32,
    },
    #[error("cannot decode image {path}: {source}")]
    Image {
        path: PathBuf,
        #[source]
        source: crate::image_decode::ImageDecodeError,
    },
    #[error("cannot write image {path}: {source}")]
    ImageWrite {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("{path}: not a scan file (line {line}, column {column}): {reason}")]
    Scans {
        path: PathBuf,
        line: usize,
        column: usize,
        reason: String,
    },
    #[error("{path}: scan {index} has {ranges} ranges but {intensities} intensities")]
    ScanShape {
        path: PathBuf,
        index: usize,
        ranges: usize,
        intensities: usize,
    },
    #[error(
        "{path}: two poses have index {index} ({first} and {second}); each pose needs its own index"
    )]
    DuplicatePose {
        path: PathBuf,
        index: usize,
        first: PathBuf,
        second: PathBuf,
    },
    #[error("{path}: pose {pose} has no scans for LiDAR `{lidar}`")]
    MissingLidar {
        path: PathBuf,
        pose: usize,
        lidar: String,
    },
}

/// Files of one board pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseFiles {
    pub index: usize,
    /// The camera image (JPEG or PNG), relative to the session directory.
    pub image: String,
    /// Scan file per LiDAR name, relative to the session directory.
    pub scans: BTreeMap<String, String>,
}

/// The manifest, `session.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub camera: String,
    pub lidars: Vec<String>,
    #[serde(rename = "pose")]
    pub poses: Vec<PoseFiles>,
}

/// The contents of a scan file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanFile {
    pub scans: Vec<LaserScan>,
}

/// True values of a simulated session, `truth.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VBoardTruth {
    pub seed: u64,
    pub camera: String,
    pub intrinsics: Intrinsics,
    pub base_from_camera: PoseRecord,
    /// The board as built (its opening angle may differ slightly from the rig's).
    pub board: VBoard,
    #[serde(rename = "lidar")]
    pub lidars: Vec<LidarTruth>,
    #[serde(rename = "pose")]
    pub poses: Vec<BoardPoseTruth>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LidarTruth {
    pub name: String,
    pub model: LidarModel,
    pub base_from_lidar: PoseRecord,
    pub camera_from_lidar: PoseRecord,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoardPoseTruth {
    pub index: usize,
    pub base_from_board: PoseRecord,
}

/// The data of one pose.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseData {
    pub index: usize,
    pub image: RgbImage,
    /// Scans per LiDAR name.
    pub scans: BTreeMap<String, Vec<LaserScan>>,
}

/// A session on disk.
#[derive(Debug, Clone)]
pub struct Session {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub truth: Option<VBoardTruth>,
}

fn read_text(path: &Path) -> Result<String, SessionError> {
    std::fs::read_to_string(path).map_err(|source| SessionError::Read {
        path: path.into(),
        source,
    })
}

fn write_bytes(path: &Path, bytes: &[u8]) -> Result<(), SessionError> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|source| SessionError::Write {
            path: parent.into(),
            source,
        })?;
    }
    crate::output_file::write_atomic(path, bytes).map_err(|source| SessionError::Write {
        path: path.into(),
        source,
    })
}

/// Reads a scan file.
pub fn read_scans(path: &Path) -> Result<Vec<LaserScan>, SessionError> {
    let text = read_text(path)?;
    let file: ScanFile = serde_json::from_str(&text).map_err(|e| SessionError::Scans {
        path: path.into(),
        line: e.line(),
        column: e.column(),
        reason: e.to_string(),
    })?;
    for (index, s) in file.scans.iter().enumerate() {
        if s.ranges.len() != s.intensities.len() {
            return Err(SessionError::ScanShape {
                path: path.into(),
                index,
                ranges: s.ranges.len(),
                intensities: s.intensities.len(),
            });
        }
    }
    Ok(file.scans)
}

impl Session {
    /// Opens a session directory: reads the manifest and, if present, the truth file.
    pub fn open(dir: &Path) -> Result<Session, SessionError> {
        let path = dir.join(MANIFEST);
        let manifest: Manifest =
            toml::from_str(&read_text(&path)?).map_err(|source| SessionError::Manifest {
                path: path.clone(),
                source,
            })?;
        if manifest.format != FORMAT || manifest.version != 1 {
            return Err(SessionError::Format {
                path,
                format: manifest.format,
                version: manifest.version,
            });
        }
        // Poses are told apart (and their outputs named) by index: two with one index would
        // mix up their truth and overwrite each other's overlays.
        let mut seen: BTreeMap<usize, &PoseFiles> = BTreeMap::new();
        for pose in &manifest.poses {
            if let Some(first) = seen.insert(pose.index, pose) {
                return Err(SessionError::DuplicatePose {
                    path,
                    index: pose.index,
                    first: dir.join(&first.image),
                    second: dir.join(&pose.image),
                });
            }
        }
        let truth_path = dir.join(TRUTH);
        let truth = if truth_path.exists() {
            Some(toml::from_str(&read_text(&truth_path)?).map_err(|source| {
                SessionError::Truth {
                    path: truth_path,
                    source,
                }
            })?)
        } else {
            None
        };
        Ok(Session {
            dir: dir.into(),
            manifest,
            truth,
        })
    }

    /// The files a calibration reads: the manifest, the truth when present, each pose's image
    /// and scan files. Not the rest of the folder: a previous calibration's outputs there are
    /// for the next run to replace.
    pub fn input_files(&self) -> Vec<PathBuf> {
        let mut files = vec![self.dir.join(MANIFEST)];
        if self.truth.is_some() {
            files.push(self.dir.join(TRUTH));
        }
        for pose in &self.manifest.poses {
            files.push(self.dir.join(&pose.image));
            files.extend(pose.scans.values().map(|s| self.dir.join(s)));
        }
        files
    }

    /// Loads the image and scans of the `i`-th pose of the manifest. Any failure is a
    /// [`SessionError::PoseUnreadable`] naming the pose (and the image when it is the cause).
    pub fn load_pose(&self, i: usize) -> Result<PoseData, SessionError> {
        let files = &self.manifest.poses[i];
        let image_path = self.dir.join(&files.image);
        let unreadable = |image: Option<&Path>, error| SessionError::PoseUnreadable {
            pose: files.index,
            image: image.map(Path::to_path_buf),
            error: Box::new(error),
        };
        let bytes =
            crate::input::read_bounded(&image_path, crate::image_decode::MAX_IMAGE_FILE_BYTES)
                .map_err(|source| {
                    unreadable(
                        Some(&image_path),
                        SessionError::Read {
                            path: image_path.clone(),
                            source,
                        },
                    )
                })?;
        let image = crate::image_decode::decode_bytes(&bytes)
            .map_err(|source| {
                unreadable(
                    Some(&image_path),
                    SessionError::Image {
                        path: image_path.clone(),
                        source,
                    },
                )
            })?
            .into_rgb8();
        let mut scans = BTreeMap::new();
        for lidar in &self.manifest.lidars {
            let rel = files.scans.get(lidar).ok_or_else(|| {
                unreadable(
                    None,
                    SessionError::MissingLidar {
                        path: self.dir.join(MANIFEST),
                        pose: files.index,
                        lidar: lidar.clone(),
                    },
                )
            })?;
            let list = read_scans(&self.dir.join(rel)).map_err(|e| unreadable(None, e))?;
            scans.insert(lidar.clone(), list);
        }
        Ok(PoseData {
            index: files.index,
            image,
            scans,
        })
    }

    /// Writes a whole session (and its truth, when given) into `dir`.
    pub fn write(
        dir: &Path,
        camera: &str,
        lidars: &[String],
        poses: &[PoseData],
        truth: Option<&VBoardTruth>,
    ) -> Result<Session, SessionError> {
        let mut manifest = Manifest {
            format: FORMAT.into(),
            version: 1,
            camera: camera.into(),
            lidars: lidars.to_vec(),
            poses: Vec::new(),
        };
        for pose in poses {
            let sub = format!("pose_{:03}", pose.index);
            let image_rel = format!("{sub}/{camera}.png");
            let image_path = dir.join(&image_rel);
            if let Some(parent) = image_path.parent() {
                std::fs::create_dir_all(parent).map_err(|source| SessionError::Write {
                    path: parent.into(),
                    source,
                })?;
            }
            crate::output_file::save_image(&pose.image, &image_path).map_err(|source| {
                SessionError::ImageWrite {
                    path: image_path,
                    source,
                }
            })?;
            let mut scans = BTreeMap::new();
            for (lidar, list) in &pose.scans {
                let rel = format!("{sub}/{lidar}.json");
                let json = serde_json::to_vec(&ScanFile {
                    scans: list.clone(),
                })
                .expect("scans serialise");
                write_bytes(&dir.join(&rel), &json)?;
                scans.insert(lidar.clone(), rel);
            }
            manifest.poses.push(PoseFiles {
                index: pose.index,
                image: image_rel,
                scans,
            });
        }
        write_bytes(
            &dir.join(MANIFEST),
            toml::to_string(&manifest)
                .expect("manifest serialises")
                .as_bytes(),
        )?;
        if let Some(t) = truth {
            write_bytes(
                &dir.join(TRUTH),
                toml::to_string(t).expect("truth serialises").as_bytes(),
            )?;
        }
        Ok(Session {
            dir: dir.into(),
            manifest,
            truth: truth.cloned(),
        })
    }
}
