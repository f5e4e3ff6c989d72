//! One reader for both log formats: MCAP (ROS 2, CDR) and ROS 1 bags, by their magic bytes.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use crate::lidar2d::LaserScan;
use crate::log::convert::msg_to_scan;
use crate::log::mcap_log::{Damage, LogError, LogMessage, McapReader};
use crate::log::msgs::{LaserScanMsg, MsgError, RosMessage};
use crate::log::rosbag1::{self, BagError, BagReader};

/// A log being read, message by message, in file order.
pub enum LogReader {
    Mcap(McapReader),
    Bag {
        path: PathBuf,
        reader: Box<BagReader<BufReader<File>>>,
        damage: Vec<Damage>,
    },
}

/// A ROS 1 type name in its ROS 2 spelling (`sensor_msgs/LaserScan` -> `sensor_msgs/msg/LaserScan`).
pub fn ros2_type_name(ros1: &str) -> String {
    match ros1.split_once('/') {
        Some((pkg, name)) if !name.contains('/') => format!("{pkg}/msg/{name}"),
        _ => ros1.to_string(),
    }
}

fn bag_offset(e: &BagError) -> u64 {
    match e {
        BagError::Io { offset, .. }
        | BagError::Truncated { offset, .. }
        | BagError::Malformed { offset, .. }
        | BagError::Compressed { offset, .. }
        | BagError::UnknownConnection { offset, .. } => *offset,
        BagError::IndexMissing { index_pos, .. } => *index_pos,
        _ => 0,
    }
}

impl LogReader {
    /// Opens `path`, telling MCAP from a ROS 1 bag by the first bytes.
    pub fn open(path: &Path) -> Result<LogReader, LogError> {
        let io = |source| LogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut start = [0u8; 13];
        let mut f = File::open(path).map_err(io)?;
        let mut got = 0;
        while got < start.len() {
            match f.read(&mut start[got..]).map_err(io)? {
                0 => break,
                n => got += n,
            }
        }
        if got >= 8 && start[..8] == *mcap::MAGIC {
            return Ok(LogReader::Mcap(McapReader::open(path)?));
        }
        if got == 13 && start == *rosbag1::MAGIC {
            let reader = BagReader::open(path).map_err(|e| LogError::Bag {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
            return Ok(LogReader::Bag {
                path: path.to_path_buf(),
                reader: Box::new(reader),
                damage: Vec::new(),
            });
        }
        Err(LogError::UnknownFormat {
            path: path.to_path_buf(),
            start: start[..got].to_vec(),
        })
    }

    pub fn format(&self) -> &'static str {
        match self {
            LogReader::Mcap(_) => "mcap",
            LogReader::Bag { .. } => "ros1bag",
        }
    }

    /// The next message; damage is recorded (see [`LogReader::damage`]), never returned.
    pub fn next_message(&mut self) -> Option<LogMessage> {
        match self {
            LogReader::Mcap(r) => r.next_message(),
            LogReader::Bag { reader, damage, .. } => loop {
                match reader.next()? {
                    Ok(m) => {
                        let (type_name, _) = reader
                            .connection(m.conn)
                            .map(|c| (ros2_type_name(&c.msg_type), ()))
                            .unwrap_or_default();
                        return Some(LogMessage {
                            topic: m.topic,
                            type_name,
                            encoding: "ros1".to_string(),
                            log_time_ns: m.time_ns,
                            data: m.data,
                        });
                    }
                    Err(e) => damage.push(Damage {
                        offset: bag_offset(&e),
                        message: e.to_string(),
                        skipped_bytes: 0,
                    }),
                }
            },
        }
    }

    /// Damage met so far, in file order.
    pub fn damage(&self) -> Vec<Damage> {
        match self {
            LogReader::Mcap(r) => r.damage().to_vec(),
            LogReader::Bag { damage, .. } => damage.clone(),
        }
    }

    pub fn skipped_bytes(&self) -> u64 {
        match self {
            LogReader::Mcap(r) => r.skipped_bytes(),
            LogReader::Bag { reader, .. } => reader.skipped_bytes(),
        }
    }

    /// Bytes read so far and the file's length, for progress bars.
    pub fn progress(&self) -> (u64, u64) {
        match self {
            LogReader::Mcap(r) => r.progress(),
            LogReader::Bag { reader, .. } => reader.progress(),
        }
    }

    pub fn path(&self) -> &Path {
        match self {
            LogReader::Mcap(r) => r.path(),
            LogReader::Bag { path, .. } => path,
        }
    }
}

/// Where a consumer of messages (the map builder) reads them from: a log file, or a live run
/// handing over what it records.
pub trait MessageSource {
    /// The next message, or `None` at the end.
    fn next_message(&mut self) -> Option<LogMessage>;
    /// Bytes consumed and in all, for progress bars (0 when unknown).
    fn progress(&self) -> (u64, u64);
    /// `mcap`, `ros1bag` or `live`.
    fn format(&self) -> &'static str;
    /// Damage met so far.
    fn damage(&self) -> Vec<Damage>;
}

impl MessageSource for LogReader {
    fn next_message(&mut self) -> Option<LogMessage> {
        LogReader::next_message(self)
    }
    fn progress(&self) -> (u64, u64) {
        LogReader::progress(self)
    }
    fn format(&self) -> &'static str {
        LogReader::format(self)
    }
    fn damage(&self) -> Vec<Damage> {
        LogReader::damage(self)
    }
}

impl Iterator for LogReader {
    type Item = LogMessage;
    fn next(&mut self) -> Option<LogMessage> {
        self.next_message()
    }
}

/// Decodes a message of type `M` in whichever wire encoding the log used.
pub fn decode<M: RosMessage>(m: &LogMessage) -> Result<M, MsgError> {
    match m.encoding.as_str() {
        "ros1" => M::from_ros1(&m.data),
        _ => M::from_cdr(&m.data),
    }
}

/// A `LaserScan` message as the stack's scan, if the message is one.
pub fn decode_scan(m: &LogMessage) -> Option<Result<LaserScan, MsgError>> {
    (m.type_name == LaserScanMsg::ROS2_TYPE)
        .then(|| decode::<LaserScanMsg>(m).map(|s| msg_to_scan(&s)))
}
