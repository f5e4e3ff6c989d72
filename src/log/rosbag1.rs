//! ROS 1 bag files (format 2.0): a writer, and a streaming reader that survives damage.
//!
//! # The format
//!
//! A bag is the magic line `#ROSBAG V2.0\n` followed by records. Each record is
//! `header_len: u32, header, data_len: u32, data`, where the header is a list of fields
//! `field_len: u32, name=value` and the 1-byte field `op` says what the record is:
//!
//! | op | record | header fields | data |
//! |----|--------|---------------|------|
//! | 0x03 | bag header | `index_pos` u64, `conn_count` u32, `chunk_count` u32 | spaces, so `header_len + data_len` = 4096 (as rosbag writes it) |
//! | 0x05 | chunk | `compression` (`none`, `bz2`, `lz4`), `size` u32 (uncompressed) | connection and message records |
//! | 0x07 | connection | `conn` u32, `topic` | fields `topic`, `type`, `md5sum`, `message_definition`, optional `callerid`, `latching` |
//! | 0x02 | message data | `conn` u32, `time` (secs u32, nsecs u32) | the ROS 1 serialised message |
//! | 0x04 | index data | `ver`=1, `conn`, `count` | `count` × (time, offset u32 into the chunk's data) |
//! | 0x06 | chunk info | `ver`=1, `chunk_pos` u64, `start_time`, `end_time`, `count` | `count` × (conn u32, messages u32) |
//!
//! Layout: magic, bag header, then per chunk the chunk record followed by one index data record
//! per connection in it; after the last chunk, every connection record again and one chunk info
//! per chunk. `index_pos` in the bag header points at those trailing connection records; it is 0
//! until the writer finishes, so a bag from a killed recorder says 0.
//!
//! # Reading damaged bags
//!
//! [`BagReader`] walks records in file order, one chunk in memory at a time, and does not need
//! the index (it reads it when present, for the connections). Errors are items of the iterator,
//! not its end: on damage it yields every message before it, then an error with the byte offset,
//! then scans forward for the next record that parses as a chunk header and goes on from there
//! ([`BagReader::skipped_bytes`] counts what it passed over). A file cut short yields every
//! complete record of the last chunk, then an error.
//!
//! Chunks may be uncompressed, bz2 (`rosbag record -j`) or lz4 (`--lz4`: roslz4 writes the LZ4
//! *frame* format). A compressed chunk's records have no file offsets of their own: errors
//! inside one name the chunk's offset and the record's offset in the uncompressed data, and
//! reading goes on at the next chunk (the chunk's length is known good).
//!
//! Not for: encrypted bags, or random access by time (this reader streams).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{self, BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::Path;

use thiserror::Error;

use super::msgs::{MsgError, RosMessage};

/// The first 13 bytes of every format 2.0 bag.
pub const MAGIC: &[u8; 13] = b"#ROSBAG V2.0\n";

/// `header_len + data_len` of the bag header record, as rosbag pads it, so the record can be
/// rewritten in place when the bag is finished.
const BAG_HEADER_SIZE: usize = 4096;

/// rosbag's default chunk size (uncompressed bytes before a chunk is closed).
pub const DEFAULT_CHUNK_THRESHOLD: usize = 768 * 1024;

const OP_MSG_DATA: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_INDEX_DATA: u8 = 0x04;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;

/// Record headers are a few fields of a few bytes; anything longer is damage, refused before
/// it is allocated.
const MAX_HEADER_LEN: u32 = 1 << 20;

/// A chunk header (`compression`, `op`, `size`) is about 40 bytes; the resync scan looks for
/// headers up to this long.
const MAX_CHUNK_HEADER_LEN: usize = 1024;

/// How much the resync scan reads at a time.
const SCAN_WINDOW: usize = 64 * 1024;

const NANOS_PER_SEC: u64 = 1_000_000_000;

// ---------------------------------------------------------------------------------------------
// Errors

/// What went wrong reading or writing a bag. Reader errors carry the file offset of the record
/// (or field) concerned.
#[derive(Debug, Error)]
pub enum BagError {
    /// The underlying file failed.
    #[error("I/O error at byte {offset}: {source}")]
    Io {
        offset: u64,
        #[source]
        source: io::Error,
    },
    /// The file does not start with the format 2.0 magic.
    #[error(
        "not a ROS 1 bag (format 2.0): expected the file to start with \"#ROSBAG V2.0\\n\", found {found:?}"
    )]
    NotABag { found: String },
    /// A record extends past the end of the file (cut short, or a damaged length).
    #[error(
        "byte {offset}: {what} runs past the end of the file (needs {need} bytes, {left} left)"
    )]
    Truncated {
        offset: u64,
        what: String,
        need: u64,
        left: u64,
    },
    /// A record does not parse as the format says.
    #[error("byte {offset}: damaged {what}: {detail}")]
    Malformed {
        offset: u64,
        what: &'static str,
        detail: String,
    },
    /// The bag header points at an index beyond the end of the file.
    #[error(
        "the bag header puts the index at byte {index_pos} but the file ends at byte {len}: \
         the file is truncated"
    )]
    IndexMissing { index_pos: u64, len: u64 },
    /// A chunk compressed with something other than bz2 or lz4.
    #[error(
        "byte {offset}: chunk compressed with `{compression}`, which this reader does not know \
         (it reads `none`, `bz2` and `lz4`)"
    )]
    UnknownCompression { offset: u64, compression: String },
    /// A bz2 or lz4 chunk whose data does not decompress to the size its header gives.
    #[error("byte {offset}: {compression} chunk does not decompress: {detail}")]
    Decompress {
        offset: u64,
        compression: String,
        detail: String,
    },
    /// Damage inside a compressed chunk, at `inner` in its uncompressed data.
    #[error("byte {offset}: in the {compression} chunk, at uncompressed byte {inner}: {detail}")]
    InCompressedChunk {
        offset: u64,
        compression: String,
        inner: u64,
        detail: String,
    },
    /// A message whose connection no connection record declared.
    #[error("byte {offset}: message on connection {conn}, which no connection record declares")]
    UnknownConnection { offset: u64, conn: u32 },
    /// Writer: a connection id that [`BagWriter::add_connection`] did not return.
    #[error("connection {conn} was not added to this bag")]
    NoSuchConnection { conn: u32 },
    /// Writer: a time past what ROS 1 time (u32 seconds, the year 2106) holds.
    #[error("time {time_ns} ns is past what ROS 1 time (u32 seconds) can hold")]
    TimeOutOfRange { time_ns: u64 },
    /// Writer: a message or chunk over the format's 4 GiB limit.
    #[error("{what} of {len} bytes is too large for a bag record (at most 4 GiB)")]
    TooLarge { what: &'static str, len: usize },
}

fn io_err(offset: u64, source: io::Error) -> BagError {
    BagError::Io { offset, source }
}

fn malformed(offset: u64, what: &'static str, detail: impl Into<String>) -> BagError {
    BagError::Malformed {
        offset,
        what,
        detail: detail.into(),
    }
}

// ---------------------------------------------------------------------------------------------
// Public types

/// A connection: one topic with one message type, as a connection record declares it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Connection {
    /// The `conn` id messages refer to.
    pub id: u32,
    pub topic: String,
    /// ROS 1 type name, e.g. `sensor_msgs/LaserScan`.
    pub msg_type: String,
    pub md5sum: String,
    pub message_definition: String,
    pub callerid: Option<String>,
    pub latching: bool,
}

/// One message as stored: its connection, topic, receive time and ROS 1 serialised bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BagMessage {
    pub conn: u32,
    pub topic: String,
    /// Record time in nanoseconds since the Unix epoch.
    pub time_ns: u64,
    pub data: Vec<u8>,
}

impl BagMessage {
    /// Decodes the data as `M` (the caller checks the connection's type).
    pub fn decode<M: RosMessage>(&self) -> Result<M, MsgError> {
        M::from_ros1(&self.data)
    }
}

/// A chunk info record: where a chunk is, its time span and its messages per connection.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChunkInfo {
    /// File offset of the chunk record.
    pub chunk_pos: u64,
    pub start_ns: u64,
    pub end_ns: u64,
    /// `(conn, message count)` pairs.
    pub message_counts: Vec<(u32, u32)>,
}

/// Messages on one topic, from [`BagReader::summary`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicSummary {
    /// Type of the first connection seen on the topic.
    pub msg_type: String,
    pub count: u64,
    /// Earliest and latest record time (bags need not be in time order).
    pub first_ns: u64,
    pub last_ns: u64,
}

/// What [`BagReader::summary`] found in the rest of a bag.
#[derive(Debug, Default)]
pub struct BagSummary {
    pub topics: BTreeMap<String, TopicSummary>,
    pub messages: u64,
    /// Every error met, in file order; the walk went on past each.
    pub errors: Vec<BagError>,
    pub skipped_bytes: u64,
}

// ---------------------------------------------------------------------------------------------
// Record headers

/// The `name=value` fields of a record header, borrowed from its bytes.
struct Fields<'a>(Vec<(&'a [u8], &'a [u8])>);

/// Where a record is and what it is, to word errors.
#[derive(Clone, Copy)]
struct Rec {
    offset: u64,
    what: &'static str,
}

/// Splits a header into fields; the error is `(offset within bytes, detail)`, and costs
/// nothing to build because the resync scan calls this at every candidate offset.
fn parse_fields(bytes: &[u8]) -> Result<Fields<'_>, (usize, &'static str)> {
    let mut list = Vec::new();
    let mut rest = bytes;
    while !rest.is_empty() {
        let at = bytes.len() - rest.len();
        let Some((len, tail)) = rest.split_first_chunk::<4>() else {
            return Err((at, "field length cut short"));
        };
        let len = u32::from_le_bytes(*len) as usize;
        if len > tail.len() {
            return Err((at, "field runs past the end of the header"));
        }
        let (field, next) = tail.split_at(len);
        let Some(eq) = field.iter().position(|&b| b == b'=') else {
            return Err((at, "field without `=`"));
        };
        list.push((&field[..eq], &field[eq + 1..]));
        rest = next;
    }
    Ok(Fields(list))
}

fn parse_fields_at<'a>(
    bytes: &'a [u8],
    offset: u64,
    what: &'static str,
) -> Result<Fields<'a>, BagError> {
    parse_fields(bytes).map_err(|(at, detail)| malformed(offset + at as u64, what, detail))
}

impl<'a> Fields<'a> {
    fn get(&self, name: &str) -> Option<&'a [u8]> {
        self.0
            .iter()
            .find(|(n, _)| *n == name.as_bytes())
            .map(|(_, v)| *v)
    }

    fn require(&self, name: &str, rec: Rec) -> Result<&'a [u8], BagError> {
        self.get(name)
            .ok_or_else(|| malformed(rec.offset, rec.what, format!("no `{name}` field")))
    }

    fn fixed<const N: usize>(&self, name: &str, rec: Rec) -> Result<[u8; N], BagError> {
        let v = self.require(name, rec)?;
        <[u8; N]>::try_from(v).map_err(|_| {
            malformed(
                rec.offset,
                rec.what,
                format!("field `{name}` has {} bytes, expected {N}", v.len()),
            )
        })
    }

    fn op(&self, rec: Rec) -> Result<u8, BagError> {
        Ok(self.fixed::<1>("op", rec)?[0])
    }

    fn u32(&self, name: &str, rec: Rec) -> Result<u32, BagError> {
        Ok(u32::from_le_bytes(self.fixed(name, rec)?))
    }

    fn u64(&self, name: &str, rec: Rec) -> Result<u64, BagError> {
        Ok(u64::from_le_bytes(self.fixed(name, rec)?))
    }

    /// A ROS 1 time field (secs u32, nsecs u32) in nanoseconds.
    fn time(&self, name: &str, rec: Rec) -> Result<u64, BagError> {
        Ok(time_from_bytes(self.fixed(name, rec)?))
    }

    fn string(&self, name: &str, rec: Rec) -> Result<String, BagError> {
        Ok(lossy(self.require(name, rec)?))
    }
}

fn lossy(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn time_from_bytes(b: [u8; 8]) -> u64 {
    let secs = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    let nsecs = u32::from_le_bytes([b[4], b[5], b[6], b[7]]);
    // Cannot overflow: u32::MAX * 1e9 + u32::MAX < u64::MAX.
    u64::from(secs) * NANOS_PER_SEC + u64::from(nsecs)
}

fn time_to_bytes(time_ns: u64) -> Result<[u8; 8], BagError> {
    let secs =
        u32::try_from(time_ns / NANOS_PER_SEC).map_err(|_| BagError::TimeOutOfRange { time_ns })?;
    let nsecs = (time_ns % NANOS_PER_SEC) as u32;
    let mut b = [0; 8];
    b[..4].copy_from_slice(&secs.to_le_bytes());
    b[4..].copy_from_slice(&nsecs.to_le_bytes());
    Ok(b)
}

/// A record inside a chunk's data, borrowed from it.
struct RawRecord<'a> {
    fields: Fields<'a>,
    data: &'a [u8],
    data_offset: u64,
    /// Bytes the record takes, lengths included.
    size: usize,
}

/// Splits the record at the start of `bytes` (which lie at file offset `at`).
fn split_record(bytes: &[u8], at: u64) -> Result<RawRecord<'_>, BagError> {
    let what = "record in chunk";
    let overrun = |need: usize| {
        malformed(
            at,
            what,
            format!(
                "needs {need} bytes but only {} are left in the chunk",
                bytes.len()
            ),
        )
    };
    let (header_len, rest) = bytes.split_first_chunk::<4>().ok_or_else(|| overrun(4))?;
    let header_len = u32::from_le_bytes(*header_len) as usize;
    if header_len > rest.len() {
        return Err(overrun(4 + header_len));
    }
    let (header, rest) = rest.split_at(header_len);
    let (data_len, rest) = rest
        .split_first_chunk::<4>()
        .ok_or_else(|| overrun(8 + header_len))?;
    let data_len = u32::from_le_bytes(*data_len) as usize;
    if data_len > rest.len() {
        return Err(overrun(8 + header_len + data_len));
    }
    Ok(RawRecord {
        fields: parse_fields_at(header, at + 4, "record header in chunk")?,
        data: &rest[..data_len],
        data_offset: at + 8 + header_len as u64,
        size: 8 + header_len + data_len,
    })
}

/// Whether `bytes` start with a plausible chunk record header: a short
/// header that parses exactly, `op` = chunk, a `compression` and a 4-byte `size`. Used to
/// resynchronise after damage.
fn looks_like_chunk(bytes: &[u8]) -> bool {
    let Some((header_len, rest)) = bytes.split_first_chunk::<4>() else {
        return false;
    };
    let header_len = u32::from_le_bytes(*header_len) as usize;
    if !(8..=MAX_CHUNK_HEADER_LEN).contains(&header_len) || rest.len() < header_len + 4 {
        return false;
    }
    let Ok(fields) = parse_fields(&rest[..header_len]) else {
        return false;
    };
    fields.get("op") == Some(&[OP_CHUNK])
        && fields.get("compression").is_some()
        && fields.get("size").is_some_and(|s| s.len() == 4)
}

fn connection_from(
    fields: &Fields<'_>,
    data: &[u8],
    at: u64,
    data_offset: u64,
) -> Result<Connection, BagError> {
    let rec = Rec {
        offset: at,
        what: "connection record",
    };
    let id = fields.u32("conn", rec)?;
    let topic = fields.string("topic", rec)?;
    let what = "connection header";
    let inner = parse_fields_at(data, data_offset, what)?;
    let rec = Rec {
        offset: data_offset,
        what,
    };
    Ok(Connection {
        id,
        topic,
        msg_type: inner.string("type", rec)?,
        md5sum: inner.string("md5sum", rec)?,
        message_definition: inner.string("message_definition", rec)?,
        callerid: inner.get("callerid").map(lossy),
        latching: inner.get("latching") == Some(b"1"),
    })
}

fn chunk_info_from(fields: &Fields<'_>, data: &[u8], at: u64) -> Result<ChunkInfo, BagError> {
    let rec = Rec {
        offset: at,
        what: "chunk info record",
    };
    let ver = fields.u32("ver", rec)?;
    if ver != 1 {
        return Err(malformed(
            at,
            rec.what,
            format!("version {ver}, expected 1"),
        ));
    }
    let count = fields.u32("count", rec)? as usize;
    if data.len() != count.saturating_mul(8) {
        return Err(malformed(
            at,
            rec.what,
            format!(
                "{count} connections need {} bytes, data has {}",
                count * 8,
                data.len()
            ),
        ));
    }
    let message_counts = data
        .chunks_exact(8)
        .map(|p| {
            (
                u32::from_le_bytes([p[0], p[1], p[2], p[3]]),
                u32::from_le_bytes([p[4], p[5], p[6], p[7]]),
            )
        })
        .collect();
    Ok(ChunkInfo {
        chunk_pos: fields.u64("chunk_pos", rec)?,
        start_ns: fields.time("start_time", rec)?,
        end_ns: fields.time("end_time", rec)?,
        message_counts,
    })
}

// ---------------------------------------------------------------------------------------------
// Reader

/// A top-level record's header, read from the file; its data is not read yet.
struct RecordHead {
    pos: u64,
    header: Vec<u8>,
    data_pos: u64,
    data_len: u32,
}

impl RecordHead {
    fn end(&self) -> u64 {
        self.data_pos + u64::from(self.data_len)
    }
}

/// The uncompressed data of the chunk being read.
struct OpenChunk {
    data: Vec<u8>,
    /// File offset of `data[0]` (0 for a compressed chunk: see `compressed`).
    data_pos: u64,
    /// For a compressed chunk, its record's file offset and its compression: errors inside it
    /// name both, and its framing lost means going on at the next top-level record.
    compressed: Option<(u64, String)>,
    cursor: usize,
    /// Set when the file ends inside this chunk: reported after its complete records.
    cut: Option<BagError>,
}

/// Streams the messages of a ROS 1 bag in file order, one chunk in memory at a time.
///
/// Iterating yields `Ok(message)` items and, where the file is damaged, `Err` items after
/// which the walk goes on (see the module docs); it ends after an I/O error.
pub struct BagReader<R> {
    src: R,
    /// Where `src` is positioned (`u64::MAX` after a failed seek), to skip needless seeks.
    src_pos: u64,
    len: u64,
    index_pos: u64,
    indexed: bool,
    connections: BTreeMap<u32, Connection>,
    chunk_infos: Vec<ChunkInfo>,
    /// Next top-level record.
    pos: u64,
    chunk: Option<OpenChunk>,
    /// Damage found at this offset: scan forward from it for a chunk before going on.
    resync_from: Option<u64>,
    /// An error from opening, yielded first.
    pending: Option<BagError>,
    /// An error yielded at the end of the walk (a missing or incomplete index).
    tail_error: Option<BagError>,
    skipped: u64,
    done: bool,
}

impl BagReader<BufReader<File>> {
    /// Opens a bag file.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, BagError> {
        let file = File::open(path).map_err(|e| io_err(0, e))?;
        Self::new(BufReader::new(file))
    }
}

impl<R: Read + Seek> BagReader<R> {
    /// Starts reading a bag from `src`. Fails only if the file is not a format 2.0 bag (or on
    /// I/O errors); a damaged bag header becomes the first error item and the reader falls back
    /// to scanning for chunks. Reads the index, when the bag has one, for its connections.
    pub fn new(mut src: R) -> Result<Self, BagError> {
        let len = src.seek(SeekFrom::End(0)).map_err(|e| io_err(0, e))?;
        let mut r = Self {
            src,
            src_pos: len,
            len,
            index_pos: 0,
            indexed: false,
            connections: BTreeMap::new(),
            chunk_infos: Vec::new(),
            pos: MAGIC.len() as u64,
            chunk: None,
            resync_from: None,
            pending: None,
            tail_error: None,
            skipped: 0,
            done: false,
        };
        let head = r.read_at(0, len.min(MAGIC.len() as u64) as usize)?;
        if head != MAGIC {
            return Err(BagError::NotABag {
                found: lossy(&head),
            });
        }
        if let Err(e) = r.read_bag_header() {
            if matches!(e, BagError::Io { .. }) {
                return Err(e);
            }
            r.pending = Some(e);
            r.resync_from = Some(MAGIC.len() as u64);
        }
        Ok(r)
    }

    /// Connections known so far (all of them once the index is read or the walk is done),
    /// by id.
    pub fn connections(&self) -> impl Iterator<Item = &Connection> {
        self.connections.values()
    }

    /// The connection with this id, if known.
    pub fn connection(&self, id: u32) -> Option<&Connection> {
        self.connections.get(&id)
    }

    /// Chunk info records from the index (empty for an unindexed bag).
    pub fn chunk_infos(&self) -> &[ChunkInfo] {
        &self.chunk_infos
    }

    /// Whether the bag was finished: its header points at an index that was read completely.
    pub fn is_indexed(&self) -> bool {
        self.indexed
    }

    /// File offset of the index as the bag header gives it (0 for a bag never finished).
    pub fn index_pos(&self) -> u64 {
        self.index_pos
    }

    /// How far reading has got: the next top-level record's offset, and the file's length.
    pub fn progress(&self) -> (u64, u64) {
        (self.pos.min(self.len), self.len)
    }

    /// Bytes passed over without being decoded: damaged regions skipped while resynchronising,
    /// and chunks that could not be decompressed at all.
    pub fn skipped_bytes(&self) -> u64 {
        self.skipped
    }

    /// Reads the rest of the bag and counts messages per topic with their time span, keeping
    /// every error.
    pub fn summary(&mut self) -> BagSummary {
        let mut s = BagSummary::default();
        while let Some(item) = self.next() {
            match item {
                Ok(m) => {
                    s.messages += 1;
                    let msg_type = self
                        .connections
                        .get(&m.conn)
                        .map(|c| c.msg_type.clone())
                        .unwrap_or_default();
                    let t = s.topics.entry(m.topic).or_insert(TopicSummary {
                        msg_type,
                        count: 0,
                        first_ns: m.time_ns,
                        last_ns: m.time_ns,
                    });
                    t.count += 1;
                    t.first_ns = t.first_ns.min(m.time_ns);
                    t.last_ns = t.last_ns.max(m.time_ns);
                }
                Err(e) => s.errors.push(e),
            }
        }
        s.skipped_bytes = self.skipped;
        s
    }

    fn read_at(&mut self, offset: u64, n: usize) -> Result<Vec<u8>, BagError> {
        if self.src_pos != offset {
            self.src_pos = u64::MAX;
            self.src
                .seek(SeekFrom::Start(offset))
                .map_err(|e| io_err(offset, e))?;
        }
        let mut buf = vec![0; n];
        if let Err(e) = self.src.read_exact(&mut buf) {
            self.src_pos = u64::MAX;
            return Err(io_err(offset, e));
        }
        self.src_pos = offset + n as u64;
        Ok(buf)
    }

    /// Reads the header of the record at `pos`, checking each length against the file.
    fn read_record_head(&mut self, pos: u64, what: &'static str) -> Result<RecordHead, BagError> {
        let left = self.len.saturating_sub(pos);
        if left < 4 {
            return Err(BagError::Truncated {
                offset: pos,
                what: format!("{what} header length"),
                need: 4,
                left,
            });
        }
        let b = self.read_at(pos, 4)?;
        let header_len = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        if header_len > MAX_HEADER_LEN {
            return Err(malformed(
                pos,
                what,
                format!("header length {header_len} is implausible (at most {MAX_HEADER_LEN})"),
            ));
        }
        let need = 8 + u64::from(header_len);
        if need > left {
            return Err(BagError::Truncated {
                offset: pos,
                what: format!("{what} header"),
                need,
                left,
            });
        }
        let mut header = self.read_at(pos + 4, header_len as usize + 4)?;
        let tail = header.split_off(header_len as usize);
        Ok(RecordHead {
            pos,
            header,
            data_pos: pos + need,
            data_len: u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]),
        })
    }

    /// Reads a record's data, which must lie within the file.
    fn read_data(&mut self, head: &RecordHead, what: &'static str) -> Result<Vec<u8>, BagError> {
        self.check_data_fits(head, what)?;
        self.read_at(head.data_pos, head.data_len as usize)
    }

    fn check_data_fits(&self, head: &RecordHead, what: &'static str) -> Result<(), BagError> {
        if head.end() > self.len {
            return Err(BagError::Truncated {
                offset: head.pos,
                what: format!("{what} data"),
                need: u64::from(head.data_len),
                left: self.len - head.data_pos,
            });
        }
        Ok(())
    }

    fn read_bag_header(&mut self) -> Result<(), BagError> {
        let at = MAGIC.len() as u64;
        let what = "bag header record";
        let rec = Rec { offset: at, what };
        let head = self.read_record_head(at, what)?;
        let fields = parse_fields_at(&head.header, at + 4, what)?;
        let op = fields.op(rec)?;
        if op != OP_BAG_HEADER {
            return Err(malformed(
                at,
                what,
                format!("op is {op:#04x}, expected 0x03"),
            ));
        }
        let index_pos = fields.u64("index_pos", rec)?;
        let conn_count = fields.u32("conn_count", rec)?;
        let chunk_count = fields.u32("chunk_count", rec)?;
        self.check_data_fits(&head, what)?;
        self.pos = head.end();
        self.index_pos = index_pos;
        if index_pos == 0 {
            // Never finished: nothing more to learn up front.
        } else if index_pos >= self.len {
            self.tail_error = Some(BagError::IndexMissing {
                index_pos,
                len: self.len,
            });
        } else if index_pos >= self.pos {
            // A damaged index is reported by the walk when it gets there; here it only means
            // fewer connections are known up front. Counts short of the header's mean the file
            // was cut at a record boundary inside the index, which the walk cannot notice.
            if self.load_index(index_pos).is_ok() {
                let (conns, chunks) =
                    (self.connections.len() as u64, self.chunk_infos.len() as u64);
                if conns == u64::from(conn_count) && chunks == u64::from(chunk_count) {
                    self.indexed = true;
                } else {
                    self.tail_error = Some(malformed(
                        index_pos,
                        "index",
                        format!(
                            "the bag header promises {conn_count} connections and \
                             {chunk_count} chunks, the index holds {conns} and {chunks}"
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Reads the connection and chunk info records after the last chunk.
    fn load_index(&mut self, mut pos: u64) -> Result<(), BagError> {
        while pos < self.len {
            let head = self.read_record_head(pos, "index record")?;
            let fields = parse_fields_at(&head.header, pos + 4, "index record header")?;
            let op = fields.op(Rec {
                offset: pos,
                what: "index record",
            })?;
            let data = self.read_data(&head, "index record")?;
            match op {
                OP_CONNECTION => {
                    let c = connection_from(&fields, &data, pos, head.data_pos)?;
                    self.connections.entry(c.id).or_insert(c);
                }
                OP_CHUNK_INFO => self.chunk_infos.push(chunk_info_from(&fields, &data, pos)?),
                other => {
                    return Err(malformed(
                        pos,
                        "index record",
                        format!("op {other:#04x} does not belong in the index"),
                    ));
                }
            }
            pos = head.end();
        }
        Ok(())
    }

    /// Reads the top-level record at `self.pos`. Advances `self.pos` only once the record's
    /// framing is known good, so the caller can tell "resynchronise" (position unchanged) from
    /// "this record was unusable but the next one is where it should be".
    fn step_top(&mut self) -> Result<Option<BagMessage>, BagError> {
        let head = self.read_record_head(self.pos, "record")?;
        let fields = parse_fields_at(&head.header, head.pos + 4, "record header")?;
        let op = fields.op(Rec {
            offset: head.pos,
            what: "record",
        })?;
        match op {
            OP_CHUNK => self.open_chunk(&head, &fields).map(|()| None),
            OP_MSG_DATA => {
                // Outside a chunk only in a bag whose recorder was killed mid-chunk: rosbag
                // streams an open chunk's records straight to the file.
                let data = self.read_data(&head, "message data record")?;
                self.pos = head.end();
                self.message(&fields, data, head.pos).map(Some)
            }
            OP_CONNECTION => {
                let data = self.read_data(&head, "connection record")?;
                self.pos = head.end();
                let c = connection_from(&fields, &data, head.pos, head.data_pos)?;
                self.connections.entry(c.id).or_insert(c);
                Ok(None)
            }
            OP_INDEX_DATA | OP_CHUNK_INFO => {
                // Only needed for random access; the walk has the messages already.
                self.check_data_fits(&head, "index record")?;
                self.pos = head.end();
                Ok(None)
            }
            OP_BAG_HEADER => Err(malformed(head.pos, "record", "a second bag header")),
            other => Err(malformed(
                head.pos,
                "record",
                format!("unknown op {other:#04x}"),
            )),
        }
    }

    fn open_chunk(&mut self, head: &RecordHead, fields: &Fields<'_>) -> Result<(), BagError> {
        let rec = Rec {
            offset: head.pos,
            what: "chunk record",
        };
        let compression = fields.require("compression", rec)?;
        let size = fields.u32("size", rec)?;
        let available = self.len - head.data_pos;
        match compression {
            b"none" => {}
            b"bz2" | b"lz4" => return self.open_compressed_chunk(head, lossy(compression), size),
            _ => {
                self.check_data_fits(head, "chunk")?;
                self.pos = head.end();
                self.skipped += u64::from(head.data_len);
                return Err(BagError::UnknownCompression {
                    offset: head.pos,
                    compression: lossy(compression),
                });
            }
        }
        // Uncompressed, the two lengths agree; if they do not, one of them is damaged, and
        // trusting either could mean reading most of the file as one chunk.
        if size != head.data_len {
            return Err(malformed(
                head.pos,
                rec.what,
                format!(
                    "uncompressed chunk claims size {size} but has {} data bytes",
                    head.data_len
                ),
            ));
        }
        let take = u64::from(head.data_len).min(available);
        let data = self.read_at(head.data_pos, take as usize)?;
        let cut = (take < u64::from(head.data_len)).then(|| BagError::Truncated {
            offset: head.pos,
            what: "chunk data".into(),
            need: u64::from(head.data_len),
            left: available,
        });
        self.pos = head.data_pos + take;
        self.chunk = Some(OpenChunk {
            data,
            data_pos: head.data_pos,
            compressed: None,
            cursor: 0,
            cut,
        });
        Ok(())
    }

    /// Decompresses a bz2 or lz4 chunk. A chunk cut short by the end of the file gives the
    /// records that decompressed (bz2 blocks and lz4 frames decode whole blocks, so those bytes
    /// are as written), then the cut is reported. A chunk that fails verification (bz2's block
    /// CRC, lz4's frame checksums, the size its header declares) is reported and none of it is
    /// used: a decoder may hand out wrong bytes before it notices the damage.
    fn open_compressed_chunk(
        &mut self,
        head: &RecordHead,
        compression: String,
        size: u32,
    ) -> Result<(), BagError> {
        let available = self.len - head.data_pos;
        let take = u64::from(head.data_len).min(available);
        let raw = self.read_at(head.data_pos, take as usize)?;
        self.pos = head.data_pos + take;
        let (data, failure) = decompress_chunk(&compression, &raw, size);
        let cut = if take < u64::from(head.data_len) {
            Some(BagError::Truncated {
                offset: head.pos,
                what: format!("{compression} chunk data"),
                need: u64::from(head.data_len),
                left: available,
            })
        } else if let Some(detail) = failure {
            self.skipped += take;
            return Err(BagError::Decompress {
                offset: head.pos,
                compression,
                detail: format!("{detail}; none of its messages used"),
            });
        } else {
            None
        };
        if data.is_empty() {
            self.skipped += take;
            return match cut {
                Some(e) => Err(e),
                None => Ok(()),
            };
        }
        self.chunk = Some(OpenChunk {
            data,
            data_pos: 0,
            compressed: Some((head.pos, compression)),
            cursor: 0,
            cut,
        });
        Ok(())
    }

    fn message(&self, fields: &Fields<'_>, data: Vec<u8>, at: u64) -> Result<BagMessage, BagError> {
        let rec = Rec {
            offset: at,
            what: "message data record",
        };
        let conn = fields.u32("conn", rec)?;
        let time_ns = fields.time("time", rec)?;
        let topic = match self.connections.get(&conn) {
            Some(c) => c.topic.clone(),
            None => return Err(BagError::UnknownConnection { offset: at, conn }),
        };
        Ok(BagMessage {
            conn,
            topic,
            time_ns,
            data,
        })
    }

    /// The next item from the open chunk, or `None` once it is used up (and closed).
    fn step_chunk(&mut self) -> Option<Result<BagMessage, BagError>> {
        let mut chunk = self.chunk.take()?;
        loop {
            let rest = &chunk.data[chunk.cursor..];
            if rest.is_empty() {
                return chunk.cut.take().map(|e| Err(self.report_cut(e)));
            }
            let at = chunk.data_pos + chunk.cursor as u64;
            let rec = match split_record(rest, at) {
                Ok(rec) => rec,
                Err(e) => {
                    // The chunk's framing is lost from here on (or the file ends): scan for the
                    // next chunk from here (in a compressed chunk, the next record after it is
                    // where its header says). If the file ends inside this chunk, say that.
                    if chunk.compressed.is_none() {
                        self.resync_from = Some(at);
                    }
                    return Some(Err(match chunk.cut.take() {
                        Some(cut) => self.report_cut(cut),
                        None => in_chunk(&chunk, e),
                    }));
                }
            };
            chunk.cursor += rec.size;
            let result = self.inner_record(&rec, at).map_err(|e| in_chunk(&chunk, e));
            match result {
                Ok(None) => continue,
                Ok(Some(m)) => {
                    self.chunk = Some(chunk);
                    return Some(Ok(m));
                }
                // The record is unusable but the next one is where it should be.
                Err(e) => {
                    self.chunk = Some(chunk);
                    return Some(Err(e));
                }
            }
        }
    }

    /// A truncation is reported once: it replaces the end-of-walk "index missing" error.
    fn report_cut(&mut self, e: BagError) -> BagError {
        self.tail_error = None;
        e
    }

    fn inner_record(
        &mut self,
        rec: &RawRecord<'_>,
        at: u64,
    ) -> Result<Option<BagMessage>, BagError> {
        match rec.fields.op(Rec {
            offset: at,
            what: "record in chunk",
        })? {
            OP_MSG_DATA => self.message(&rec.fields, rec.data.to_vec(), at).map(Some),
            OP_CONNECTION => {
                let c = connection_from(&rec.fields, rec.data, at, rec.data_offset)?;
                self.connections.entry(c.id).or_insert(c);
                Ok(None)
            }
            other => Err(malformed(
                at,
                "record in chunk",
                format!("op {other:#04x} does not belong inside a chunk"),
            )),
        }
    }

    /// Scans forward from the damage at `from` for the next plausible chunk record and continues
    /// there (or at the end of the file), counting the bytes passed over.
    fn resync(&mut self, from: u64) -> Result<(), BagError> {
        let mut base = from + 1;
        while base < self.len {
            let left = self.len - base;
            let want = left.min((SCAN_WINDOW + MAX_CHUNK_HEADER_LEN + 8) as u64) as usize;
            let buf = self.read_at(base, want)?;
            // Test each start in this window; the overlap lets a header straddle windows.
            let starts = if want as u64 == left {
                want
            } else {
                SCAN_WINDOW
            };
            if let Some(i) = (0..starts).find(|&i| looks_like_chunk(&buf[i..])) {
                let found = base + i as u64;
                self.skipped += found - from;
                self.pos = found;
                return Ok(());
            }
            base += starts as u64;
        }
        self.skipped += self.len.saturating_sub(from);
        self.pos = self.len;
        Ok(())
    }
}

/// An error inside a compressed chunk, placed at the chunk's file offset (its `offset` is the
/// record's offset in the uncompressed data).
fn in_chunk(chunk: &OpenChunk, e: BagError) -> BagError {
    let Some((offset, compression)) = &chunk.compressed else {
        return e;
    };
    let inner = match &e {
        BagError::Truncated { offset, .. }
        | BagError::Malformed { offset, .. }
        | BagError::UnknownConnection { offset, .. } => *offset,
        _ => return e,
    };
    let text = e.to_string();
    let detail = text
        .strip_prefix(&format!("byte {inner}: "))
        .unwrap_or(&text)
        .to_string();
    BagError::InCompressedChunk {
        offset: *offset,
        compression: compression.clone(),
        inner,
        detail,
    }
}

/// Decompresses a chunk's data (`bz2`, or `lz4` in the LZ4 frame format as roslz4 writes it)
/// and checks it against the `size` the chunk header gives. Returns what decompressed, even
/// when the data is damaged or cut short, with what went wrong.
fn decompress_chunk(compression: &str, raw: &[u8], size: u32) -> (Vec<u8>, Option<String>) {
    if u64::from(size) > crate::log::MAX_DECOMPRESSED_BYTES {
        return (
            Vec::new(),
            Some(format!(
                "the chunk claims {size} bytes uncompressed, more than the {} MiB limit on a decompressed chunk",
                crate::log::MAX_DECOMPRESSED_BYTES >> 20
            )),
        );
    }
    let decoder: Box<dyn Read + '_> = match compression {
        "bz2" => Box::new(bzip2::read::BzDecoder::new(raw)),
        _ => match lz4::Decoder::new(raw) {
            Ok(d) => Box::new(d),
            Err(e) => return (Vec::new(), Some(format!("not an LZ4 frame: {e}"))),
        },
    };
    // At most one byte past the promised size: enough to tell that the data is longer, without
    // letting a damaged chunk fill memory. The size also bounds the first allocation.
    let limit = u64::from(size) + 1;
    let mut out = Vec::with_capacity((size as usize).min(64 << 20));
    let mut reader = decoder.take(limit);
    let mut buf = [0u8; 64 * 1024];
    let failure = loop {
        match reader.read(&mut buf) {
            Ok(0) => break None,
            Ok(n) => out.extend_from_slice(&buf[..n]),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => break Some(e.to_string()),
        }
    };
    let got = out.len() as u64;
    let failure = match failure {
        Some(e) => Some(format!("{e} (after {got} of {size} bytes)")),
        None if got > u64::from(size) => {
            out.truncate(size as usize);
            Some(format!(
                "it holds more than the {size} bytes its header gives"
            ))
        }
        None if got < u64::from(size) => Some(format!(
            "it ends after {got} of the {size} bytes its header gives"
        )),
        None => None,
    };
    (out, failure)
}

impl<R: Read + Seek> Iterator for BagReader<R> {
    type Item = Result<BagMessage, BagError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        if let Some(e) = self.pending.take() {
            return Some(Err(e));
        }
        loop {
            if self.chunk.is_some() {
                match self.step_chunk() {
                    Some(item) => return Some(item),
                    None => continue,
                }
            }
            if let Some(from) = self.resync_from.take() {
                if let Err(e) = self.resync(from) {
                    self.done = true;
                    return Some(Err(e));
                }
                continue;
            }
            if self.pos >= self.len {
                self.done = true;
                return self.tail_error.take().map(Err);
            }
            let start = self.pos;
            match self.step_top() {
                Ok(Some(m)) => return Some(Ok(m)),
                Ok(None) => {}
                Err(e) => {
                    if matches!(e, BagError::Io { .. }) {
                        self.done = true;
                    } else if self.pos == start {
                        self.resync_from = Some(start);
                    }
                    if matches!(e, BagError::Truncated { .. }) {
                        return Some(Err(self.report_cut(e)));
                    }
                    return Some(Err(e));
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Writer

/// Appends one header field `name=value`.
fn put_field(buf: &mut Vec<u8>, name: &str, value: &[u8]) {
    // Field names and values here are short, well under u32::MAX (the definition text is the
    // longest, a few kB).
    buf.extend_from_slice(&((name.len() + 1 + value.len()) as u32).to_le_bytes());
    buf.extend_from_slice(name.as_bytes());
    buf.push(b'=');
    buf.extend_from_slice(value);
}

fn header_bytes(fields: &[(&str, &[u8])]) -> Vec<u8> {
    let mut h = Vec::new();
    for (name, value) in fields {
        put_field(&mut h, name, value);
    }
    h
}

/// Appends a whole record. `data` must be under 4 GiB (callers check).
fn put_record(buf: &mut Vec<u8>, fields: &[(&str, &[u8])], data: &[u8]) {
    let h = header_bytes(fields);
    buf.extend_from_slice(&(h.len() as u32).to_le_bytes());
    buf.extend_from_slice(&h);
    buf.extend_from_slice(&(data.len() as u32).to_le_bytes());
    buf.extend_from_slice(data);
}

/// The bag header record, padded with spaces so `header_len + data_len` is 4096 whatever the
/// values: `finish` rewrites it in place.
fn bag_header_record(index_pos: u64, conn_count: u32, chunk_count: u32) -> Vec<u8> {
    // Fields in rosbag's (alphabetical) order.
    let h = header_bytes(&[
        ("chunk_count", &chunk_count.to_le_bytes()),
        ("conn_count", &conn_count.to_le_bytes()),
        ("index_pos", &index_pos.to_le_bytes()),
        ("op", &[OP_BAG_HEADER]),
    ]);
    let pad = BAG_HEADER_SIZE - h.len();
    let mut rec = Vec::with_capacity(8 + BAG_HEADER_SIZE);
    rec.extend_from_slice(&(h.len() as u32).to_le_bytes());
    rec.extend_from_slice(&h);
    rec.extend_from_slice(&(pad as u32).to_le_bytes());
    rec.resize(8 + BAG_HEADER_SIZE, b' ');
    rec
}

struct WriterConn {
    topic: String,
    /// The connection header fields: a connection record's data.
    header: Vec<u8>,
    /// Next `header.seq` for [`BagWriter::write_message`].
    seq: u32,
}

/// Writes a ROS 1 bag (format 2.0, uncompressed chunks).
///
/// Messages are buffered into chunks of about [`DEFAULT_CHUNK_THRESHOLD`] bytes; each full
/// chunk is written and flushed with its index data records, so a killed process leaves every
/// completed chunk readable by [`BagReader`]. Each chunk carries the connection records of the
/// connections it uses, so every chunk can be decoded on its own. [`BagWriter::finish`] writes
/// the index and fills in the bag header; a dropped writer leaves an unindexed bag
/// (`rosbag reindex` or [`BagReader`] read it) without the messages of its last open chunk.
pub struct BagWriter<W: Write + Seek> {
    out: W,
    /// Bytes written so far (the file offset of the next write).
    pos: u64,
    conns: Vec<WriterConn>,
    by_topic_type: HashMap<(String, String), u32>,
    threshold: usize,
    chunk: Vec<u8>,
    /// Index entries `(time_ns, offset in chunk data)` per connection in the open chunk; its
    /// keys are also the connections whose record the open chunk already holds.
    chunk_index: BTreeMap<u32, Vec<(u64, u32)>>,
    chunk_start_ns: u64,
    chunk_end_ns: u64,
    chunk_infos: Vec<ChunkInfo>,
}

impl BagWriter<BufWriter<File>> {
    /// Creates (or truncates) a bag file.
    pub fn create(path: impl AsRef<Path>) -> Result<Self, BagError> {
        let file = File::create(path).map_err(|e| io_err(0, e))?;
        Self::new(BufWriter::new(file))
    }
}

impl<W: Write + Seek> BagWriter<W> {
    /// Starts a bag at the start of `out` (which should be empty): writes the magic and a bag
    /// header to be filled in by [`BagWriter::finish`].
    pub fn new(out: W) -> Result<Self, BagError> {
        let mut w = Self {
            out,
            pos: 0,
            conns: Vec::new(),
            by_topic_type: HashMap::new(),
            threshold: DEFAULT_CHUNK_THRESHOLD,
            chunk: Vec::new(),
            chunk_index: BTreeMap::new(),
            chunk_start_ns: u64::MAX,
            chunk_end_ns: 0,
            chunk_infos: Vec::new(),
        };
        w.emit(MAGIC)?;
        w.emit(&bag_header_record(0, 0, 0))?;
        Ok(w)
    }

    /// Sets the uncompressed size at which a chunk is closed (default
    /// [`DEFAULT_CHUNK_THRESHOLD`]); smaller chunks lose less to a crash, larger ones index
    /// less.
    pub fn with_chunk_threshold(mut self, bytes: usize) -> Self {
        self.threshold = bytes.max(1);
        self
    }

    /// The underlying writer (holding every chunk written so far).
    pub fn get_ref(&self) -> &W {
        &self.out
    }

    /// Declares a connection and returns its id for [`BagWriter::write`]. `ros1_type`, `md5` and
    /// `definition` are what [`RosMessage::ROS1_TYPE`], [`RosMessage::ROS1_MD5`] and
    /// [`RosMessage::ros1_definition`] give.
    pub fn add_connection(
        &mut self,
        topic: &str,
        ros1_type: &str,
        md5: &str,
        definition: &str,
    ) -> u32 {
        let id = self.conns.len() as u32;
        // Fields in rosbag's (alphabetical) order.
        let header = header_bytes(&[
            ("md5sum", md5.as_bytes()),
            ("message_definition", definition.as_bytes()),
            ("topic", topic.as_bytes()),
            ("type", ros1_type.as_bytes()),
        ]);
        self.conns.push(WriterConn {
            topic: topic.into(),
            header,
            seq: 0,
        });
        self.by_topic_type
            .entry((topic.into(), ros1_type.into()))
            .or_insert(id);
        id
    }

    /// Writes one message: `data` is its ROS 1 serialisation, `time_ns` the record time in
    /// nanoseconds since the Unix epoch.
    pub fn write(&mut self, conn: u32, time_ns: u64, data: &[u8]) -> Result<(), BagError> {
        let c = self
            .conns
            .get(conn as usize)
            .ok_or(BagError::NoSuchConnection { conn })?;
        let time = time_to_bytes(time_ns)?;
        // A chunk's offsets and size are u32: start a new chunk rather than overflow one.
        const RECORD_OVERHEAD: usize = 64;
        let record_len = data.len().saturating_add(RECORD_OVERHEAD + c.header.len());
        if record_len > u32::MAX as usize {
            return Err(BagError::TooLarge {
                what: "message",
                len: data.len(),
            });
        }
        if self.chunk.len() + record_len > u32::MAX as usize {
            self.flush_chunk()?;
        }
        if !self.chunk_index.contains_key(&conn) {
            let c = &self.conns[conn as usize];
            put_record(
                &mut self.chunk,
                &[
                    ("conn", &conn.to_le_bytes()),
                    ("op", &[OP_CONNECTION]),
                    ("topic", c.topic.as_bytes()),
                ],
                &c.header,
            );
        }
        let offset = self.chunk.len() as u32;
        put_record(
            &mut self.chunk,
            &[
                ("conn", &conn.to_le_bytes()),
                ("op", &[OP_MSG_DATA]),
                ("time", &time),
            ],
            data,
        );
        self.chunk_index
            .entry(conn)
            .or_default()
            .push((time_ns, offset));
        self.chunk_start_ns = self.chunk_start_ns.min(time_ns);
        self.chunk_end_ns = self.chunk_end_ns.max(time_ns);
        if self.chunk.len() >= self.threshold {
            self.flush_chunk()?;
        }
        Ok(())
    }

    /// Encodes `msg` and writes it on `topic`, declaring the connection on first use of this
    /// topic and type. Each connection's messages get `header.seq` 0, 1, 2, ...
    pub fn write_message<M: RosMessage>(
        &mut self,
        topic: &str,
        time_ns: u64,
        msg: &M,
    ) -> Result<(), BagError> {
        let key = (topic.to_string(), M::ROS1_TYPE.to_string());
        let conn = match self.by_topic_type.get(&key) {
            Some(&id) => id,
            None => self.add_connection(topic, M::ROS1_TYPE, M::ROS1_MD5, M::ros1_definition()),
        };
        let c = &mut self.conns[conn as usize];
        let seq = c.seq;
        c.seq = seq.wrapping_add(1);
        self.write(conn, time_ns, &msg.to_ros1(seq))
    }

    /// Writes the open chunk (if it holds anything) and its index data records now, and
    /// flushes, so a crash after this loses nothing written before it.
    pub fn flush_chunk(&mut self) -> Result<(), BagError> {
        if self.chunk_index.is_empty() {
            return Ok(());
        }
        let chunk = std::mem::take(&mut self.chunk);
        let size = u32::try_from(chunk.len()).map_err(|_| BagError::TooLarge {
            what: "chunk",
            len: chunk.len(),
        })?;
        let chunk_pos = self.pos;
        let header = header_bytes(&[
            ("compression", b"none"),
            ("op", &[OP_CHUNK]),
            ("size", &size.to_le_bytes()),
        ]);
        let mut head = Vec::with_capacity(header.len() + 8);
        head.extend_from_slice(&(header.len() as u32).to_le_bytes());
        head.extend_from_slice(&header);
        head.extend_from_slice(&size.to_le_bytes());
        self.emit(&head)?;
        self.emit(&chunk)?;
        // Reuse the buffer's allocation for the next chunk.
        self.chunk = chunk;
        self.chunk.clear();

        let mut index = Vec::new();
        let mut message_counts = Vec::new();
        for (&conn, entries) in &self.chunk_index {
            let mut data = Vec::with_capacity(entries.len() * 12);
            for &(time_ns, offset) in entries {
                data.extend_from_slice(&time_to_bytes(time_ns)?);
                data.extend_from_slice(&offset.to_le_bytes());
            }
            let count = entries.len() as u32;
            put_record(
                &mut index,
                &[
                    ("conn", &conn.to_le_bytes()),
                    ("count", &count.to_le_bytes()),
                    ("op", &[OP_INDEX_DATA]),
                    ("ver", &1u32.to_le_bytes()),
                ],
                &data,
            );
            message_counts.push((conn, count));
        }
        self.emit(&index)?;
        self.chunk_infos.push(ChunkInfo {
            chunk_pos,
            start_ns: self.chunk_start_ns,
            end_ns: self.chunk_end_ns,
            message_counts,
        });
        self.chunk_index.clear();
        self.chunk_start_ns = u64::MAX;
        self.chunk_end_ns = 0;
        self.out.flush().map_err(|e| io_err(self.pos, e))
    }

    /// Writes the last chunk, the connection and chunk info records, and the final bag header;
    /// returns the underlying writer.
    pub fn finish(mut self) -> Result<W, BagError> {
        self.flush_chunk()?;
        let index_pos = self.pos;
        let mut index = Vec::new();
        for (id, c) in self.conns.iter().enumerate() {
            put_record(
                &mut index,
                &[
                    ("conn", &(id as u32).to_le_bytes()),
                    ("op", &[OP_CONNECTION]),
                    ("topic", c.topic.as_bytes()),
                ],
                &c.header,
            );
        }
        for info in &self.chunk_infos {
            let mut data = Vec::with_capacity(info.message_counts.len() * 8);
            for &(conn, count) in &info.message_counts {
                data.extend_from_slice(&conn.to_le_bytes());
                data.extend_from_slice(&count.to_le_bytes());
            }
            put_record(
                &mut index,
                &[
                    ("chunk_pos", &info.chunk_pos.to_le_bytes()),
                    ("count", &(info.message_counts.len() as u32).to_le_bytes()),
                    ("end_time", &time_to_bytes(info.end_ns)?),
                    ("op", &[OP_CHUNK_INFO]),
                    ("start_time", &time_to_bytes(info.start_ns)?),
                    ("ver", &1u32.to_le_bytes()),
                ],
                &data,
            );
        }
        self.emit(&index)?;
        let header = bag_header_record(
            index_pos,
            self.conns.len() as u32,
            self.chunk_infos.len() as u32,
        );
        let at = MAGIC.len() as u64;
        self.out
            .seek(SeekFrom::Start(at))
            .and_then(|_| self.out.write_all(&header))
            .and_then(|()| self.out.seek(SeekFrom::Start(self.pos)))
            .and_then(|_| self.out.flush())
            .map_err(|e| io_err(at, e))?;
        Ok(self.out)
    }

    fn emit(&mut self, bytes: &[u8]) -> Result<(), BagError> {
        self.out.write_all(bytes).map_err(|e| io_err(self.pos, e))?;
        self.pos += bytes.len() as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::log::msgs::{
        Header, LaserScanMsg, OdometryMsg, TfMessage, Time, TransformMsg, TransformStampedMsg,
    };
    use std::io::Cursor;

    const T0: u64 = 1_700_000_000_000_000_000;

    fn header(t: u64, frame: &str) -> Header {
        Header {
            stamp: Time::from_nanos(t),
            frame_id: frame.into(),
        }
    }

    fn scan(i: u64) -> LaserScanMsg {
        LaserScanMsg {
            header: header(T0 + i * 100_000_000, "laser"),
            angle_min: -3.1,
            angle_max: 3.1,
            angle_increment: 0.1,
            range_min: 0.1,
            range_max: 12.0,
            ranges: (0..60).map(|k| (k + i) as f32 * 0.01).collect(),
            intensities: vec![1.0; 60],
            ..Default::default()
        }
    }

    fn tf(i: u64) -> TfMessage {
        TfMessage {
            transforms: vec![TransformStampedMsg {
                header: header(T0 + i * 100_000_000, "odom"),
                child_frame_id: "base_link".into(),
                transform: TransformMsg {
                    translation: [i as f64 * 0.1, 0.0, 0.0],
                    ..Default::default()
                },
            }],
        }
    }

    fn odom(i: u64) -> OdometryMsg {
        let mut m = OdometryMsg {
            header: header(T0 + i * 100_000_000, "odom"),
            child_frame_id: "base_link".into(),
            ..Default::default()
        };
        m.pose.pose.position[0] = i as f64 * 0.1;
        m.pose.covariance[0] = 0.01;
        m.twist.twist.linear[0] = 1.0;
        m
    }

    /// What a test expects to read back.
    #[derive(Debug, Clone, PartialEq)]
    enum Written {
        Scan(LaserScanMsg),
        Tf(TfMessage),
        Odom(Box<OdometryMsg>),
    }

    /// `(topic, time_ns, message)` in write order.
    type WrittenLog = Vec<(String, u64, Written)>;

    /// Writes `n` rounds of scan + tf + odom into an in-memory bag with small chunks; returns the
    /// writer (unfinished) and what was written, in order, with topic and time.
    fn write_bag(n: u64, threshold: usize) -> (BagWriter<Cursor<Vec<u8>>>, WrittenLog) {
        let mut w = BagWriter::new(Cursor::new(Vec::new()))
            .unwrap()
            .with_chunk_threshold(threshold);
        let mut written = Vec::new();
        for i in 0..n {
            let t = T0 + i * 100_000_000;
            w.write_message("/scan", t, &scan(i)).unwrap();
            written.push(("/scan".into(), t, Written::Scan(scan(i))));
            w.write_message("/tf", t + 1, &tf(i)).unwrap();
            written.push(("/tf".into(), t + 1, Written::Tf(tf(i))));
            if i % 2 == 0 {
                w.write_message("/odom", t + 2, &odom(i)).unwrap();
                written.push(("/odom".into(), t + 2, Written::Odom(Box::new(odom(i)))));
            }
        }
        (w, written)
    }

    fn finished_bag(n: u64, threshold: usize) -> (Vec<u8>, WrittenLog) {
        let (w, written) = write_bag(n, threshold);
        (w.finish().unwrap().into_inner(), written)
    }

    fn decode(m: &BagMessage) -> Written {
        match m.topic.as_str() {
            "/scan" => Written::Scan(m.decode().unwrap()),
            "/tf" => Written::Tf(m.decode().unwrap()),
            "/odom" => Written::Odom(Box::new(m.decode().unwrap())),
            other => panic!("unexpected topic {other}"),
        }
    }

    /// Reads everything: messages and errors.
    fn read_all(bytes: &[u8]) -> Result<(Vec<BagMessage>, Vec<BagError>, u64), BagError> {
        let mut r = BagReader::new(Cursor::new(bytes))?;
        let (mut msgs, mut errs) = (Vec::new(), Vec::new());
        for item in &mut r {
            match item {
                Ok(m) => msgs.push(m),
                Err(e) => errs.push(e),
            }
        }
        Ok((msgs, errs, r.skipped_bytes()))
    }

    /// `(start, end, messages)` of each chunk, from the index and the chunk headers.
    fn chunk_extents(bytes: &[u8]) -> Vec<(usize, usize, usize)> {
        let r = BagReader::new(Cursor::new(bytes)).unwrap();
        assert!(r.is_indexed());
        let u32_at = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().unwrap()) as usize;
        r.chunk_infos()
            .iter()
            .map(|c| {
                let pos = c.chunk_pos as usize;
                let header_len = u32_at(pos);
                let data_len = u32_at(pos + 4 + header_len);
                let count = c.message_counts.iter().map(|&(_, n)| n as usize).sum();
                (pos, pos + 8 + header_len + data_len, count)
            })
            .collect()
    }

    #[test]
    fn writes_and_reads_back_every_message() {
        let (bytes, written) = finished_bag(60, 4096);
        let mut r = BagReader::new(Cursor::new(&bytes[..])).unwrap();
        assert!(r.is_indexed());
        assert!(
            r.chunk_infos().len() > 5,
            "{} chunks",
            r.chunk_infos().len()
        );
        let conns: Vec<_> = r.connections().cloned().collect();
        assert_eq!(conns.len(), 3);
        assert_eq!(conns[0].topic, "/scan");
        assert_eq!(conns[0].msg_type, "sensor_msgs/LaserScan");
        assert_eq!(conns[0].md5sum, LaserScanMsg::ROS1_MD5);
        assert_eq!(conns[0].message_definition, LaserScanMsg::ros1_definition());
        assert_eq!(conns[1].msg_type, TfMessage::ROS1_TYPE);
        assert_eq!(conns[2].msg_type, OdometryMsg::ROS1_TYPE);
        let msgs: Vec<BagMessage> = r.by_ref().map(Result::unwrap).collect();
        assert_eq!(msgs.len(), written.len());
        for (m, (topic, t, w)) in msgs.iter().zip(&written) {
            assert_eq!((&m.topic, m.time_ns), (topic, *t));
            assert_eq!(&decode(m), w);
        }
        assert_eq!(r.skipped_bytes(), 0);
        // seq counts per connection.
        assert_eq!(&msgs[3].data[..4], &1u32.to_le_bytes());

        let s = BagReader::new(Cursor::new(&bytes[..])).unwrap().summary();
        assert!(s.errors.is_empty(), "{:?}", s.errors);
        assert_eq!(s.messages, written.len() as u64);
        assert_eq!(s.topics["/scan"].count, 60);
        assert_eq!(s.topics["/odom"].count, 30);
        assert_eq!(s.topics["/tf"].first_ns, T0 + 1);
        assert_eq!(s.topics["/tf"].last_ns, T0 + 59 * 100_000_000 + 1);
        assert_eq!(s.topics["/odom"].msg_type, "nav_msgs/Odometry");
    }

    #[test]
    fn file_round_trip_with_default_chunks() {
        let path =
            std::env::temp_dir().join(format!("lidarcam-rosbag1-{}.bag", std::process::id()));
        let mut w = BagWriter::create(&path).unwrap();
        for i in 0..50 {
            w.write_message("/scan", T0 + i, &scan(i)).unwrap();
        }
        w.finish().unwrap();
        let s = BagReader::open(&path).unwrap().summary();
        std::fs::remove_file(&path).unwrap();
        assert!(s.errors.is_empty(), "{:?}", s.errors);
        assert_eq!(s.topics["/scan"].count, 50);
    }

    #[test]
    fn first_bytes_follow_the_spec() {
        let (bytes, _) = finished_bag(60, 4096);
        assert_eq!(&bytes[..13], b"#ROSBAG V2.0\n");
        let u32_at = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().unwrap());
        let header_len = u32_at(13) as usize;
        let header = &bytes[17..17 + header_len];
        let fields = parse_fields(header).unwrap();
        assert_eq!(fields.get("op"), Some(&[0x03][..]));
        let data_len = u32_at(17 + header_len) as usize;
        // rosbag pads so that header_len + data_len = 4096, the padding being spaces.
        assert_eq!(header_len + data_len, 4096);
        assert!(
            bytes[21 + header_len..13 + 8 + 4096]
                .iter()
                .all(|&b| b == b' ')
        );
        let index_pos = u64::from_le_bytes(fields.get("index_pos").unwrap().try_into().unwrap());
        let conn_count = u32::from_le_bytes(fields.get("conn_count").unwrap().try_into().unwrap());
        let chunk_count =
            u32::from_le_bytes(fields.get("chunk_count").unwrap().try_into().unwrap());
        assert_eq!(conn_count, 3);
        assert_eq!(chunk_count as usize, chunk_extents(&bytes).len());
        // The first chunk follows the bag header; index_pos points at a connection record.
        let op_of = |pos: usize| {
            let hl = u32_at(pos) as usize;
            parse_fields(&bytes[pos + 4..pos + 4 + hl])
                .unwrap()
                .get("op")
                .unwrap()[0]
        };
        assert_eq!(op_of(13 + 8 + 4096), OP_CHUNK);
        assert_eq!(op_of(index_pos as usize), OP_CONNECTION);
        // After the first chunk: its index data records.
        let (_, end, _) = chunk_extents(&bytes)[0];
        assert_eq!(op_of(end), OP_INDEX_DATA);
    }

    #[test]
    fn unfinished_bag_reads_its_complete_chunks() {
        let (mut w, written) = write_bag(30, 4096);
        w.flush_chunk().unwrap();
        let complete = written.len();
        // These stay in the open chunk, as in a recorder killed before closing it.
        w.write_message("/scan", T0 + 99, &scan(99)).unwrap();
        let bytes = w.get_ref().get_ref().clone();
        let mut r = BagReader::new(Cursor::new(&bytes[..])).unwrap();
        assert!(!r.is_indexed());
        assert_eq!(r.connections().count(), 0);
        let msgs: Vec<BagMessage> = r.by_ref().map(Result::unwrap).collect();
        assert_eq!(msgs.len(), complete);
        for (m, (topic, t, w)) in msgs.iter().zip(&written) {
            assert_eq!((&m.topic, m.time_ns), (topic, *t));
            assert_eq!(&decode(m), w);
        }
        assert_eq!(r.connections().count(), 3);
    }

    #[test]
    fn records_after_a_zero_length_chunk_are_read() {
        // rosbag record streams an open chunk's records to the file and fills in the chunk's
        // lengths when it closes it; killed before that, the chunk header says 0.
        let mut bytes = MAGIC.to_vec();
        bytes.extend_from_slice(&bag_header_record(0, 0, 0));
        put_record(
            &mut bytes,
            &[
                ("compression", b"none"),
                ("op", &[OP_CHUNK]),
                ("size", &0u32.to_le_bytes()),
            ],
            &[],
        );
        let conn_header = header_bytes(&[
            ("md5sum", LaserScanMsg::ROS1_MD5.as_bytes()),
            (
                "message_definition",
                LaserScanMsg::ros1_definition().as_bytes(),
            ),
            ("topic", b"/scan"),
            ("type", LaserScanMsg::ROS1_TYPE.as_bytes()),
        ]);
        put_record(
            &mut bytes,
            &[
                ("conn", &0u32.to_le_bytes()),
                ("op", &[OP_CONNECTION]),
                ("topic", b"/scan"),
            ],
            &conn_header,
        );
        for i in 0..3 {
            put_record(
                &mut bytes,
                &[
                    ("conn", &0u32.to_le_bytes()),
                    ("op", &[OP_MSG_DATA]),
                    ("time", &time_to_bytes(T0 + i).unwrap()),
                ],
                &scan(i).to_ros1(0),
            );
        }
        let (msgs, errs, _) = read_all(&bytes).unwrap();
        assert!(errs.is_empty(), "{errs:?}");
        assert_eq!(msgs.len(), 3);
        assert_eq!(msgs[2].decode::<LaserScanMsg>().unwrap(), scan(2));
    }

    #[test]
    fn truncation_never_panics_and_keeps_complete_chunks() {
        let (bytes, written) = finished_bag(40, 3000);
        let (all, errs, _) = read_all(&bytes).unwrap();
        assert!(errs.is_empty());
        assert_eq!(all.len(), written.len());
        let extents = chunk_extents(&bytes);
        assert!(extents.len() > 5);
        let mut cuts: Vec<usize> = (0..200).chain((200..bytes.len()).step_by(97)).collect();
        for &(start, end, _) in &extents {
            // Around each chunk's start and end, where the interesting boundaries are.
            cuts.extend(start - 3..start + 4);
            cuts.extend(end - 3..(end + 4).min(bytes.len()));
        }
        for cut in cuts {
            let complete: usize = extents
                .iter()
                .filter(|&&(_, end, _)| end <= cut)
                .map(|&(_, _, n)| n)
                .sum();
            match read_all(&bytes[..cut]) {
                Err(e) => {
                    assert!(cut < 13, "cut {cut}: {e}");
                    assert!(matches!(e, BagError::NotABag { .. }));
                }
                Ok((msgs, errs, _)) => {
                    assert!(
                        msgs.len() >= complete,
                        "cut {cut}: {} < {complete}",
                        msgs.len()
                    );
                    assert_eq!(msgs[..], all[..msgs.len()], "cut {cut}");
                    assert!(!errs.is_empty(), "cut {cut}: no error reported");
                }
            }
        }
    }

    #[test]
    fn truncation_error_names_the_chunk() {
        let (bytes, _) = finished_bag(40, 3000);
        let (start, end, _) = chunk_extents(&bytes)[2];
        let (_, errs, _) = read_all(&bytes[..end - 10]).unwrap();
        let msg = errs[0].to_string();
        assert!(
            msg.starts_with(&format!(
                "byte {start}: chunk data runs past the end of the file"
            )),
            "{msg}"
        );
        assert_eq!(errs.len(), 1, "{errs:?}");
        // Cut inside the last record of the index: one error.
        let (_, errs, _) = read_all(&bytes[..bytes.len() - 1]).unwrap();
        assert_eq!(errs.len(), 1, "{errs:?}");
        // Cut between records of the index, after the connections: the walk sees nothing
        // wrong, but the chunk infos the bag header promises are missing.
        let index_pos = BagReader::new(Cursor::new(&bytes[..])).unwrap().index_pos() as usize;
        let mut boundary = index_pos;
        for _ in 0..3 {
            let u32_at = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().unwrap());
            let header_len = u32_at(boundary) as usize;
            boundary += 8 + header_len + u32_at(boundary + 4 + header_len) as usize;
        }
        let (msgs, errs, _) = read_all(&bytes[..boundary]).unwrap();
        assert_eq!(msgs.len(), extents_total(&bytes));
        assert_eq!(errs.len(), 1, "{errs:?}");
        assert!(
            errs[0].to_string().contains("promises 3 connections"),
            "{}",
            errs[0]
        );
    }

    fn extents_total(bytes: &[u8]) -> usize {
        chunk_extents(bytes).iter().map(|e| e.2).sum()
    }

    #[test]
    fn damage_in_the_middle_chunk_keeps_the_others() {
        let (bytes, _) = finished_bag(40, 3000);
        let (all, _, _) = read_all(&bytes).unwrap();
        let extents = chunk_extents(&bytes);
        let mid = extents.len() / 2;
        let (start, end, _) = extents[mid];
        let before: usize = extents[..mid].iter().map(|e| e.2).sum();
        let in_mid = extents[mid].2;
        let others: Vec<&BagMessage> = all[..before]
            .iter()
            .chain(&all[before + in_mid..])
            .collect();
        let mut positions: Vec<usize> = (start..start + 120).collect();
        positions.extend((start + 120..end).step_by(7));
        for pos in positions {
            for flip in [0x01, 0x80, 0xff] {
                let mut b = bytes.clone();
                b[pos] ^= flip;
                let (msgs, _, _) = read_all(&b).unwrap();
                // Every message outside the damaged chunk is there, in order.
                let mut it = msgs.iter();
                for want in &others {
                    assert!(
                        it.any(|m| m == *want),
                        "byte {pos} ^ {flip:#x}: lost message at {} on {}",
                        want.time_ns,
                        want.topic
                    );
                }
            }
        }
        // A chunk header with a wrong length is reported and skipped.
        let mut b = bytes.clone();
        b[start + 4 + 2] ^= 0x40; // inside the first header field's length
        let (msgs, errs, skipped) = read_all(&b).unwrap();
        assert!(!errs.is_empty());
        assert!(skipped > 0);
        assert_eq!(msgs.len(), all.len() - in_mid);
        assert!(
            matches!(errs[0], BagError::Malformed { offset, .. } if offset == start as u64 + 4),
            "{}",
            errs[0]
        );
    }

    /// The records of one chunk (a connection and `n` scans), uncompressed.
    fn chunk_records(n: u64) -> Vec<u8> {
        let mut data = Vec::new();
        let conn_header = header_bytes(&[
            ("md5sum", LaserScanMsg::ROS1_MD5.as_bytes()),
            (
                "message_definition",
                LaserScanMsg::ros1_definition().as_bytes(),
            ),
            ("topic", b"/scan"),
            ("type", LaserScanMsg::ROS1_TYPE.as_bytes()),
        ]);
        put_record(
            &mut data,
            &[
                ("conn", &0u32.to_le_bytes()),
                ("op", &[OP_CONNECTION]),
                ("topic", b"/scan"),
            ],
            &conn_header,
        );
        for i in 0..n {
            put_record(
                &mut data,
                &[
                    ("conn", &0u32.to_le_bytes()),
                    ("op", &[OP_MSG_DATA]),
                    ("time", &time_to_bytes(T0 + i).unwrap()),
                ],
                &scan(i).to_ros1(0),
            );
        }
        data
    }

    fn compress(compression: &str, data: &[u8]) -> Vec<u8> {
        match compression {
            "bz2" => {
                let mut e = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::best());
                e.write_all(data).unwrap();
                e.finish().unwrap()
            }
            "lz4" => {
                let mut e = lz4::EncoderBuilder::new().build(Vec::new()).unwrap();
                e.write_all(data).unwrap();
                let (out, r) = e.finish();
                r.unwrap();
                out
            }
            _ => data.to_vec(),
        }
    }

    /// An unindexed bag of chunks, each `(compression, uncompressed size, data)`; with the
    /// offset of each chunk record.
    fn bag_of_chunks(chunks: &[(&str, usize, Vec<u8>)]) -> (Vec<u8>, Vec<usize>) {
        let mut bytes = MAGIC.to_vec();
        bytes.extend_from_slice(&bag_header_record(0, 0, 0));
        let mut at = Vec::new();
        for (compression, size, data) in chunks {
            at.push(bytes.len());
            put_record(
                &mut bytes,
                &[
                    ("compression", compression.as_bytes()),
                    ("op", &[OP_CHUNK]),
                    ("size", &(*size as u32).to_le_bytes()),
                ],
                data,
            );
        }
        (bytes, at)
    }

    #[test]
    fn bz2_and_lz4_chunks_read_as_uncompressed_ones() {
        let records = chunk_records(5);
        for compression in ["bz2", "lz4"] {
            let packed = compress(compression, &records);
            assert!(packed.len() < records.len());
            let (bytes, _) = bag_of_chunks(&[
                (compression, records.len(), packed.clone()),
                ("none", records.len(), records.clone()),
            ]);
            let (msgs, errs, skipped) = read_all(&bytes).unwrap();
            assert!(errs.is_empty(), "{compression}: {errs:?}");
            assert_eq!((msgs.len(), skipped), (10, 0));
            for (k, m) in msgs.iter().enumerate() {
                let i = k as u64 % 5;
                assert_eq!((m.topic.as_str(), m.time_ns), ("/scan", T0 + i));
                assert_eq!(m.decode::<LaserScanMsg>().unwrap(), scan(i));
            }
        }
    }

    #[test]
    fn a_damaged_compressed_chunk_keeps_what_decompresses_and_the_next_chunk() {
        let records = chunk_records(40);
        for compression in ["bz2", "lz4"] {
            // Damage the second half of the compressed stream.
            let mut packed = compress(compression, &records);
            let n = packed.len();
            for b in &mut packed[n / 2..] {
                *b ^= 0x5A;
            }
            let (bytes, at) = bag_of_chunks(&[
                (compression, records.len(), packed),
                ("none", records.len(), records.clone()),
            ]);
            let (msgs, errs, _) = read_all(&bytes).unwrap();
            // Every message of the intact chunk and none of the damaged one: a decoder can
            // hand out wrong bytes before its checksum fails.
            assert_eq!(msgs.len(), 40, "{compression}");
            assert_eq!(msgs[0].time_ns, T0);
            for (i, m) in msgs.iter().enumerate() {
                assert_eq!(m.decode::<LaserScanMsg>().unwrap(), scan(i as u64));
            }
            assert_eq!(errs.len(), 1, "{compression}: {errs:?}");
            let text = errs[0].to_string();
            assert!(
                text.starts_with(&format!("byte {}: ", at[0])) && text.contains(compression),
                "{text}"
            );
        }
    }

    #[test]
    fn a_compressed_chunk_cut_short_gives_its_complete_records() {
        // Enough records for several 64 KB blocks.
        let records = chunk_records(1000);
        assert!(records.len() > 4 * 65536);
        // lz4 frames decode block by block: a cut keeps the blocks before it.
        let mut e = lz4::EncoderBuilder::new()
            .block_size(lz4::BlockSize::Max64KB)
            .build(Vec::new())
            .unwrap();
        e.write_all(&records).unwrap();
        let packed = e.finish().0;
        let (mut bytes, at) = bag_of_chunks(&[("lz4", records.len(), packed.clone())]);
        bytes.truncate(at[0] + packed.len() * 3 / 4);
        let (msgs, errs, _) = read_all(&bytes).unwrap();
        assert!(msgs.len() > 100 && msgs.len() < 1000, "{}", msgs.len());
        for (i, m) in msgs.iter().enumerate() {
            assert_eq!(m.decode::<LaserScanMsg>().unwrap(), scan(i as u64));
        }
        assert_eq!(errs.len(), 1, "{errs:?}");
        assert!(
            matches!(&errs[0], BagError::Truncated { offset, .. } if *offset == at[0] as u64),
            "{}",
            errs[0]
        );
    }

    #[test]
    fn a_compressed_chunk_of_the_wrong_size_is_named() {
        let records = chunk_records(3);
        let (bytes, at) = bag_of_chunks(&[("bz2", records.len() + 10, compress("bz2", &records))]);
        let (msgs, errs, _) = read_all(&bytes).unwrap();
        // The declared size is a check like a checksum: the chunk failed, none of it is used.
        assert_eq!(msgs.len(), 0);
        let text = errs[0].to_string();
        assert!(
            text.contains(&format!("byte {}", at[0]))
                && text.contains(&format!(
                    "{} of the {} bytes",
                    records.len(),
                    records.len() + 10
                )),
            "{text}"
        );
    }

    #[test]
    fn random_bytes_in_a_compressed_chunk_are_an_error_and_the_next_chunk_reads() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
        let records = chunk_records(3);
        for round in 0..200 {
            let compression = if round % 2 == 0 { "bz2" } else { "lz4" };
            let mut junk: Vec<u8> = (0..rng.random_range(0..4000))
                .map(|_| rng.random())
                .collect();
            // Half the time a valid stream start, so the decoder gets past its header.
            if round % 4 < 2 {
                let good = compress(compression, &records);
                junk.splice(0..0, good[..good.len().min(12)].iter().copied());
            }
            let size = rng.random_range(0..u32::MAX as usize);
            let (bytes, at) = bag_of_chunks(&[
                (compression, size, junk),
                ("none", records.len(), records.clone()),
            ]);
            let (msgs, errs, _) = read_all(&bytes).unwrap();
            assert_eq!(msgs.len(), 3, "round {round}: {errs:?}");
            assert_eq!(errs.len(), 1, "round {round}: {errs:?}");
            assert!(
                errs[0]
                    .to_string()
                    .starts_with(&format!("byte {}: ", at[0])),
                "{}",
                errs[0]
            );
        }
    }

    #[test]
    fn an_unknown_compression_is_a_clear_error() {
        let mut bytes = MAGIC.to_vec();
        bytes.extend_from_slice(&bag_header_record(0, 0, 0));
        let at = bytes.len();
        put_record(
            &mut bytes,
            &[
                ("compression", b"zstd"),
                ("op", &[OP_CHUNK]),
                ("size", &100u32.to_le_bytes()),
            ],
            b"not really zstd data",
        );
        let (msgs, errs, skipped) = read_all(&bytes).unwrap();
        assert!(msgs.is_empty());
        let msg = errs[0].to_string();
        assert!(msg.contains(&format!("byte {at}")), "{msg}");
        assert!(msg.contains("`zstd`") && msg.contains("bz2"), "{msg}");
        assert_eq!(skipped, 20);
    }

    #[test]
    fn not_a_bag() {
        let err = read_all(b"#ROSBAG V1.2\nxxxx").unwrap_err();
        assert!(matches!(err, BagError::NotABag { .. }), "{err}");
        assert!(read_all(b"").is_err());
    }

    #[test]
    fn garbage_never_panics() {
        // A small deterministic generator: garbage after the magic, and bags with random bytes
        // overwritten.
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for _ in 0..200 {
            let mut b = MAGIC.to_vec();
            let n = (next() % 5000) as usize;
            b.extend((0..n).map(|_| next() as u8));
            let _ = read_all(&b).unwrap();
        }
        let (bytes, _) = finished_bag(10, 2000);
        for _ in 0..300 {
            let mut b = bytes.clone();
            for _ in 0..1 + next() % 8 {
                let i = 13 + (next() as usize) % (b.len() - 13);
                b[i] = next() as u8;
            }
            let _ = read_all(&b).unwrap();
        }
    }

    #[test]
    fn writer_rejects_bad_input() {
        let mut w = BagWriter::new(Cursor::new(Vec::new())).unwrap();
        assert!(matches!(
            w.write(0, T0, b""),
            Err(BagError::NoSuchConnection { conn: 0 })
        ));
        let c = w.add_connection(
            "/x",
            "std_msgs/Empty",
            "d41d8cd98f00b204e9800998ecf8427e",
            "",
        );
        assert!(matches!(
            w.write(c, u64::MAX, b""),
            Err(BagError::TimeOutOfRange { .. })
        ));
        w.write(c, T0, b"").unwrap();
        let bytes = w.finish().unwrap().into_inner();
        let (msgs, errs, _) = read_all(&bytes).unwrap();
        assert!(errs.is_empty());
        assert_eq!(msgs.len(), 1);
    }
}
