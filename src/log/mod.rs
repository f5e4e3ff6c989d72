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

/// The most one compressed block of a log (an MCAP or ROS 1 chunk, a rosbag2 message) may
/// decompress to: more is taken for damage or a decompression bomb and refused before it is
/// decompressed, so a small file cannot take the machine's memory. Real writers close chunks at
/// 1-4 MiB (lidarcam at 1 MiB); a raw 4K frame is 25 MiB.
pub const MAX_DECOMPRESSED_BYTES: u64 = 128 << 20;

/// Reads `r` to its end, refusing more than [`MAX_DECOMPRESSED_BYTES`].
pub fn read_decompressed(r: impl std::io::Read) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    let mut out = Vec::new();
    r.take(MAX_DECOMPRESSED_BYTES + 1).read_to_end(&mut out)?;
    if out.len() as u64 > MAX_DECOMPRESSED_BYTES {
        return Err(std::io::Error::other(format!(
            "decompresses to more than {} MiB, the limit on a decompressed block",
            MAX_DECOMPRESSED_BYTES >> 20
        )));
    }
    Ok(out)
}
