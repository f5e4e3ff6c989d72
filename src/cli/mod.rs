//! Subcommands of the `lidarcam` binary beyond calibration, one file each.

pub mod lidar;
pub mod log;
