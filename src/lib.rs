//! lidarcam: a perception stack for low-cost robots with 2D LiDARs and a monocular camera.
//!
//! # Entry points
//!
//! - [`rig`]: the rig file (`calib/*.toml`): sensors, their nominal poses, the targets.
//! - [`sim`]: the simulator, the referee of every accuracy figure.
//! - [`vboard`]: the V-shaped board and its detection in scans and images.
//! - [`calib`]: homography, 6-DoF extrinsic and proportion factor from V-board sessions.
//! - [`session`]: the on-disk layout of a recorded or simulated calibration session.
//! - [`demo`]: the end-to-end demo on the simulator.
//!
//! # Conventions
//!
//! Frames, units and pose naming are stated once, in [`geometry`]; every other module follows
//! them. All arithmetic is `f64`; stored scan ranges are `f32` as in ROS `LaserScan`.

// Paired per-wing and per-axis arrays read more plainly with an index than with zipped iterators.
#![allow(clippy::needless_range_loop)]

pub mod calib;
pub mod camera;
pub mod camera_info;
pub mod checked;
pub mod checkerboard;
pub mod compare;
pub mod contour;
pub mod demo;
pub mod devices;
pub mod error_chain;
pub mod geometry;
pub mod image_decode;
pub mod input;
pub mod kobuki;
pub mod lidar2d;
pub mod lidar3d;
pub mod live;
pub mod log;
pub mod map;
pub mod output_file;
pub mod overlay;
pub mod pointcloud;
pub mod rig;
pub mod rig_draft;
pub mod rplidar;
pub mod session;
pub mod sim;
pub mod vboard;
