//! The Kobuki base's protocol, sans I/O: frames, feedback and commands ([`protocol`]), and the
//! odometry they give ([`odometry`]).
//!
//! Facts: `shared/reference/kobuki-protocol.md`. The serial driver and the emulator live in
//! [`crate::devices`].

pub mod odometry;
pub mod protocol;

pub use odometry::{HeadingSource, OdomEstimate, Odometry, OdometryConfig};
pub use protocol::{
    BasicSensorData, Command, Feedback, FrameDecoder, FrameStats, InertialData, Version,
};
