//! Sensor logs: ROS message encodings (CDR for ROS 2, the ROS 1 wire format), MCAP logs with
//! ROS 2 conventions, ROS 1 bags, and rosbag2 bags (sqlite3 or MCAP storage).
//!
//! Not for: talking to devices ([`crate::devices`]) or interpreting scans ([`crate::lidar2d`]).

pub mod mcap_log;
pub mod msgs;
pub mod rosbag1;
pub mod rosbag2;

pub use mcap_log::{Damage, LogError, LogMessage, LogWriter, McapReader};
pub mod convert;
pub mod reader;

pub use reader::LogReader;
pub mod record;
pub mod repair;
