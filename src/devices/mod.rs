//! Devices over serial ports: the RPLiDAR and Kobuki drivers, and emulators of both on
//! pseudo-terminals.
//!
//! Protocols are decoded in [`crate::rplidar`] and [`crate::kobuki`] without I/O; here bytes
//! move and time is kept.

pub mod kobuki;
pub mod kobuki_emulator;
pub mod pty;
pub mod rplidar;
pub mod rplidar_emulator;

pub use kobuki::{Kobuki, KobukiConfig, KobukiError};
pub use pty::Faults;
pub use rplidar::{DriverError, DriverStats, Rplidar, RplidarConfig};
pub use rplidar_emulator::{EmulatorConfig, EmulatorHandle};
