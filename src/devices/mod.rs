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

/// Seconds since the Unix epoch: the host clock every driver stamps arrivals with.
pub fn now_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// Whether an I/O error means the device is gone (unplugged, pseudo-terminal closed), as
/// opposed to a read that merely timed out.
pub(crate) fn is_gone(e: &std::io::Error) -> bool {
    !matches!(
        e.kind(),
        std::io::ErrorKind::TimedOut
            | std::io::ErrorKind::WouldBlock
            | std::io::ErrorKind::Interrupted
    )
}
