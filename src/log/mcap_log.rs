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
        Ok(LogWriter {
            path: path.to_path_buf(),
            writer: Some(writer),
            file,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            sequences: HashMap::new(),
            last_flush: Instant::now(),
            flush_interval: Duration::from_secs(1),
            sync_chunks: true,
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
    /// Byte offset in the file where the bad record starts.
    pub offset: u64,
    pub message: String,
    /// Bytes skipped before reading could resume (to the end of file if it never did).
    pub skipped_bytes: u64,
}

#[derive(Debug, Clone)]
struct ChannelInfo {
    topic: String,
    type_name: String,
    encoding: String,
}

/// Streams the messages of an MCAP file in file order, with bounded memory (one chunk at a
/// time). Damage is recorded in [`McapReader::damage`], never fatal.
pub struct McapReader<R = BufReader<File>> {
    path: PathBuf,
    file: R,
    len: u64,
    pos: u64,
    schemas: HashMap<u16, (String, String)>,
    channels: HashMap<u16, ChannelInfo>,
    pending: VecDeque<LogMessage>,
    done: bool,
    damage: Vec<Damage>,
    /// Messages known to be lost in damaged chunks.
    pub lost_messages: u64,
}

impl McapReader {
    pub fn open(path: &Path) -> Result<McapReader, LogError> {
        let io = |source| LogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        McapReader::from_reader(BufReader::with_capacity(1 << 16, file), len, path)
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
        let mut magic = [0u8; 8];
        let got = read_up_to(&mut file, &mut magic).map_err(io)?;
        if got < 8 || magic != mcap::MAGIC {
            return Err(LogError::UnknownFormat {
                path: path.to_path_buf(),
                start: magic[..got].to_vec(),
            });
        }
        Ok(McapReader {
            path: path.to_path_buf(),
            file,
            len,
            pos: 8,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            pending: VecDeque::new(),
            done: false,
            damage: Vec::new(),
            lost_messages: 0,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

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

    /// Reads the record at `at`: (opcode, body), or why not.
    fn read_record(&mut self, at: u64) -> Result<Option<(u8, Vec<u8>)>, String> {
        if at >= self.len {
            return Ok(None);
        }
        if self.len - at < 9 {
            return Err(format!(
                "record header cut short ({} of 9 bytes)",
                self.len - at
            ));
        }
        self.file
            .seek(SeekFrom::Start(at))
            .map_err(|e| e.to_string())?;
        let mut head = [0u8; 9];
        self.file.read_exact(&mut head).map_err(|e| e.to_string())?;
        let opcode = head[0];
        let body_len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes"));
        let left = self.len - at - 9;
        if body_len > left {
            return Err(format!(
                "record (opcode 0x{opcode:02X}) claims {body_len} bytes, only {left} left: the file is cut short or damaged"
            ));
        }
        if body_len > MAX_RECORD_BYTES {
            return Err(format!(
                "record (opcode 0x{opcode:02X}) claims {body_len} bytes"
            ));
        }
        let mut body = vec![0u8; body_len as usize];
        self.file.read_exact(&mut body).map_err(|e| e.to_string())?;
        Ok(Some((opcode, body)))
    }

    /// Interprets one top-level record. `Err` means the record is damaged.
    fn take_record(&mut self, opcode: u8, body: &[u8]) -> Result<bool, String> {
        let Some(record) = parse_needed(opcode, body)? else {
            return Ok(true); // a record kind messages do not need (attachments, indexes...)
        };
        match record {
            Record::Chunk { header, data } => {
                let (inner, error) = chunk_records(&header, &data)?;
                if let Some(e) = error {
                    let parsed = inner
                        .iter()
                        .filter(|r| matches!(r, Record::Message { .. }))
                        .count();
                    if header.uncompressed_crc != 0 {
                        // Some bytes are wrong and we cannot tell which: keep none of it.
                        self.lost_messages += parsed as u64;
                        return Err(format!(
                            "chunk: {e}; its {parsed} readable messages dropped"
                        ));
                    }
                    for r in inner {
                        self.take_inner(r);
                    }
                    return Err(format!("chunk: {e}"));
                }
                for r in inner {
                    self.take_inner(r);
                }
                Ok(true)
            }
            Record::DataEnd(_) | Record::Footer(_) => Ok(false),
            other => {
                self.take_inner(other.into_owned());
                Ok(true)
            }
        }
    }

    fn take_inner(&mut self, record: Record<'static>) {
        match record {
            Record::Schema { header, .. } => {
                self.schemas
                    .insert(header.id, (header.name, header.encoding));
            }
            Record::Channel(c) => {
                let type_name = self
                    .schemas
                    .get(&c.schema_id)
                    .map(|s| s.0.clone())
                    .unwrap_or_default();
                self.channels.insert(
                    c.id,
                    ChannelInfo {
                        topic: c.topic,
                        type_name,
                        encoding: c.message_encoding,
                    },
                );
            }
            Record::Message { header, data } => match self.channels.get(&header.channel_id) {
                Some(ch) => self.pending.push_back(LogMessage {
                    topic: ch.topic.clone(),
                    type_name: ch.type_name.clone(),
                    encoding: ch.encoding.clone(),
                    log_time_ns: header.log_time,
                    data: data.into_owned(),
                }),
                None => self.lost_messages += 1,
            },
            _ => {}
        }
    }

    /// After damage at `from`: the next offset where a record parses (a chunk, or a schema,
    /// channel or message record), scanning forward. `None`: none before the end.
    fn resync(&mut self, from: u64) -> Option<u64> {
        const CANDIDATES: [u8; 4] = [op::CHUNK, op::SCHEMA, op::CHANNEL, op::MESSAGE];
        let mut window_start = from;
        let mut window = vec![0u8; 1 << 16];
        while window_start + 9 <= self.len {
            if self.file.seek(SeekFrom::Start(window_start)).is_err() {
                return None;
            }
            let n = read_up_to(&mut self.file, &mut window).ok()?;
            if n < 9 {
                return None;
            }
            for i in 0..n - 8 {
                let opcode = window[i];
                if !CANDIDATES.contains(&opcode) {
                    continue;
                }
                let body_len =
                    u64::from_le_bytes(window[i + 1..i + 9].try_into().expect("8 bytes"));
                let at = window_start + i as u64;
                if body_len == 0 || body_len > self.len - at - 9 || body_len > MAX_RECORD_BYTES {
                    continue;
                }
                let Ok(Some((op, body))) = self.read_record(at) else {
                    continue;
                };
                let Ok(Some(record)) = parse_needed(op, &body) else {
                    continue;
                };
                let plausible = match &record {
                    Record::Chunk { header, data } => {
                        matches!(chunk_records(header, data), Ok((_, None)))
                    }
                    Record::Message { header, .. } => {
                        self.channels.contains_key(&header.channel_id)
                    }
                    Record::Schema { header, .. } => header.id != 0 && !header.name.is_empty(),
                    Record::Channel(c) => !c.topic.is_empty(),
                    _ => false,
                };
                if plausible {
                    return Some(at);
                }
            }
            window_start += (n - 8) as u64;
        }
        None
    }

    /// The next message, or `None` at the end (damage is recorded, not returned).
    pub fn next_message(&mut self) -> Option<LogMessage> {
        loop {
            if let Some(m) = self.pending.pop_front() {
                return Some(m);
            }
            if self.done {
                return None;
            }
            let at = self.pos;
            let outcome = self.read_record(at).and_then(|r| match r {
                None => Ok(None),
                Some((opcode, body)) => {
                    let next = at + 9 + body.len() as u64;
                    self.take_record(opcode, &body)
                        .map(|more| Some((more, next)))
                }
            });
            match outcome {
                Ok(None) | Ok(Some((false, _))) => self.done = true,
                Ok(Some((true, next))) => self.pos = next,
                Err(message) => {
                    let resume = self.resync(at + 1);
                    let skipped = resume.unwrap_or(self.len) - at;
                    self.damage.push(Damage {
                        offset: at,
                        message,
                        skipped_bytes: skipped,
                    });
                    match resume {
                        Some(r) => self.pos = r,
                        None => self.done = true,
                    }
                }
            }
        }
    }
}

impl<R: Read + Seek> Iterator for McapReader<R> {
    type Item = LogMessage;
    fn next(&mut self) -> Option<LogMessage> {
        self.next_message()
    }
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
