//! Devices over serial ports: the RPLiDAR driver and an emulator of it on a pseudo-terminal
//! (the Kobuki base comes later).
//!
//! Protocols are decoded in [`crate::rplidar`] without I/O; here bytes move and time is kept.

pub mod rplidar;
pub mod rplidar_emulator;

pub use rplidar::{DriverError, DriverStats, Rplidar, RplidarConfig};
pub use rplidar_emulator::{EmulatorConfig, EmulatorHandle, Faults};
