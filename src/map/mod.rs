//! The 3D map builder (design.md section 5): objects seen by the camera and both 2D LiDARs,
//! their footprints, heights and virtual points, placed in the world with odometry and fused
//! across frames.
//!
//! Frames: the world is `odom` (REP-103, z up, the floor at z = 0). Heights are above the floor.
//!
//! Not for: calibration (see [`crate::calib`]) or contour detection (see [`crate::contour`]).

use serde::Serialize;

/// Where a map point comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PointSource {
    /// A 2D LiDAR return, placed in the world.
    Lidar = 0,
    /// A virtual point filling an object's contour.
    Virtual = 1,
}

/// A point of the map, world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapPoint {
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub source: PointSource,
}

/// One object as one frame saw it, world frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObjectObservation {
    pub frame: usize,
    pub stamp_s: f64,
    /// Centre of the footprint on the floor, metres.
    pub position_m: [f64; 2],
    /// Direction the seen face looks towards (its outward normal, towards the robot), radians
    /// from world +x.
    pub yaw_rad: f64,
    /// Width of the seen face, metres.
    pub width_m: f64,
    /// Height by the two LiDARs' proportion factor, when both hit the object.
    pub height_m: Option<f64>,
    /// Height by intersecting the contour's top pixels' rays with the object's face (needs
    /// the 6-DoF extrinsic).
    pub height_ray_m: Option<f64>,
    /// LiDAR hits inside the contour, per LiDAR name.
    pub lidar_hits: Vec<(String, usize)>,
    /// Mean colour of the object's pixels.
    pub rgb: [u8; 3],
}

/// Spread (standard deviation over frames) of a fused object's estimates.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct ObjectSpread {
    pub position_m: f64,
    pub yaw_rad: f64,
    pub width_m: f64,
    pub height_m: Option<f64>,
    pub height_ray_m: Option<f64>,
}

/// Which method gave an object's height.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum HeightMethod {
    /// The paper's: both LiDARs hit the object, so the proportion factor applies.
    ProportionFactor,
    /// Pixel rays intersected with the object's face (needs the 6-DoF extrinsic).
    Ray,
    /// Neither could apply.
    None,
}

/// One pose of the robot's path, world frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PathPose {
    pub stamp_s: f64,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// One physical object of the map: its observations fused.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MapObject {
    pub id: usize,
    /// Centre of the footprint on the floor (world frame, metres).
    pub position_m: [f64; 2],
    /// Outward normal of the face seen most (radians from world +x).
    pub yaw_rad: f64,
    /// Width across the seen face (a round object: its diameter).
    pub width_m: f64,
    /// Depth behind the face, when the hits outline the footprint (the robot drove past).
    pub depth_m: Option<f64>,
    pub height_m: Option<f64>,
    pub height_ray_m: Option<f64>,
    /// Which of the two gives the object's height: the proportion factor where it applies.
    pub height_method: HeightMethod,
    pub frames_seen: usize,
    pub spread: ObjectSpread,
    pub rgb: [u8; 3],
}

pub mod build;
pub mod footprint;
pub mod frame;
pub mod fuse;
pub mod output;
pub mod pairing;
pub mod truth;
pub mod write;
