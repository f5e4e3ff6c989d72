//! The Kobuki base's protocol, sans I/O: frames, feedback and commands ([`protocol`]), and the
//! odometry they give ([`odometry`]); the velocity limits every command is held to ([`limits`]).
//!
//! Facts: `shared/reference/kobuki-protocol.md`. The serial driver and the emulator live in
//! [`crate::devices`].

pub mod limits;
pub mod odometry;
pub mod protocol;

pub use limits::{ClampedVelocity, VelocityLimits};
pub use odometry::{HeadingSource, OdomEstimate, Odometry, OdometryConfig};
pub use protocol::{
    BasicSensorData, Command, Feedback, FrameDecoder, FrameStats, InertialData, Version,
};
