//! The simulator: ray casting against a scene of planar polygons, with a camera and 2D LiDARs.
//!
//! It is the referee of every accuracy figure: every product carries its exact ground truth.
//! Seeded and deterministic: the same seed gives the same bytes (RNGs are injected, never
//! created inside the renderers).
//!
//! - [`scene`]: the world (room, clutter, the V-board) and ray casting;
//! - [`camera`]: image rendering with anti-aliasing (stratified supersampling, a box filter,
//!   so edges have true sub-pixel positions), lens distortion, exposure and noise;
//! - [`lidar`]: RPLiDAR scans (angular step, rate, range noise, dropouts, jitter);
//! - [`vboard`]: whole V-board calibration sessions with their truth;
//! - [`vboard_log`]: a V-board carried from pose to pose, as an MCAP log with its truth;
//! - [`drive`]: a drive past known objects, written as an MCAP log with its truth;
//! - [`contours`]: views with exact contour labels and instance masks, for the contour detector;
//! - [`live`]: the robot track that live emulators of one world share;
//! - [`photo`]: what real photos add to a render: glare, hands holding the board, JPEG.

pub mod camera;
pub mod checkerboard;
pub mod contours;
pub mod drive;
pub mod lidar;
pub mod lidar3d;
pub mod live;
pub mod photo;
pub mod scene;
pub mod vboard;
pub mod vboard_log;

pub use scene::{Material, Scene};
pub use vboard::{NoiseLevel, SimulatedSession, VBoardSessionConfig, simulate_vboard_session};
