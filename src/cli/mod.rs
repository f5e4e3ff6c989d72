//! Subcommands of the `lidarcam` binary beyond calibration, one file each.

pub mod checkerboard;
pub mod contour;
pub mod kobuki;
pub mod lidar;
pub mod log;
pub mod map;
pub mod rig;
pub mod run;
pub mod values;
pub mod vboard_log;
