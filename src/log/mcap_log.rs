//! MCAP logs with ROS 2 conventions: the writer the recorder and the simulator use, and a
//! streaming reader that survives files cut short or damaged in the middle.
//!
//! Conventions (as rosbag2's MCAP storage plugin writes them, so Foxglove and `ros2 bag`
//! open our logs as they are): header profile `ros2`; schemas named `pkg/msg/Type` with
//! encoding `ros2msg` and the full `.msg` text with its dependencies; channels with message
//! encoding `cdr` and an `offered_qos_profiles` metadata entry (transient local for
//! `/tf_static`); log and publish times in nanoseconds since the Unix epoch.
//!
//! The reader walks records itself (with `mcap`'s record parser and chunk reader) rather than
//! using `mcap::MessageStream`, because that one stops at the first damaged record: here a bad
//! chunk is reported with its byte offset and skipped, and reading resumes at the next record
//! that parses.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mcap::records::{MessageHeader, Record, op};

use crate::log::msgs::RosMessage;

/// Chunks close after this many bytes or [`LogWriter::flush_interval`], whichever first.
const CHUNK_BYTES: u64 = 1 << 20;
/// Records larger than this are taken for corruption, not read into memory.
const MAX_RECORD_BYTES: u64 = 1 << 30;
/// Chunks claiming more than this uncompressed are taken for corruption or a decompression
/// bomb: the size is checked before anything is allocated or decompressed.
const MAX_CHUNK_UNCOMPRESSED: u64 = crate::log::MAX_DECOMPRESSED_BYTES;

/// QoS rosbag2 records for ordinary sensor topics: reliable, volatile, keep last 10.
const QOS_DEFAULT: &str = "- history: 1\n  depth: 10\n  reliability: 1\n  durability: 2\n  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n  avoid_ros_namespace_conventions: false\n";
/// QoS for `/tf_static`: transient local, so late subscribers get the rig on replay.
const QOS_LATCHED: &str = "- history: 1\n  depth: 1\n  reliability: 1\n  durability: 1\n  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n  avoid_ros_namespace_conventions: false\n";

/// Errors of the log layer, with the file and byte offset where they apply.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error(
        "{path}: not an MCAP file, ROS 1 bag, rosbag2 sqlite3 file or rosbag2 directory \
         (starts with {start:02X?})"
    )]
    UnknownFormat { path: PathBuf, start: Vec<u8> },
    #[error("{path}: {message}")]
    Bag { path: PathBuf, message: String },
}

/// A `File` shared between the MCAP writer and us, so each finished chunk can be synced to
/// disk (a power cut then loses at most the chunk being written).
struct SharedFile(Arc<File>);

impl Write for SharedFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        (&*self.0).write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        (&*self.0).flush()
    }
}

impl Seek for SharedFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        (&*self.0).seek(pos)
    }
}

/// Writes an MCAP log, closing (and syncing) a chunk at least every `flush_interval`, so a
/// killed recorder leaves a file whose every complete chunk reads back.
pub struct LogWriter {
    path: PathBuf,
    writer: Option<mcap::Writer<BufWriter<SharedFile>>>,
    file: Arc<File>,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, u16>,
    sequences: HashMap<u16, u32>,
    last_flush: Instant,
    pub flush_interval: Duration,
    /// Sync each finished chunk to disk (`fdatasync`), for power cuts.
    pub sync_chunks: bool,
    messages: u64,
    /// With [`LogWriter::create_atomic`]: the temporary file [`LogWriter::finish`] renames
    /// to `path` (removed if the writer is dropped unfinished).
    temp: Option<tempfile::TempPath>,
}

impl LogWriter {
    /// Writes the log under its final name as it goes: what `record` wants, since a killed
    /// recorder then leaves every complete (synced) chunk readable at the path it was given.
    pub fn create(path: &Path) -> Result<LogWriter, LogError> {
        let io = |source| LogError::Io {
            path: path.to_path_buf(),
            source,
        };
        Self::with_file(path, File::create(path).map_err(io)?, None)
    }

    /// Writes the log under a temporary name beside `path`, renamed to `path` by
    /// [`LogWriter::finish`]: for a log made from other data (a map, a simulation), which a
    /// crash should leave as it was or absent, never half-written.
    pub fn create_atomic(path: &Path) -> Result<LogWriter, LogError> {
        let io = |source| LogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        let mut prefix = std::ffi::OsString::from(".");
        prefix.push(path.file_name().unwrap_or_default());
        prefix.push(".");
        let (file, temp) = tempfile::Builder::new()
            .prefix(&prefix)
            .suffix(".tmp")
            .tempfile_in(dir)
            .map_err(io)?
            .into_parts();
        Self::with_file(path, file, Some(temp))
    }

    fn with_file(
        path: &Path,
        file: File,
        temp: Option<tempfile::TempPath>,
    ) -> Result<LogWriter, LogError> {
        let file = Arc::new(file);
        let sink = BufWriter::with_capacity(1 << 16, SharedFile(file.clone()));
        let writer = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("lidarcam ", env!("CARGO_PKG_VERSION")))
            .chunk_size(Some(CHUNK_BYTES))
            .create(sink)
            .map_err(|source| LogError::Mcap {
                path: path.to_path_buf(),
                source,
            })?;
        // A log written under a temporary name is renamed only once complete, so closing and
        // syncing chunks by the clock buys it nothing, and would make its bytes depend on how
        // fast the machine ran: chunks close by size alone and the file is synced at the end.
        let live = temp.is_none();
        Ok(LogWriter {
            path: path.to_path_buf(),
            writer: Some(writer),
            file,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            sequences: HashMap::new(),
            last_flush: Instant::now(),
            flush_interval: if live {
                Duration::from_secs(1)
            } else {
                Duration::MAX
            },
            sync_chunks: live,
            messages: 0,
            temp,
        })
    }

    fn mcap_err(&self, source: mcap::McapError) -> LogError {
        LogError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    fn writer(&mut self) -> &mut mcap::Writer<BufWriter<SharedFile>> {
        self.writer.as_mut().expect("writer used after finish")
    }

    /// The channel for `topic` carrying `M`, added on first use.
    fn channel<M: RosMessage>(&mut self, topic: &str) -> Result<u16, LogError> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let schema = match self.schemas.get(M::ROS2_TYPE) {
            Some(&id) => id,
            None => {
                let id = self
                    .writer()
                    .add_schema(M::ROS2_TYPE, "ros2msg", M::ros2_definition().as_bytes())
                    .map_err(|e| self.mcap_err(e))?;
                self.schemas.insert(M::ROS2_TYPE, id);
                id
            }
        };
        let qos = if topic == "/tf_static" {
            QOS_LATCHED
        } else {
            QOS_DEFAULT
        };
        let metadata = BTreeMap::from([("offered_qos_profiles".to_string(), qos.to_string())]);
        let id = self
            .writer()
            .add_channel(schema, topic, "cdr", &metadata)
            .map_err(|e| self.mcap_err(e))?;
        self.channels.insert(topic.to_string(), id);
        Ok(id)
    }

    /// Writes one message, logged at `log_time_ns` (nanoseconds since the Unix epoch).
    pub fn write<M: RosMessage>(
        &mut self,
        topic: &str,
        log_time_ns: u64,
        msg: &M,
    ) -> Result<(), LogError> {
        let channel_id = self.channel::<M>(topic)?;
        self.write_raw(channel_id, log_time_ns, &msg.to_cdr())?;
        if self.last_flush.elapsed() >= self.flush_interval {
            self.flush()?;
        }
        Ok(())
    }

    /// Writes one message already encoded in CDR (`M::to_cdr`), for a caller that hands the
    /// same bytes on elsewhere.
    pub fn write_cdr<M: RosMessage>(
        &mut self,
        topic: &str,
        log_time_ns: u64,
        cdr: &[u8],
    ) -> Result<(), LogError> {
        let channel_id = self.channel::<M>(topic)?;
        self.write_raw(channel_id, log_time_ns, cdr)?;
        if self.last_flush.elapsed() >= self.flush_interval {
            self.flush()?;
        }
        Ok(())
    }

    /// Writes a JSON message (for simulator truth and other non-ROS records) on `topic`.
    pub fn write_json(
        &mut self,
        topic: &str,
        log_time_ns: u64,
        value: &serde_json::Value,
    ) -> Result<(), LogError> {
        let channel_id = match self.channels.get(topic) {
            Some(&id) => id,
            None => {
                let id = self
                    .writer()
                    .add_channel(0, topic, "json", &BTreeMap::new())
                    .map_err(|e| self.mcap_err(e))?;
                self.channels.insert(topic.to_string(), id);
                id
            }
        };
        let data = serde_json::to_vec(value).expect("JSON values serialise");
        self.write_raw(channel_id, log_time_ns, &data)
    }

    /// Writes `data` on a known channel with the channel's next sequence number.
    fn write_raw(
        &mut self,
        channel_id: u16,
        log_time_ns: u64,
        data: &[u8],
    ) -> Result<(), LogError> {
        let seq = self.sequences.entry(channel_id).or_insert(0);
        *seq += 1;
        let header = MessageHeader {
            channel_id,
            sequence: *seq,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        self.writer()
            .write_to_known_channel(&header, data)
            .map_err(|e| self.mcap_err(e))?;
        self.messages += 1;
        Ok(())
    }

    /// Finishes the current chunk and pushes it to the disk.
    pub fn flush(&mut self) -> Result<(), LogError> {
        self.writer().flush().map_err(|e| self.mcap_err(e))?;
        if self.sync_chunks {
            self.file.sync_data().map_err(|source| LogError::Io {
                path: self.path.clone(),
                source,
            })?;
        }
        self.last_flush = Instant::now();
        Ok(())
    }

    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Writes the summary and footer. A log that never gets here still reads (every complete
    /// chunk), only without an index.
    pub fn finish(mut self) -> Result<(), LogError> {
        let mut w = self.writer.take().expect("finish called once");
        w.finish().map_err(|e| self.mcap_err(e))?;
        let mut sink = w.into_inner();
        sink.flush().map_err(|source| LogError::Io {
            path: self.path.clone(),
            source,
        })?;
        let _ = self.file.sync_all();
        if let Some(temp) = self.temp.take() {
            crate::output_file::set_output_permissions(&self.file).map_err(|source| {
                LogError::Io {
                    path: self.path.clone(),
                    source,
                }
            })?;
            temp.persist(&self.path).map_err(|e| LogError::Io {
                path: self.path.clone(),
                source: e.error,
            })?;
        }
        Ok(())
    }
}

/// One message read from a log (MCAP or ROS 1 bag).
#[derive(Debug, Clone, PartialEq)]
pub struct LogMessage {
    pub topic: String,
    /// ROS 2 type name (`sensor_msgs/msg/LaserScan`), also for ROS 1 bags; empty if none.
    pub type_name: String,
    /// `cdr` (ROS 2), `ros1`, or `json`.
    pub encoding: String,
    pub log_time_ns: u64,
    pub data: Vec<u8>,
}

/// Damage found while reading, and what it cost.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Damage {
    /// Byte offset in the file where the bad record (or region) starts.
    pub offset: u64,
    /// What was wrong, as a word a script can match: `chunk_crc` (a chunk whose CRC fails),
    /// `chunk_unreadable` (does not decompress to its declared size), `chunk_records` (bad
    /// records inside a chunk), `record` (a top-level record that does not parse: reading
    /// resynchronised), `zero_filled` (a run of zero bytes, as a power cut leaves), `truncated`
    /// (the file ends inside a record), `summary` (the summary section is damaged; messages
    /// are read from the chunks), `unknown_channel` (messages whose channel record was lost),
    /// `undecodable_message` (a message that does not parse as its type), `note` (no bytes
    /// lost, something worth knowing).
    pub kind: &'static str,
    pub message: String,
    /// Length of the damaged region in bytes.
    pub bytes: u64,
    /// Bytes skipped before reading could resume (to the end of file if it never did).
    pub skipped_bytes: u64,
    /// Messages known to be lost here (from the log's own indexes), `None` where unknown.
    pub messages_lost: Option<u64>,
}

impl Damage {
    /// Damage of `kind` at `offset`, `bytes` long and skipped whole, with no known loss.
    pub fn new(offset: u64, kind: &'static str, message: impl Into<String>, bytes: u64) -> Damage {
        Damage {
            offset,
            kind,
            message: message.into(),
            bytes,
            skipped_bytes: bytes,
            messages_lost: None,
        }
    }

    /// Something worth knowing that cost no bytes (a missing index, a damaged summary).
    pub fn note(offset: u64, kind: &'static str, message: impl Into<String>) -> Damage {
        Damage::new(offset, kind, message, 0)
    }
}

/// A schema record as the log holds it.
#[derive(Debug, Clone, PartialEq)]
pub struct SchemaRecord {
    pub name: String,
    pub encoding: String,
    pub data: Vec<u8>,
}

/// A channel record as the log holds it.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelRecord {
    pub topic: String,
    pub schema_id: u16,
    pub message_encoding: String,
    pub metadata: BTreeMap<String, String>,
}

/// A message with the MCAP fields [`LogMessage`] leaves out, for rewriting a log whole.
#[derive(Debug, Clone, PartialEq)]
pub struct McapMessage {
    pub channel_id: u16,
    pub sequence: u32,
    pub publish_time: u64,
    pub message: LogMessage,
}

/// A chunk as the summary's chunk index gives it, to count what a damaged region held.
#[derive(Debug, Clone)]
struct IndexedChunk {
    start: u64,
    /// The chunk record's length, opcode and length field included.
    length: u64,
    message_index_offsets: Vec<u64>,
}

/// Why a record could not be used; `next` is where the following record should start when the
/// record's own length is trusted (checked before use), `None` when framing is lost.
struct Bad {
    kind: &'static str,
    message: String,
    next: Option<u64>,
}

impl Bad {
    fn framing_lost(kind: &'static str, message: impl Into<String>) -> Bad {
        Bad {
            kind,
            message: message.into(),
            next: None,
        }
    }
}

/// Resync reads candidates to verify them (a chunk's CRC, a record after it); this many bytes
/// per byte of file at most, plus [`RESYNC_BUDGET_BASE`], so resynchronisation stays linear in
/// the file's size even on a file crafted with a fake chunk header at every offset.
const RESYNC_BUDGET_PER_BYTE: u64 = 8;
const RESYNC_BUDGET_BASE: u64 = 256 << 20;
/// What one small read during resync is charged (it may refill the read buffer).
const SMALL_READ_COST: u64 = 8 << 10;

/// Streams the messages of an MCAP file in file order, with bounded memory (one chunk at a
/// time). Damage is recorded in [`McapReader::damage`], never fatal.
///
/// Schemas and channels come from wherever they are intact: the summary section when the
/// footer and the summary's CRC check out (read first), the chunks as they are read, and, when
/// a message's channel is still unknown, one extra pass over the rest of the file for its
/// definitions (a log whose first chunk is damaged and whose summary is missing).
pub struct McapReader<R = BufReader<File>> {
    path: PathBuf,
    file: R,
    len: u64,
    pos: u64,
    /// Where `file` is positioned (`u64::MAX`: unknown), so consecutive reads do not seek (a
    /// seek empties a `BufReader`).
    file_pos: u64,
    schemas: HashMap<u16, SchemaRecord>,
    channels: HashMap<u16, ChannelRecord>,
    pending: VecDeque<McapMessage>,
    done: bool,
    damage: Vec<Damage>,
    /// Damage of the summary section, reported once the walk is done (to keep file order).
    summary_damage: Option<Damage>,
    /// Messages known to be lost in damaged chunks.
    pub lost_messages: u64,
    profile: String,
    /// Chunks the summary's chunk index lists (sorted by start), when the summary is intact.
    indexed_chunks: Vec<IndexedChunk>,
    /// Whether the extra pass for definitions has been made (it is made once at most).
    prescanned: bool,
    /// Reading definitions only (the extra pass): messages are not queued, damage not kept.
    defs_only: bool,
    /// A damaged chunk whose message index records (right after it) say how many it held.
    counting_lost: Option<usize>,
    /// Damage entry per channel id whose messages had no channel record.
    unknown_channels: HashMap<u16, usize>,
    /// Offset of the top-level record being taken.
    record_at: u64,
    /// Whether a chunk was seen: top-level messages found by resync are then taken for records
    /// of a damaged chunk (unverified bytes) and not handed out.
    chunked: bool,
    resync_budget: u64,
    resync_work: u64,
}

impl McapReader {
    pub fn open(path: &Path) -> Result<McapReader, LogError> {
        let io = |source| LogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        // A small buffer: chunk bodies bypass it, and resync's small reads refill it cheaply.
        McapReader::from_reader(BufReader::with_capacity(8 << 10, file), len, path)
    }
}

impl<R: Read + Seek> McapReader<R> {
    /// Reads from any seekable source of `len` bytes; `name` is used in messages.
    pub fn from_reader(mut file: R, len: u64, name: &Path) -> Result<McapReader<R>, LogError> {
        let path = name;
        let io = |source| LogError::Io {
            path: path.to_path_buf(),
            source,
        };
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        let mut magic = [0u8; 8];
        let got = read_up_to(&mut file, &mut magic).map_err(io)?;
        if got < 8 || magic != mcap::MAGIC {
            return Err(LogError::UnknownFormat {
                path: path.to_path_buf(),
                start: magic[..got].to_vec(),
            });
        }
        let mut reader = McapReader {
            path: path.to_path_buf(),
            file,
            len,
            pos: 8,
            file_pos: 8,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            pending: VecDeque::new(),
            done: false,
            damage: Vec::new(),
            summary_damage: None,
            lost_messages: 0,
            profile: String::new(),
            indexed_chunks: Vec::new(),
            prescanned: false,
            defs_only: false,
            counting_lost: None,
            unknown_channels: HashMap::new(),
            record_at: 8,
            chunked: false,
            resync_budget: len
                .saturating_mul(RESYNC_BUDGET_PER_BYTE)
                .saturating_add(RESYNC_BUDGET_BASE),
            resync_work: 0,
        };
        if let Ok(Some((op::HEADER, body))) = reader.read_record(8)
            && let Ok(Record::Header(h)) = mcap::read::parse_record(op::HEADER, &body)
        {
            reader.profile = h.profile;
        }
        reader.read_summary();
        Ok(reader)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Damage met so far, in file order (a damaged summary is added once reading is done).
    pub fn damage(&self) -> &[Damage] {
        &self.damage
    }

    /// How far reading has got: the next record's offset, and the file's length.
    pub fn progress(&self) -> (u64, u64) {
        (self.pos.min(self.len), self.len)
    }

    pub fn skipped_bytes(&self) -> u64 {
        self.damage.iter().map(|d| d.skipped_bytes).sum()
    }

    /// The header's profile (`ros2` for our logs), empty if the header is damaged.
    pub fn profile(&self) -> &str {
        &self.profile
    }

    pub fn schema(&self, id: u16) -> Option<&SchemaRecord> {
        self.schemas.get(&id)
    }

    pub fn channel(&self, id: u16) -> Option<&ChannelRecord> {
        self.channels.get(&id)
    }

    /// Bytes resync read to verify candidate records (bounded by a multiple of the file size).
    pub fn resync_work(&self) -> u64 {
        self.resync_work
    }

    fn read_exact_at(&mut self, at: u64, buf: &mut [u8]) -> Result<(), String> {
        if self.file_pos != at {
            self.file_pos = u64::MAX;
            self.file
                .seek(SeekFrom::Start(at))
                .map_err(|e| e.to_string())?;
        }
        match self.file.read_exact(buf) {
            Ok(()) => {
                self.file_pos = at + buf.len() as u64;
                Ok(())
            }
            Err(e) => {
                self.file_pos = u64::MAX;
                Err(e.to_string())
            }
        }
    }

    /// Reads up to `buf.len()` bytes at `at` (fewer at the end of the file).
    fn read_window(&mut self, at: u64, buf: &mut [u8]) -> Option<usize> {
        let n = (buf.len() as u64).min(self.len.saturating_sub(at)) as usize;
        self.read_exact_at(at, &mut buf[..n]).ok()?;
        Some(n)
    }

    /// Reads the record at `at`: (opcode, body), or why not.
    fn read_record(&mut self, at: u64) -> Result<Option<(u8, Vec<u8>)>, Bad> {
        if at >= self.len {
            return Ok(None);
        }
        if self.len - at < 9 {
            return Err(Bad::framing_lost(
                "truncated",
                format!("record header cut short ({} of 9 bytes)", self.len - at),
            ));
        }
        let mut head = [0u8; 9];
        self.read_exact_at(at, &mut head)
            .map_err(|e| Bad::framing_lost("record", e))?;
        let opcode = head[0];
        let body_len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes"));
        if opcode == 0 {
            // Opcode 0 is reserved: no writer emits it. Zeros are what a power cut or a zeroed
            // block leaves; reading them as empty records would hide the damage.
            return Err(Bad::framing_lost("record", "opcode 0x00 (reserved)"));
        }
        let left = self.len - at - 9;
        if body_len > left {
            return Err(Bad::framing_lost(
                "truncated",
                format!(
                    "record (opcode 0x{opcode:02X}) claims {body_len} bytes, only {left} left: the file is cut short or damaged"
                ),
            ));
        }
        if body_len > MAX_RECORD_BYTES {
            return Err(Bad::framing_lost(
                "record",
                format!("record (opcode 0x{opcode:02X}) claims {body_len} bytes"),
            ));
        }
        let mut body = vec![0u8; body_len as usize];
        self.read_exact_at(at + 9, &mut body)
            .map_err(|e| Bad::framing_lost("record", e))?;
        Ok(Some((opcode, body)))
    }

    /// Reads the summary section (schemas, channels, chunk index) when the footer is intact and
    /// the summary's CRC checks out; a damaged one is noted and not used.
    fn read_summary(&mut self) {
        const FOOTER: u64 = 9 + 20;
        if self.len < 8 + FOOTER + 8 {
            return;
        }
        let foot_at = self.len - 8 - FOOTER;
        let mut tail = [0u8; (FOOTER + 8) as usize];
        if self.read_exact_at(foot_at, &mut tail).is_err() {
            return;
        }
        let footer_ok = tail[0] == op::FOOTER
            && tail[1..9] == 20u64.to_le_bytes()
            && tail[FOOTER as usize..] == *mcap::MAGIC;
        if !footer_ok {
            return; // An unfinished log: the walk reports where it ends.
        }
        let summary_start = u64::from_le_bytes(tail[9..17].try_into().expect("8 bytes"));
        let crc = u32::from_le_bytes(tail[25..29].try_into().expect("4 bytes"));
        if summary_start == 0 {
            return;
        }
        let summary_len = foot_at.saturating_sub(summary_start);
        if summary_start < 8 || summary_start > foot_at || summary_len > MAX_RECORD_BYTES {
            self.summary_damage = Some(Damage::note(
                foot_at,
                "summary",
                format!("footer points at a summary at byte {summary_start}, which cannot be"),
            ));
            return;
        }
        let mut bytes = vec![0u8; summary_len as usize];
        if self.read_exact_at(summary_start, &mut bytes).is_err() {
            return;
        }
        if crc != 0 {
            let mut h = crc32fast::Hasher::new();
            h.update(&bytes);
            h.update(&tail[..25]);
            if h.finalize() != crc {
                let mut d = Damage::note(
                    summary_start,
                    "summary",
                    "summary section CRC mismatch: not used (schemas, channels and messages \
                     are read from the chunks)",
                );
                d.bytes = summary_len;
                d.messages_lost = Some(0);
                self.summary_damage = Some(d);
                return;
            }
        }
        let mut at = 0usize;
        while bytes.len() - at >= 9 {
            let opcode = bytes[at];
            let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().expect("8 bytes"));
            if len > (bytes.len() - at - 9) as u64 {
                break;
            }
            let body = &bytes[at + 9..at + 9 + len as usize];
            match opcode {
                op::SCHEMA | op::CHANNEL => {
                    if let Ok(Some(r)) = parse_needed(opcode, body) {
                        self.take_definition(r.into_owned());
                    }
                }
                op::CHUNK_INDEX => {
                    if let Some(c) = parse_chunk_index(body) {
                        self.indexed_chunks.push(c);
                    }
                }
                _ => {}
            }
            at += 9 + len as usize;
        }
        // An index entry is used only where the file holds that chunk (a spliced or rewritten
        // file can carry a stale summary whose CRC still holds), or, where the chunk itself is
        // damaged (zeroed, a flipped header bit), where its message index records still stand
        // at the offsets the entry gives: then the summary describes this very file and counts
        // the messages the damage cost.
        let mut verified = Vec::with_capacity(self.indexed_chunks.len());
        for c in std::mem::take(&mut self.indexed_chunks) {
            let mut head = [0u8; 9];
            let chunk_there = c
                .start
                .checked_add(c.length)
                .is_some_and(|end| end <= self.len)
                && self.read_exact_at(c.start, &mut head).is_ok()
                && head[0] == op::CHUNK
                && u64::from_le_bytes(head[1..9].try_into().expect("8 bytes")).checked_add(9)
                    == Some(c.length);
            let indexes_there = !c.message_index_offsets.is_empty()
                && c.message_index_offsets
                    .iter()
                    .all(|&at| self.message_index_entries_at(at).is_some());
            if chunk_there || indexes_there {
                verified.push(c);
            }
        }
        self.indexed_chunks = verified;
        self.indexed_chunks.sort_by_key(|c| c.start);
        self.chunked |= !self.indexed_chunks.is_empty();
    }

    /// Messages the summary's indexes place in chunks starting in `[from, to)`: `None` when
    /// there is no index or one of its message index records cannot be read.
    fn indexed_messages_in(&mut self, from: u64, to: u64) -> Option<u64> {
        if self.indexed_chunks.is_empty() {
            return None;
        }
        let offsets: Vec<u64> = self
            .indexed_chunks
            .iter()
            .filter(|c| c.start >= from && c.start < to)
            .flat_map(|c| c.message_index_offsets.iter().copied())
            .collect();
        let mut total = 0;
        for at in offsets {
            total += self.message_index_entries_at(at)?;
        }
        Some(total)
    }

    /// How many messages the message index record at `at` lists, `None` where no well-formed
    /// message index record starts there.
    fn message_index_entries_at(&mut self, at: u64) -> Option<u64> {
        let mut head = [0u8; 15];
        if at.checked_add(15).is_none_or(|end| end > self.len)
            || self.read_exact_at(at, &mut head).is_err()
        {
            return None;
        }
        let len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes"));
        let bytes = u32::from_le_bytes(head[11..15].try_into().expect("4 bytes")) as u64;
        (head[0] == op::MESSAGE_INDEX && len == 6 + bytes && bytes.is_multiple_of(16))
            .then_some(bytes / 16)
    }

    fn take_definition(&mut self, record: Record<'static>) {
        match record {
            Record::Schema { header, data } => {
                self.schemas.entry(header.id).or_insert(SchemaRecord {
                    name: header.name,
                    encoding: header.encoding,
                    data: data.into_owned(),
                });
            }
            Record::Channel(c) => {
                self.channels.entry(c.id).or_insert(ChannelRecord {
                    topic: c.topic,
                    schema_id: c.schema_id,
                    message_encoding: c.message_encoding,
                    metadata: c.metadata,
                });
            }
            _ => {}
        }
    }

    /// Interprets one top-level record at `at`. `Ok(false)`: the data section ends here.
    fn take_record(&mut self, at: u64, opcode: u8, body: &[u8]) -> Result<bool, Bad> {
        let next = at + 9 + body.len() as u64;
        if opcode == op::MESSAGE_INDEX {
            if let Some(i) = self.counting_lost
                && body.len() >= 6
            {
                let n = u32::from_le_bytes(body[2..6].try_into().expect("4 bytes")) as u64 / 16;
                let d = &mut self.damage[i];
                d.messages_lost = Some(d.messages_lost.unwrap_or(0) + n);
            }
            return Ok(true);
        }
        self.counting_lost = None;
        let record = parse_needed(opcode, body).map_err(|e| Bad {
            kind: "record",
            message: format!("record (opcode 0x{opcode:02X}): {e}"),
            next: Some(next),
        })?;
        let Some(record) = record else {
            return Ok(true); // a record kind messages do not need (attachments, indexes...)
        };
        match record {
            Record::Chunk { header, data } => {
                self.chunked = true;
                let bad = |kind, message| Bad {
                    kind,
                    message,
                    next: Some(next),
                };
                let (inner, error) = chunk_records(&header, &data).map_err(|e| {
                    let kind = if e.contains("CRC") {
                        "chunk_crc"
                    } else {
                        "chunk_unreadable"
                    };
                    bad(kind, format!("chunk: {e}; none of its messages used"))
                })?;
                if let Some(e) = error {
                    if header.uncompressed_crc != 0 {
                        // The CRC held, so the chunk was written this way: keep none of it
                        // rather than guess which records are right.
                        return Err(bad(
                            "chunk_records",
                            format!("chunk: {e}; none of its messages used"),
                        ));
                    }
                    for r in inner {
                        self.take_inner(r);
                    }
                    return Err(bad("chunk_records", format!("chunk: {e}")));
                }
                for r in inner {
                    self.take_inner(r);
                }
                Ok(true)
            }
            Record::DataEnd(_) | Record::Footer(_) => Ok(false),
            // Writers put every message of a chunked file in a chunk, where a CRC covers it;
            // a message record between chunks is most likely another record whose opcode
            // byte was damaged (a flipped bit turns a message index, 0x07, into 0x05), and
            // its bytes are unverified: reported, not handed out. (Found by fuzzing.)
            Record::Message { .. } if self.chunked => Err(Bad {
                kind: "record",
                message: "a message record outside any chunk of a chunked file (a damaged \
                          record, most likely): not used"
                    .into(),
                next: Some(next),
            }),
            other => {
                self.take_inner(other.into_owned());
                Ok(true)
            }
        }
    }

    fn take_inner(&mut self, record: Record<'static>) {
        match record {
            Record::Schema { .. } | Record::Channel(_) => self.take_definition(record),
            Record::Message { header, data } => {
                if self.defs_only {
                    return;
                }
                let id = header.channel_id;
                let known = self.channels.get(&id).map(|c| c.schema_id);
                let needs_pass = match known {
                    None => true,
                    Some(schema) => schema != 0 && !self.schemas.contains_key(&schema),
                };
                if needs_pass && !self.prescanned {
                    self.prescan_definitions();
                }
                let Some(ch) = self.channels.get(&id) else {
                    self.lost_messages += 1;
                    let at = self.record_at;
                    let i = *self.unknown_channels.entry(id).or_insert_with(|| {
                        self.damage.push(Damage {
                            messages_lost: Some(0),
                            ..Damage::note(
                                at,
                                "unknown_channel",
                                format!(
                                    "messages on channel {id}, whose channel record was lost \
                                     (first in the chunk at byte {at})"
                                ),
                            )
                        });
                        self.damage.len() - 1
                    });
                    let d = &mut self.damage[i];
                    d.messages_lost = Some(d.messages_lost.unwrap_or(0) + 1);
                    return;
                };
                let type_name = self
                    .schemas
                    .get(&ch.schema_id)
                    .map(|s| s.name.clone())
                    .unwrap_or_default();
                self.pending.push_back(McapMessage {
                    channel_id: id,
                    sequence: header.sequence,
                    publish_time: header.publish_time,
                    message: LogMessage {
                        topic: ch.topic.clone(),
                        type_name,
                        encoding: ch.message_encoding.clone(),
                        log_time_ns: header.log_time,
                        data: data.into_owned(),
                    },
                });
            }
            _ => {}
        }
    }

    /// One pass over the rest of the file for schemas and channels only, for messages whose
    /// channel was defined in a damaged chunk before them or will be in a later one. Reading
    /// then goes on where it was.
    fn prescan_definitions(&mut self) {
        self.prescanned = true;
        let saved = (
            self.pos,
            self.done,
            self.damage.len(),
            self.lost_messages,
            self.counting_lost.take(),
            self.record_at,
        );
        self.defs_only = true;
        self.done = false;
        while !self.done {
            self.step();
        }
        self.defs_only = false;
        self.pos = saved.0;
        self.done = saved.1;
        self.damage.truncate(saved.2);
        self.lost_messages = saved.3;
        self.counting_lost = saved.4;
        self.record_at = saved.5;
    }

    /// Whether a record may start at `at`: the end of the file, or a known opcode with a body
    /// that fits.
    fn record_may_start(&mut self, at: u64) -> bool {
        if at == self.len {
            return true;
        }
        if at > self.len || self.len - at < 9 {
            return false;
        }
        self.resync_work += SMALL_READ_COST;
        let mut head = [0u8; 9];
        if self.read_exact_at(at, &mut head).is_err() {
            return false;
        }
        let len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes"));
        (op::HEADER..=op::DATA_END).contains(&head[0]) && len <= self.len - at - 9
    }

    /// Whether resync may spend `cost` more bytes verifying a candidate; charges them if so.
    fn charge(&mut self, cost: u64) -> bool {
        if self.resync_work.saturating_add(cost) > self.resync_budget {
            return false;
        }
        self.resync_work += cost;
        true
    }

    /// Whether the record at `at` (opcode and length as read) is one to resume at: cheap checks
    /// of its header first, then, for a chunk, its CRC.
    fn candidate(&mut self, at: u64, opcode: u8, body_len: u64) -> bool {
        if body_len == 0 || body_len > self.len - at - 9 || body_len > MAX_RECORD_BYTES {
            return false;
        }
        if self.resync_work >= self.resync_budget {
            return false;
        }
        let end = at + 9 + body_len;
        match opcode {
            op::CHUNK => {
                let mut h = [0u8; 44];
                if body_len < 40 || !self.charge(SMALL_READ_COST) {
                    return false;
                }
                let n = (body_len as usize).min(44);
                if self.read_exact_at(at + 9, &mut h[..n]).is_err() {
                    return false;
                }
                let usize_ = u64::from_le_bytes(h[16..24].try_into().expect("8 bytes"));
                let crc = u32::from_le_bytes(h[24..28].try_into().expect("4 bytes"));
                let clen = u32::from_le_bytes(h[28..32].try_into().expect("4 bytes")) as usize;
                if clen > 4 || 40 + clen > n {
                    return false;
                }
                let compression = &h[32..32 + clen];
                let records_len =
                    u64::from_le_bytes(h[32 + clen..40 + clen].try_into().expect("8 bytes"));
                let consistent = matches!(compression, b"" | b"zstd" | b"lz4")
                    && records_len.checked_add(40 + clen as u64) == Some(body_len)
                    && usize_ <= MAX_CHUNK_UNCOMPRESSED
                    && (!compression.is_empty() || usize_ == records_len);
                // Without a CRC, only the record after it can vouch for the chunk.
                if !consistent || (crc == 0 && !self.record_may_start(end)) {
                    return false;
                }
                if !self.charge(body_len + usize_) {
                    return false;
                }
                let Ok(Some((op, body))) = self.read_record(at) else {
                    return false;
                };
                match parse_needed(op, &body) {
                    Ok(Some(Record::Chunk { header, data })) => {
                        matches!(chunk_records(&header, &data), Ok((_, None)))
                    }
                    _ => false,
                }
            }
            op::MESSAGE => {
                if body_len < 22 || self.chunked || !self.charge(SMALL_READ_COST) {
                    return false;
                }
                let mut id = [0u8; 2];
                if self.read_exact_at(at + 9, &mut id).is_err() {
                    return false;
                }
                self.channels.contains_key(&u16::from_le_bytes(id)) && self.record_may_start(end)
            }
            op::SCHEMA | op::CHANNEL => {
                if body_len > 1 << 20 || !self.charge(body_len.max(SMALL_READ_COST)) {
                    return false;
                }
                if !self.record_may_start(end) {
                    return false;
                }
                let Ok(Some((op, body))) = self.read_record(at) else {
                    return false;
                };
                match parse_needed(op, &body) {
                    Ok(Some(Record::Schema { header, .. })) => {
                        header.id != 0 && !header.name.is_empty()
                    }
                    Ok(Some(Record::Channel(c))) => !c.topic.is_empty(),
                    _ => false,
                }
            }
            _ => false,
        }
    }

    /// After damage at `from - 1`: the next offset where a record to resume at starts, scanning
    /// forward (never past the next chunk the summary's index knows), and how many of the bytes
    /// passed over were zero. Linear: each byte is looked at once, and verifying candidates is
    /// bounded by the resync budget.
    fn resync(&mut self, from: u64) -> (Option<u64>, u64) {
        const CANDIDATES: [u8; 4] = [op::CHUNK, op::SCHEMA, op::CHANNEL, op::MESSAGE];
        let known_next = self
            .indexed_chunks
            .iter()
            .map(|c| c.start)
            .find(|&s| s >= from && s < self.len);
        let until = known_next.unwrap_or(self.len);
        let mut zeros = 0u64;
        let mut window_start = from;
        let mut window = vec![0u8; 1 << 16];
        while window_start + 9 <= until {
            let Some(n) = self.read_window(window_start, &mut window) else {
                return (None, zeros);
            };
            if n < 9 {
                break;
            }
            let starts = ((n - 8) as u64).min(until - window_start) as usize;
            for i in 0..starts {
                let opcode = window[i];
                zeros += u64::from(opcode == 0);
                if !CANDIDATES.contains(&opcode) {
                    continue;
                }
                let body_len =
                    u64::from_le_bytes(window[i + 1..i + 9].try_into().expect("8 bytes"));
                let at = window_start + i as u64;
                if self.candidate(at, opcode, body_len) {
                    return (Some(at), zeros);
                }
            }
            window_start += starts as u64;
        }
        let end = known_next.unwrap_or(self.len);
        zeros += self.zeros_between(window_start, end);
        (known_next, zeros)
    }

    /// How many of the few bytes in `[from, to)` (under a window) are zero.
    fn zeros_between(&mut self, from: u64, to: u64) -> u64 {
        let mut buf = vec![0u8; (to.saturating_sub(from)).min(1 << 16) as usize];
        match self.read_window(from, &mut buf) {
            Some(n) => buf[..n].iter().filter(|&&b| b == 0).count() as u64,
            None => 0,
        }
    }

    /// Takes the record at `self.pos`, or records the damage there and moves past it.
    fn step(&mut self) {
        let at = self.pos;
        self.record_at = at;
        let outcome = self.read_record(at).and_then(|r| match r {
            None => Ok(None),
            Some((opcode, body)) => {
                let next = at + 9 + body.len() as u64;
                self.take_record(at, opcode, &body)
                    .map(|more| Some((more, next)))
            }
        });
        match outcome {
            Ok(None) | Ok(Some((false, _))) => {
                self.done = true;
                if !self.defs_only
                    && let Some(d) = self.summary_damage.take()
                {
                    self.damage.push(d);
                }
            }
            Ok(Some((true, next))) => self.pos = next,
            Err(bad) => {
                // Trust the record's own length only if a record follows where it says.
                if let Some(next) = bad.next
                    && self.record_may_start(next)
                {
                    let mut d = Damage::new(at, bad.kind, bad.message, next - at);
                    d.messages_lost = self.indexed_messages_in(at, next);
                    self.damage.push(d);
                    if self
                        .damage
                        .last()
                        .is_some_and(|d| d.messages_lost.is_none())
                    {
                        self.counting_lost = Some(self.damage.len() - 1);
                    }
                    self.pos = next;
                    return;
                }
                let (resume, zeros) = self.resync(at + 1);
                let end = resume.unwrap_or(self.len);
                // Mostly zeros: what a power cut (or a zeroed block) leaves, whatever the first
                // bad record said.
                let (kind, message) = if zeros >= 9 && zeros * 10 >= (end - at) * 9 {
                    (
                        "zero_filled",
                        format!(
                            "{}; {zeros} of the {} bytes passed over are zeros (as a power cut \
                             or a zeroed block leaves)",
                            bad.message,
                            end - at
                        ),
                    )
                } else {
                    (bad.kind, bad.message)
                };
                let mut d = Damage::new(at, kind, message, end - at);
                d.messages_lost = self.indexed_messages_in(at, end);
                self.damage.push(d);
                match resume {
                    Some(r) => self.pos = r,
                    None => {
                        self.done = true;
                        if !self.defs_only
                            && let Some(d) = self.summary_damage.take()
                        {
                            self.damage.push(d);
                        }
                    }
                }
            }
        }
    }

    /// The next message with its MCAP fields, or `None` at the end.
    pub fn next_mcap_message(&mut self) -> Option<McapMessage> {
        loop {
            if let Some(m) = self.pending.pop_front() {
                return Some(m);
            }
            if self.done {
                return None;
            }
            self.step();
        }
    }

    /// The next message, or `None` at the end (damage is recorded, not returned).
    pub fn next_message(&mut self) -> Option<LogMessage> {
        self.next_mcap_message().map(|m| m.message)
    }
}

impl<R: Read + Seek> Iterator for McapReader<R> {
    type Item = LogMessage;
    fn next(&mut self) -> Option<LogMessage> {
        self.next_message()
    }
}

/// The parts of a chunk index record the reader uses: the chunk's start and where its message
/// index records are (`None` if the record does not parse).
fn parse_chunk_index(body: &[u8]) -> Option<IndexedChunk> {
    let u64_at = |i: usize| -> Option<u64> {
        Some(u64::from_le_bytes(body.get(i..i + 8)?.try_into().ok()?))
    };
    let start = u64_at(16)?;
    let length = u64_at(24)?;
    let map_len = u32::from_le_bytes(body.get(32..36)?.try_into().ok()?) as usize;
    let map = body.get(36..36usize.checked_add(map_len)?)?;
    if !map_len.is_multiple_of(10) {
        return None;
    }
    let message_index_offsets = map
        .chunks_exact(10)
        .map(|e| u64::from_le_bytes(e[2..10].try_into().expect("8 bytes")))
        .collect();
    Some(IndexedChunk {
        start,
        length,
        message_index_offsets,
    })
}

/// Parses the record kinds reading messages needs (header, footer, schema, channel, message,
/// chunk, data end); `None` for the others, which are skipped unparsed: `mcap`'s parser panics
/// on some malformed attachment records (found by fuzzing), and nothing here needs them.
fn parse_needed(opcode: u8, body: &[u8]) -> Result<Option<Record<'_>>, String> {
    match opcode {
        op::HEADER
        | op::FOOTER
        | op::SCHEMA
        | op::CHANNEL
        | op::MESSAGE
        | op::CHUNK
        | op::DATA_END => mcap::read::parse_record(opcode, body)
            .map(Some)
            .map_err(|e| e.to_string()),
        _ => Ok(None),
    }
}

/// The records of a chunk: decompressed (bounded by the sizes the header claims, checked
/// first), CRC-checked, then parsed one by one. `Err`: nothing in the chunk is usable; `Ok` with
/// an error: the records before the first bad one, and what was wrong.
///
/// Written here rather than through `mcap::read::ChunkReader`, which allocates whatever size a
/// (possibly damaged) header claims and follows chunks nested in chunks (found by fuzzing).
fn chunk_records(
    h: &mcap::records::ChunkHeader,
    data: &[u8],
) -> Result<(Vec<Record<'static>>, Option<String>), String> {
    if h.uncompressed_size > MAX_CHUNK_UNCOMPRESSED {
        return Err(format!(
            "chunk claims {} bytes uncompressed, more than the {} MiB limit on a decompressed chunk",
            h.uncompressed_size,
            MAX_CHUNK_UNCOMPRESSED >> 20
        ));
    }
    let size = h.uncompressed_size as usize;
    let raw: std::borrow::Cow<[u8]> = match h.compression.as_str() {
        "" => std::borrow::Cow::Borrowed(data),
        "zstd" => zstd::bulk::decompress(data, size)
            .map_err(|e| format!("zstd: {e}"))?
            .into(),
        "lz4" => {
            let mut out = Vec::with_capacity(size);
            let decoder = lz4::Decoder::new(data).map_err(|e| format!("lz4: {e}"))?;
            decoder
                .take(size as u64 + 1)
                .read_to_end(&mut out)
                .map_err(|e| format!("lz4: {e}"))?;
            out.into()
        }
        other => {
            return Err(format!(
                "chunk compressed with `{other}`, which this reader does not know"
            ));
        }
    };
    if raw.len() != size {
        return Err(format!(
            "chunk holds {} bytes, its header says {size}",
            raw.len()
        ));
    }
    if h.uncompressed_crc != 0 && crc32fast::hash(&raw) != h.uncompressed_crc {
        return Err("chunk CRC mismatch".to_string());
    }
    let mut records = Vec::new();
    let mut pos = 0usize;
    while pos < raw.len() {
        if raw.len() - pos < 9 {
            return Ok((
                records,
                Some(format!("record header cut short at chunk byte {pos}")),
            ));
        }
        let opcode = raw[pos];
        let len = u64::from_le_bytes(raw[pos + 1..pos + 9].try_into().expect("8 bytes"));
        let left = (raw.len() - pos - 9) as u64;
        if len > left {
            return Ok((
                records,
                Some(format!(
                    "record at chunk byte {pos} claims {len} bytes, {left} left"
                )),
            ));
        }
        let body = &raw[pos + 9..pos + 9 + len as usize];
        if opcode == op::CHUNK {
            return Ok((
                records,
                Some(format!("chunk nested in a chunk at chunk byte {pos}")),
            ));
        }
        match parse_needed(opcode, body) {
            Ok(Some(r)) => records.push(r.into_owned()),
            Ok(None) => {}
            Err(e) => return Ok((records, Some(format!("record at chunk byte {pos}: {e}")))),
        }
        pos += 9 + len as usize;
    }
    Ok((records, None))
}

/// `read` until `buf` is full or the end of the file.
fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}
