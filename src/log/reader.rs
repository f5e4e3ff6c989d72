//! One reader for every log container: MCAP files (ROS 2, CDR), ROS 1 bags and bare rosbag2
//! sqlite3 files, told apart by their magic bytes, and rosbag2 bag directories (sqlite3 or
//! MCAP storage).

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use crate::lidar2d::LaserScan;
use crate::log::convert::msg_to_scan;
use crate::log::mcap_log::{Damage, LogError, LogMessage, McapReader};
use crate::log::msgs::{LaserScanMsg, MsgError, RosMessage, check_message};
use crate::log::rosbag1::{self, BagError, BagReader};
use crate::log::rosbag2::{self, Db3Reader, Rosbag2Reader};

/// A log being read, message by message, in file order.
pub enum LogReader {
    Mcap(Box<McapReader>),
    Bag {
        path: PathBuf,
        reader: Box<BagReader<BufReader<File>>>,
        damage: Vec<Damage>,
    },
    /// A bare rosbag2 sqlite3 file (`.db3`).
    Sqlite(Box<Db3Reader>),
    /// A rosbag2 bag directory.
    Rosbag2(Box<Rosbag2Reader>),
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
        | BagError::UnknownCompression { offset, .. }
        | BagError::Decompress { offset, .. }
        | BagError::InCompressedChunk { offset, .. }
        | BagError::UnknownConnection { offset, .. } => *offset,
        BagError::IndexMissing { index_pos, .. } => *index_pos,
        _ => 0,
    }
}

impl LogReader {
    /// Opens `path`: a rosbag2 bag directory (or its `metadata.yaml`), or a file told by its
    /// first bytes (MCAP, ROS 1 bag, sqlite3).
    pub fn open(path: &Path) -> Result<LogReader, LogError> {
        if path.is_dir() {
            return Ok(LogReader::Rosbag2(Box::new(Rosbag2Reader::open(path)?)));
        }
        if path.file_name().is_some_and(|n| n == "metadata.yaml")
            && let Some(dir) = path.parent()
        {
            let dir = if dir.as_os_str().is_empty() {
                Path::new(".")
            } else {
                dir
            };
            return Ok(LogReader::Rosbag2(Box::new(Rosbag2Reader::open(dir)?)));
        }
        let io = |source| LogError::Io {
            path: path.to_path_buf(),
            source,
        };
        // The readers seek, and a plain open of a FIFO waits for a writer for ever: a stream
        // is refused here at once (`map` copies one to a file first, see `input::spool_stream`).
        if crate::input::is_stream(path) {
            return Err(io(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "a pipe or FIFO, and this command reads a log from a file (it seeks); save \
                 the stream to a file first (`lidarcam map --log` reads a stream itself)",
            )));
        }
        let mut start = [0u8; 16];
        let mut f = File::open(path).map_err(io)?;
        if !f.metadata().map_err(io)?.is_file() {
            return Err(io(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "not a regular file or a rosbag2 directory (a device?): give the log's path",
            )));
        }
        let mut got = 0;
        while got < start.len() {
            match f.read(&mut start[got..]).map_err(io)? {
                0 => break,
                n => got += n,
            }
        }
        if got >= 8 && start[..8] == *mcap::MAGIC {
            return Ok(LogReader::Mcap(Box::new(McapReader::open(path)?)));
        }
        if got >= 16 && start == *rosbag2::SQLITE_MAGIC {
            return Ok(LogReader::Sqlite(Box::new(Db3Reader::open(path)?)));
        }
        if got >= 13 && start[..13] == *rosbag1::MAGIC {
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
            LogReader::Sqlite(_) => "sqlite3",
            LogReader::Rosbag2(r) => r.format(),
        }
    }

    /// The next message; damage is recorded (see [`LogReader::damage`]), never returned.
    pub fn next_message(&mut self) -> Option<LogMessage> {
        match self {
            LogReader::Mcap(r) => r.next_message(),
            LogReader::Sqlite(r) => r.next_message(),
            LogReader::Rosbag2(r) => r.next_message(),
            LogReader::Bag { reader, damage, .. } => loop {
                match reader.next()? {
                    Ok(m) => {
                        let type_name = reader
                            .connection(m.conn)
                            .map(|c| ros2_type_name(&c.msg_type))
                            .unwrap_or_default();
                        // A bag has no checksums: a message that does not parse as its type is
                        // damaged, and dropped rather than handed out.
                        if let Some(Err(e)) = check_message(&type_name, "ros1", &m.data) {
                            damage.push(Damage {
                                messages_lost: Some(1),
                                ..Damage::note(
                                    0,
                                    "undecodable_message",
                                    format!(
                                        "message on {} at {} ns does not parse as {type_name}: {e}",
                                        m.topic, m.time_ns
                                    ),
                                )
                            });
                            continue;
                        }
                        return Some(LogMessage {
                            topic: m.topic,
                            type_name,
                            encoding: "ros1".to_string(),
                            log_time_ns: m.time_ns,
                            data: m.data,
                        });
                    }
                    Err(e) => {
                        let offset = bag_offset(&e);
                        let (kind, lost) = match &e {
                            BagError::Decompress { .. } | BagError::UnknownCompression { .. } => {
                                // The index says what the chunk held, when the bag has one.
                                let lost = reader
                                    .chunk_infos()
                                    .iter()
                                    .find(|c| c.chunk_pos == offset)
                                    .map(|c| c.message_counts.iter().map(|x| u64::from(x.1)).sum());
                                ("chunk_unreadable", lost)
                            }
                            BagError::Truncated { .. } | BagError::IndexMissing { .. } => {
                                ("truncated", None)
                            }
                            BagError::UnknownConnection { .. } => ("unknown_channel", Some(1)),
                            BagError::InCompressedChunk { .. } => ("chunk_records", None),
                            _ => ("record", None),
                        };
                        damage.push(Damage {
                            messages_lost: lost,
                            ..Damage::note(offset, kind, e.to_string())
                        });
                    }
                }
            },
        }
    }

    /// Damage met so far, in file order.
    pub fn damage(&self) -> Vec<Damage> {
        match self {
            LogReader::Mcap(r) => r.damage().to_vec(),
            LogReader::Bag { damage, .. } => damage.clone(),
            LogReader::Sqlite(r) => r.damage().to_vec(),
            LogReader::Rosbag2(r) => r.damage(),
        }
    }

    pub fn skipped_bytes(&self) -> u64 {
        match self {
            LogReader::Mcap(r) => r.skipped_bytes(),
            LogReader::Bag { reader, .. } => reader.skipped_bytes(),
            LogReader::Sqlite(_) => 0,
            LogReader::Rosbag2(r) => r.skipped_bytes(),
        }
    }

    /// Bytes read so far and the file's length, for progress bars.
    pub fn progress(&self) -> (u64, u64) {
        match self {
            LogReader::Mcap(r) => r.progress(),
            LogReader::Bag { reader, .. } => reader.progress(),
            LogReader::Sqlite(r) => r.progress(),
            LogReader::Rosbag2(r) => r.progress(),
        }
    }

    pub fn path(&self) -> &Path {
        match self {
            LogReader::Mcap(r) => r.path(),
            LogReader::Bag { path, .. } => path,
            LogReader::Sqlite(r) => r.path(),
            LogReader::Rosbag2(r) => r.path(),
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
    /// `mcap`, `ros1bag`, `sqlite3`, `rosbag2-sqlite3`, `rosbag2-mcap` or `live`.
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
