//! rosbag2 bags: a directory with `metadata.yaml` beside its storage files (sqlite3 `*.db3`,
//! ROS 2 Humble's default, or `*.mcap`, Iron's and later), and bare `.db3` files.
//!
//! - [`Db3Reader`] reads one rosbag2 sqlite3 file: its `topics(id, name, type,
//!   serialization_format, ...)` and `messages(id, topic_id, timestamp, data)` tables, through
//!   `rusqlite` with its bundled SQLite. Messages come in timestamp order: the reader first
//!   lists every row's `(timestamp, id, topic)` (the columns before the data, so the message
//!   bytes are not read), sorts them, then fetches each message's data by id. A damaged or
//!   truncated file gives every row SQLite can still read; what it cannot becomes [`Damage`]
//!   naming the file.
//! - [`Rosbag2Reader`] reads a bag directory: `metadata.yaml` (`storage_identifier`,
//!   `relative_file_paths`, `message_count`, `topics_with_message_count`,
//!   `compression_format` and `compression_mode`), then its files, merged by timestamp so a
//!   split bag reads in time order. `zstd` compression is read in both modes: `file` (each
//!   file decompressed to a temporary file, removed when the reader is dropped) and `message`
//!   (each message's data). A missing `metadata.yaml` (a recorder killed before writing it)
//!   or a listed file that is missing is a damage note, and the files there are read; a file
//!   in the directory that the metadata does not list is read too, with a note; counts that do
//!   not match the metadata are a note at the end. An unknown storage or compression is an
//!   error naming `metadata.yaml`.
//!
//! Damage offsets: MCAP storage files give byte offsets in that file (the message names the
//! file); SQLite does not say where in the file a row lies, so sqlite3 damage has offset 0.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use rusqlite::{Connection, OpenFlags};
use serde::Deserialize;

use crate::log::mcap_log::{Damage, LogError, LogMessage, McapReader};

/// The first 16 bytes of every SQLite 3 database file.
pub const SQLITE_MAGIC: &[u8; 16] = b"SQLite format 3\0";

fn bag_error(path: &Path, message: impl Into<String>) -> LogError {
    LogError::Bag {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn note(message: String) -> Damage {
    Damage::note(0, "note", message)
}

/// A file name for messages: the last component of `path`.
fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}

// ---------------------------------------------------------------------------------------------
// sqlite3 storage

/// A topic as the `topics` table gives it.
#[derive(Debug, Clone)]
struct Topic {
    name: String,
    type_name: String,
    serialization_format: String,
}

/// One row of the `messages` table, without its data.
#[derive(Debug, Clone, Copy)]
struct Row {
    timestamp: i64,
    id: i64,
    topic_id: i64,
}

/// Reads the messages of one rosbag2 sqlite3 file in timestamp order.
pub struct Db3Reader {
    /// The file as the user knows it (the `.db3`, or the `.db3.zstd` it came from).
    path: PathBuf,
    /// Declared before `_temp`: closed before the temporary file is removed.
    db: Connection,
    topics: HashMap<i64, Topic>,
    rows: Vec<Row>,
    next: usize,
    damage: Vec<Damage>,
    len: u64,
    _temp: Option<TempFile>,
}

impl Db3Reader {
    /// Opens a sqlite3 file. Fails when SQLite cannot read it as a database at all or its
    /// `topics` table cannot be read (nothing could be typed); damage further on is recorded.
    pub fn open(path: &Path) -> Result<Db3Reader, LogError> {
        Db3Reader::open_as(path, path, None)
    }

    /// Opens `db_path`, naming it `name` in messages; `temp` is removed when the reader is
    /// dropped.
    fn open_as(
        db_path: &Path,
        name: &Path,
        mut temp: Option<TempFile>,
    ) -> Result<Db3Reader, LogError> {
        let io = |source| LogError::Io {
            path: name.to_path_buf(),
            source,
        };
        let len = std::fs::metadata(db_path).map_err(io)?.len();
        let mut damage = Vec::new();
        // A file cut inside a page: SQLite would read the partial page padded with zeros and
        // hand out rows whose data is silently wrong. Read a copy cut at the last whole page
        // instead (our own temporary file is cut in place), so rows on the partial page fail
        // as missing, like those past the end.
        let mut db_path = db_path.to_path_buf();
        if let Some(page) = sqlite_page_size(&db_path).map_err(io)?
            && len % page != 0
        {
            let whole = len / page * page;
            let cut = match temp.take() {
                Some(t) => t,
                None => {
                    let t = TempFile::new(&file_name(name));
                    let mut from = File::open(&db_path).map_err(io)?.take(whole);
                    let mut to = BufWriter::new(File::create(&t.0).map_err(io)?);
                    std::io::copy(&mut from, &mut to).map_err(io)?;
                    to.flush().map_err(io)?;
                    t
                }
            };
            std::fs::OpenOptions::new()
                .write(true)
                .open(&cut.0)
                .and_then(|f| f.set_len(whole))
                .map_err(io)?;
            damage.push(note(format!(
                "{}: ends {} bytes into a {page}-byte page (cut short); that partial page is \
                 not read",
                name.display(),
                len - whole
            )));
            db_path = cut.0.clone();
            temp = Some(cut);
        }
        let sqlite_err = |what: &str, e: rusqlite::Error| {
            bag_error(name, format!("sqlite3 storage: {what}: {e}"))
        };
        let db = Connection::open_with_flags(
            &db_path,
            OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )
        .map_err(|e| sqlite_err("cannot open the database", e))?;
        // A file shorter than its header says (cut short) is refused whole as "malformed"
        // unless the schema is writable; with it, SQLite reads the pages that are there and
        // fails only where one is missing. Nothing is written: the connection is read-only.
        db.execute_batch("PRAGMA writable_schema = ON")
            .map_err(|e| sqlite_err("cannot open the database", e))?;
        let topics =
            read_topics(&db).map_err(|e| sqlite_err("the topics table cannot be read", e))?;
        let rows = match read_rows(&db) {
            Ok((rows, None)) => rows,
            Ok((rows, Some(e))) => {
                damage.push(note(format!(
                    "{}: the messages table is damaged after {} rows (the file is truncated or \
                     corrupt), the rest cannot be read: {e}",
                    name.display(),
                    rows.len()
                )));
                rows
            }
            Err(e) => return Err(sqlite_err("the messages table cannot be read", e)),
        };
        let mut rows = rows;
        rows.sort_by_key(|r| (r.timestamp, r.id));
        Ok(Db3Reader {
            path: name.to_path_buf(),
            db,
            topics,
            rows,
            next: 0,
            damage,
            len,
            _temp: temp,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn damage(&self) -> &[Damage] {
        &self.damage
    }

    /// Messages read so far and in all, scaled to the file's length, for progress bars.
    pub fn progress(&self) -> (u64, u64) {
        if self.rows.is_empty() {
            return (self.len, self.len);
        }
        let done = self.len as f64 * self.next as f64 / self.rows.len() as f64;
        (done as u64, self.len)
    }

    /// The next message by timestamp; rows that cannot be read are recorded as damage.
    pub fn next_message(&mut self) -> Option<LogMessage> {
        while self.next < self.rows.len() {
            let row = self.rows[self.next];
            self.next += 1;
            let Some(topic) = self.topics.get(&row.topic_id) else {
                self.damage.push(note(format!(
                    "{}: message {} has topic id {}, which the topics table does not hold",
                    self.path.display(),
                    row.id,
                    row.topic_id
                )));
                continue;
            };
            let data = self
                .db
                .prepare_cached("SELECT data FROM messages WHERE id = ?1")
                .and_then(|mut s| s.query_row([row.id], |r| r.get::<_, Vec<u8>>(0)));
            match data {
                Ok(data) => {
                    return Some(LogMessage {
                        topic: topic.name.clone(),
                        type_name: topic.type_name.clone(),
                        encoding: topic.serialization_format.clone(),
                        log_time_ns: u64::try_from(row.timestamp).unwrap_or(0),
                        data,
                    });
                }
                Err(e) => self.damage.push(note(format!(
                    "{}: message {} on {} cannot be read: {e}",
                    self.path.display(),
                    row.id,
                    topic.name
                ))),
            }
        }
        None
    }
}

/// The page size a SQLite file's header gives (bytes 16-17, big-endian; 1 means 65536), or
/// `None` when the header is not all there (SQLite then refuses the file itself).
fn sqlite_page_size(path: &Path) -> std::io::Result<Option<u64>> {
    let mut header = [0u8; 100];
    let mut f = File::open(path)?;
    let mut got = 0;
    while got < header.len() {
        match f.read(&mut header[got..])? {
            0 => return Ok(None),
            n => got += n,
        }
    }
    Ok(match u16::from_be_bytes([header[16], header[17]]) {
        1 => Some(65536),
        n if n >= 512 && n.is_power_of_two() => Some(u64::from(n)),
        _ => None,
    })
}

fn read_topics(db: &Connection) -> rusqlite::Result<HashMap<i64, Topic>> {
    let mut s = db.prepare("SELECT id, name, type, serialization_format FROM topics")?;
    let rows = s.query_map([], |r| {
        Ok((
            r.get::<_, i64>(0)?,
            Topic {
                name: r.get(1)?,
                type_name: r.get(2)?,
                serialization_format: r.get(3)?,
            },
        ))
    })?;
    rows.collect()
}

/// Every row of `messages` without its data, in storage order; on damage, the rows before it
/// and the error.
fn read_rows(db: &Connection) -> rusqlite::Result<(Vec<Row>, Option<rusqlite::Error>)> {
    let mut s = db.prepare("SELECT id, topic_id, timestamp FROM messages")?;
    let mut rows = s.query([])?;
    let mut out = Vec::new();
    loop {
        match rows.next() {
            Ok(Some(r)) => {
                let row = (|| {
                    Ok::<_, rusqlite::Error>(Row {
                        id: r.get(0)?,
                        topic_id: r.get(1)?,
                        timestamp: r.get(2)?,
                    })
                })();
                match row {
                    Ok(row) => out.push(row),
                    Err(e) => return Ok((out, Some(e))),
                }
            }
            Ok(None) => return Ok((out, None)),
            Err(e) => return Ok((out, Some(e))),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// metadata.yaml

/// `metadata.yaml`, as rosbag2 writes it (versions 1 to 9); every field is optional, so that
/// what is there can be checked and what is missing said.
#[derive(Debug, Deserialize)]
struct MetadataFile {
    rosbag2_bagfile_information: Option<BagInfo>,
}

#[derive(Debug, Default, Deserialize)]
struct BagInfo {
    storage_identifier: Option<String>,
    relative_file_paths: Option<Vec<String>>,
    message_count: Option<u64>,
    topics_with_message_count: Option<Vec<TopicCount>>,
    compression_format: Option<String>,
    compression_mode: Option<String>,
    files: Option<Vec<FileInfo>>,
}

#[derive(Debug, Deserialize)]
struct TopicCount {
    topic_metadata: TopicMetadata,
    message_count: u64,
}

#[derive(Debug, Deserialize)]
struct TopicMetadata {
    name: String,
}

#[derive(Debug, Deserialize)]
struct FileInfo {
    path: String,
}

/// How a bag stores its messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Storage {
    Sqlite3,
    Mcap,
}

/// rosbag2 compression (`compression_format: zstd` with `compression_mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Compression {
    None,
    /// Each storage file is zstd-compressed (`*.db3.zstd`, `*.mcap.zstd`).
    File,
    /// Each message's data is zstd-compressed.
    Message,
}

/// What the metadata says, once checked.
struct Plan {
    storage: Storage,
    compression: Compression,
    /// Storage files to read, as listed (relative to the bag directory).
    files: Vec<String>,
    message_count: Option<u64>,
    topic_counts: BTreeMap<String, u64>,
}

fn parse_metadata(path: &Path, text: &str) -> Result<Plan, LogError> {
    let bad = |m: String| bag_error(path, m);
    let doc: MetadataFile = serde_norway::from_str(text)
        .map_err(|e| bad(format!("not valid rosbag2 metadata: {e}")))?;
    let info = doc
        .rosbag2_bagfile_information
        .ok_or_else(|| bad("no `rosbag2_bagfile_information` section".into()))?;
    let storage = match info.storage_identifier.as_deref().unwrap_or("") {
        "sqlite3" => Storage::Sqlite3,
        "mcap" => Storage::Mcap,
        other => {
            return Err(bad(format!(
                "storage_identifier `{other}` is not one this reader knows (sqlite3, mcap)"
            )));
        }
    };
    let format = info.compression_format.as_deref().unwrap_or("");
    let mode = info
        .compression_mode
        .as_deref()
        .unwrap_or("")
        .to_ascii_lowercase();
    let compression = match (format, mode.as_str()) {
        ("", "" | "none") => Compression::None,
        ("zstd", "file") => Compression::File,
        ("zstd", "message") => Compression::Message,
        ("zstd", other) => {
            return Err(bad(format!(
                "compression_mode `{other}` is not one this reader knows (file, message)"
            )));
        }
        (other, _) => {
            return Err(bad(format!(
                "compression_format `{other}` is not one this reader knows (zstd)"
            )));
        }
    };
    let files = match (info.relative_file_paths, info.files) {
        (Some(paths), _) => paths,
        (None, Some(files)) => files.into_iter().map(|f| f.path).collect(),
        (None, None) => Vec::new(),
    };
    Ok(Plan {
        storage,
        compression,
        files,
        message_count: info.message_count,
        topic_counts: info
            .topics_with_message_count
            .unwrap_or_default()
            .into_iter()
            .map(|t| (t.topic_metadata.name, t.message_count))
            .collect(),
    })
}

// ---------------------------------------------------------------------------------------------
// The bag directory

/// A temporary file, removed when dropped: a `file`-compressed storage file decompressed, or a
/// cut-short sqlite3 file cut at a page boundary.
struct TempFile(PathBuf);

impl TempFile {
    /// A fresh path in the system's temporary folder, ending in `name`.
    fn new(name: &str) -> TempFile {
        static NEXT: AtomicU64 = AtomicU64::new(0);
        TempFile(std::env::temp_dir().join(format!(
            "lidarcam-{}-{}-{name}",
            std::process::id(),
            NEXT.fetch_add(1, Ordering::Relaxed)
        )))
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// The most a storage file may decompress to, against its compressed size: zstd packs real
/// sensor data 2-10 times, and a file past 1000 times (and past 1 GiB) is taken for a
/// decompression bomb.
const MAX_FILE_EXPANSION: u64 = 1000;
/// Files decompress to at least this much, whatever their compressed size.
const MIN_FILE_DECOMPRESSION_LIMIT: u64 = 1 << 30;

/// Decompresses a zstd file into a temporary file. What decompresses before damage is kept
/// (and the damage returned), so a cut-short file still gives its first messages. The output
/// is bounded ([`MAX_FILE_EXPANSION`], and the disk's free space): past the bound, what
/// decompressed so far is kept and the rest is reported, not written.
fn decompress_to_temp(path: &Path) -> Result<(TempFile, Option<String>), LogError> {
    let compressed = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    let limit = compressed
        .saturating_mul(MAX_FILE_EXPANSION)
        .max(MIN_FILE_DECOMPRESSION_LIMIT);
    decompress_to_temp_within(path, limit)
}

fn decompress_to_temp_within(
    path: &Path,
    limit: u64,
) -> Result<(TempFile, Option<String>), LogError> {
    let io = |source| LogError::Io {
        path: path.to_path_buf(),
        source,
    };
    let stem = file_name(path);
    let temp = TempFile::new(stem.strip_suffix(".zstd").unwrap_or(&stem));
    let mut out = BufWriter::new(File::create(&temp.0).map_err(io)?);
    let mut decoder =
        zstd::stream::read::Decoder::new(BufReader::new(File::open(path).map_err(io)?))
            .map_err(io)?;
    let mut buf = vec![0u8; 1 << 16];
    let mut guard = crate::input::DiskGuard::new(&temp.0, Some(limit));
    let failure = loop {
        match decoder.read(&mut buf) {
            Ok(0) => break None,
            Ok(n) => {
                if let Err(why) = guard.wrote(n as u64) {
                    break Some(format!(
                        "zstd: decompressing into {}: {why}; taken for a decompression bomb \
                         (or a disk too full), the rest of the file is not read",
                        temp.0.display()
                    ));
                }
                out.write_all(&buf[..n]).map_err(io)?;
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => {
                break Some(format!(
                    "zstd: {e} after {} decompressed bytes",
                    guard.written()
                ));
            }
        }
    };
    out.flush().map_err(io)?;
    Ok((temp, failure))
}

/// One storage file of a bag, with its next message.
struct Part {
    /// As listed (or found), relative to the bag directory.
    name: String,
    reader: PartReader,
    head: Option<LogMessage>,
}

enum PartReader {
    Sqlite(Box<Db3Reader>),
    /// The reader is declared before the temporary file, so the file is closed first.
    Mcap {
        reader: Box<McapReader>,
        _temp: Option<TempFile>,
    },
}

impl PartReader {
    fn next_message(&mut self) -> Option<LogMessage> {
        match self {
            PartReader::Sqlite(r) => r.next_message(),
            PartReader::Mcap { reader: r, .. } => r.next_message(),
        }
    }

    fn progress(&self) -> (u64, u64) {
        match self {
            PartReader::Sqlite(r) => r.progress(),
            PartReader::Mcap { reader: r, .. } => r.progress(),
        }
    }
}

/// Reads a rosbag2 bag directory, merging its files by timestamp.
pub struct Rosbag2Reader {
    dir: PathBuf,
    storage: Storage,
    message_compression: bool,
    parts: Vec<Part>,
    /// Notes about the bag as a whole (metadata, files, decompression), in the order met.
    notes: Vec<Damage>,
    expected_total: Option<u64>,
    expected_topics: BTreeMap<String, u64>,
    counted: BTreeMap<String, u64>,
    checked: bool,
}

/// The storage files in `dir` (by name), of either storage, compressed or not.
fn storage_files(dir: &Path) -> Result<Vec<String>, LogError> {
    let entries = std::fs::read_dir(dir).map_err(|source| LogError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut names: Vec<String> = entries
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_file())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| {
            let n = n.strip_suffix(".zstd").unwrap_or(n);
            n.ends_with(".db3") || n.ends_with(".mcap")
        })
        .collect();
    names.sort();
    Ok(names)
}

impl Rosbag2Reader {
    /// Opens a bag directory (see the module docs for what is an error and what a note).
    pub fn open(dir: &Path) -> Result<Rosbag2Reader, LogError> {
        let meta_path = dir.join("metadata.yaml");
        let found = storage_files(dir)?;
        let mut notes = Vec::new();
        let plan = match std::fs::read_to_string(&meta_path) {
            Ok(text) => parse_metadata(&meta_path, &text)?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                if found.is_empty() {
                    return Err(bag_error(
                        dir,
                        "a directory with neither a metadata.yaml nor .db3 or .mcap files: not \
                         a rosbag2 bag",
                    ));
                }
                notes.push(note(format!(
                    "{}: missing (the recorder did not finish, or it was lost); reading the {} \
                     storage files in the directory",
                    meta_path.display(),
                    found.len()
                )));
                let storage = if found.iter().any(|n| n.contains(".db3")) {
                    Storage::Sqlite3
                } else {
                    Storage::Mcap
                };
                Plan {
                    storage,
                    compression: Compression::None,
                    files: Vec::new(),
                    message_count: None,
                    topic_counts: BTreeMap::new(),
                }
            }
            Err(source) => {
                return Err(LogError::Io {
                    path: meta_path,
                    source,
                });
            }
        };

        // The files to read: those listed (found by their name if the listed path does not
        // resolve, as rosbag2 before metadata version 4 listed them with the bag's folder),
        // then those in the directory that the metadata does not list.
        let mut files: Vec<(String, PathBuf)> = Vec::new();
        for listed in &plan.files {
            let direct = dir.join(listed);
            let by_name = dir.join(file_name(Path::new(listed)));
            let path = if direct.is_file() { direct } else { by_name };
            if path.is_file() {
                files.push((listed.clone(), path));
            } else {
                notes.push(note(format!(
                    "{}: lists {listed}, which is missing",
                    meta_path.display()
                )));
            }
        }
        for name in &found {
            let path = dir.join(name);
            if files.iter().any(|(_, p)| same_file(p, &path)) {
                continue;
            }
            if !plan.files.is_empty() {
                notes.push(note(format!(
                    "{}: not listed in {}, read too",
                    path.display(),
                    meta_path.display()
                )));
            }
            files.push((name.clone(), path));
        }
        if files.is_empty() {
            return Err(bag_error(
                &meta_path,
                format!(
                    "none of the storage files it lists ({}) is in the directory",
                    plan.files.join(", ")
                ),
            ));
        }

        let mut parts = Vec::new();
        for (name, path) in files {
            match open_part(&path, plan.storage, plan.compression) {
                Ok((reader, note_text)) => {
                    if let Some(n) = note_text {
                        notes.push(note(n));
                    }
                    parts.push(Part {
                        name,
                        reader,
                        head: None,
                    });
                }
                Err(e) => notes.push(note(format!("{e}; the bag's other files are read"))),
            }
        }
        if parts.is_empty() {
            let why: Vec<String> = notes.iter().map(|d| d.message.clone()).collect();
            return Err(bag_error(dir, why.join("; ")));
        }
        for p in &mut parts {
            p.head = p.reader.next_message();
        }
        Ok(Rosbag2Reader {
            dir: dir.to_path_buf(),
            storage: plan.storage,
            message_compression: plan.compression == Compression::Message,
            parts,
            notes,
            expected_total: plan.message_count,
            expected_topics: plan.topic_counts,
            counted: BTreeMap::new(),
            checked: false,
        })
    }

    /// `rosbag2-sqlite3` or `rosbag2-mcap`.
    pub fn format(&self) -> &'static str {
        match self.storage {
            Storage::Sqlite3 => "rosbag2-sqlite3",
            Storage::Mcap => "rosbag2-mcap",
        }
    }

    pub fn path(&self) -> &Path {
        &self.dir
    }

    /// The storage files being read, relative to the bag directory.
    pub fn files(&self) -> Vec<&str> {
        self.parts.iter().map(|p| p.name.as_str()).collect()
    }

    /// The next message of the bag, by timestamp across its files.
    pub fn next_message(&mut self) -> Option<LogMessage> {
        loop {
            let Some(i) = (0..self.parts.len())
                .filter(|&i| self.parts[i].head.is_some())
                .min_by_key(|&i| self.parts[i].head.as_ref().map(|m| m.log_time_ns))
            else {
                self.check_counts();
                return None;
            };
            let part = &mut self.parts[i];
            let next = part.reader.next_message();
            let mut m = std::mem::replace(&mut part.head, next)?;
            if self.message_compression {
                match zstd::stream::read::Decoder::new(&m.data[..])
                    .and_then(crate::log::read_decompressed)
                {
                    Ok(data) => m.data = data,
                    Err(e) => {
                        self.notes.push(note(format!(
                            "{}: message on {} at {} ns does not decompress (zstd): {e}",
                            self.dir.join(&self.parts[i].name).display(),
                            m.topic,
                            m.log_time_ns
                        )));
                        continue;
                    }
                }
            }
            *self.counted.entry(m.topic.clone()).or_default() += 1;
            return Some(m);
        }
    }

    /// At the end, whether the files held what the metadata says.
    fn check_counts(&mut self) {
        if self.checked {
            return;
        }
        self.checked = true;
        let meta = self.dir.join("metadata.yaml");
        let total: u64 = self.counted.values().sum();
        if let Some(expected) = self.expected_total
            && expected != total
        {
            self.notes.push(note(format!(
                "{}: message_count is {expected}, the files hold {total} readable messages",
                meta.display()
            )));
        }
        for (topic, &expected) in &self.expected_topics {
            let got = self.counted.get(topic).copied().unwrap_or(0);
            if got != expected {
                self.notes.push(note(format!(
                    "{}: topic {topic} has message_count {expected}, the files hold {got}",
                    meta.display()
                )));
            }
        }
    }

    /// Damage met so far: the bag's notes, then each file's damage (naming the file).
    pub fn damage(&self) -> Vec<Damage> {
        let mut out = self.notes.clone();
        for p in &self.parts {
            match &p.reader {
                PartReader::Sqlite(r) => out.extend(r.damage().iter().cloned()),
                PartReader::Mcap { reader: r, .. } => {
                    out.extend(r.damage().iter().map(|d| Damage {
                        message: format!("{}: {}", self.dir.join(&p.name).display(), d.message),
                        ..d.clone()
                    }))
                }
            }
        }
        out
    }

    pub fn skipped_bytes(&self) -> u64 {
        self.parts
            .iter()
            .map(|p| match &p.reader {
                PartReader::Sqlite(_) => 0,
                PartReader::Mcap { reader: r, .. } => r.skipped_bytes(),
            })
            .sum()
    }

    /// Bytes read so far and in all, over the bag's files.
    pub fn progress(&self) -> (u64, u64) {
        self.parts
            .iter()
            .map(|p| p.reader.progress())
            .fold((0, 0), |(a, b), (c, d)| (a + c, b + d))
    }
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

/// Opens one storage file; with a note when a `file`-compressed one decompressed only in part.
fn open_part(
    path: &Path,
    storage: Storage,
    compression: Compression,
) -> Result<(PartReader, Option<String>), LogError> {
    let name = file_name(path);
    // A `.zstd` file is decompressed whatever the metadata says (a bag without metadata.yaml
    // may be file-compressed); the metadata's mode is noted only when it disagrees.
    let compressed = name.ends_with(".zstd");
    let mismatch = (compressed && compression != Compression::File).then(|| {
        format!(
            "{}: zstd-compressed, but metadata.yaml does not say compression_mode: file; \
             decompressed all the same",
            path.display()
        )
    });
    let inner = name.strip_suffix(".zstd").unwrap_or(&name);
    // The storage follows the file's name where it says one (a bag without metadata may hold
    // either).
    let storage = if inner.ends_with(".db3") {
        Storage::Sqlite3
    } else if inner.ends_with(".mcap") {
        Storage::Mcap
    } else {
        storage
    };
    let (temp, note_text) = if compressed {
        let (temp, failure) = decompress_to_temp(path)?;
        let note_text = failure
            .map(|f| format!("{}: {f}; reading what decompressed", path.display()))
            .or(mismatch);
        (Some(temp), note_text)
    } else {
        (None, None)
    };
    let read_path = temp
        .as_ref()
        .map(|t| t.0.clone())
        .unwrap_or(path.to_path_buf());
    let reader = match storage {
        Storage::Sqlite3 => {
            PartReader::Sqlite(Box::new(Db3Reader::open_as(&read_path, path, temp)?))
        }
        Storage::Mcap => {
            let file = File::open(&read_path).map_err(|source| LogError::Io {
                path: path.to_path_buf(),
                source,
            })?;
            let len = file
                .metadata()
                .map_err(|source| LogError::Io {
                    path: path.to_path_buf(),
                    source,
                })?
                .len();
            let r = McapReader::from_reader(BufReader::with_capacity(1 << 16, file), len, path)?;
            PartReader::Mcap {
                reader: Box::new(r),
                _temp: temp,
            }
        }
    };
    Ok((reader, note_text))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(yaml: &str) -> Result<Plan, String> {
        parse_metadata(Path::new("bag/metadata.yaml"), yaml).map_err(|e| e.to_string())
    }

    #[test]
    fn a_storage_file_decompressing_past_its_bound_keeps_what_came_before() {
        let path = std::env::temp_dir().join(format!(
            "lidarcam-rosbag2-bomb-{}.db3.zstd",
            std::process::id()
        ));
        let data: Vec<u8> = (0..8u32 << 20).map(|i| (i % 251) as u8).collect();
        std::fs::write(&path, zstd::encode_all(&data[..], 3).unwrap()).unwrap();
        let (temp, failure) = decompress_to_temp_within(&path, 1 << 20).unwrap();
        let why = failure.expect("the bound is reported");
        assert!(why.contains("decompression bomb"), "{why}");
        assert!(why.contains("1048576 bytes allowed"), "{why}");
        // What decompressed within the bound is kept, byte for byte.
        let kept = std::fs::read(&temp.0).unwrap();
        assert!(kept.len() <= 1 << 20 && kept.len() > (1 << 20) - (1 << 16));
        assert_eq!(kept[..], data[..kept.len()]);
        // Within the bound it is read whole.
        let (temp, failure) = decompress_to_temp_within(&path, 16 << 20).unwrap();
        assert_eq!(failure, None);
        assert_eq!(std::fs::read(&temp.0).unwrap(), data);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn metadata_as_rosbag2_writes_it() {
        // rosbag2's C++ writer spells the mode in capitals; version 4 lists only files.
        let p = plan(
            "rosbag2_bagfile_information:\n  version: 4\n  storage_identifier: mcap\n  \
             files:\n    - path: a_0.mcap.zstd\n    - path: a_1.mcap.zstd\n  \
             message_count: 7\n  compression_format: zstd\n  compression_mode: FILE\n  \
             topics_with_message_count:\n    - topic_metadata:\n        name: /scan\n        \
             type: sensor_msgs/msg/LaserScan\n      message_count: 7\n",
        )
        .unwrap();
        assert_eq!(p.storage, Storage::Mcap);
        assert_eq!(p.compression, Compression::File);
        assert_eq!(p.files, ["a_0.mcap.zstd", "a_1.mcap.zstd"]);
        assert_eq!(p.message_count, Some(7));
        assert_eq!(p.topic_counts["/scan"], 7);
        let p = plan(
            "rosbag2_bagfile_information:\n  storage_identifier: sqlite3\n  \
             relative_file_paths: [b_0.db3]\n  compression_format: zstd\n  \
             compression_mode: MESSAGE\n",
        )
        .unwrap();
        assert_eq!(
            (p.storage, p.compression),
            (Storage::Sqlite3, Compression::Message)
        );
        assert_eq!(p.files, ["b_0.db3"]);
    }

    #[test]
    fn metadata_errors_name_the_file_and_the_value() {
        for (yaml, says) in [
            (
                "rosbag2_bagfile_information:\n  storage_identifier: rosbag_v2\n",
                "`rosbag_v2`",
            ),
            (
                "rosbag2_bagfile_information:\n  storage_identifier: sqlite3\n  compression_format: lz4\n  compression_mode: file\n",
                "`lz4`",
            ),
            (
                "rosbag2_bagfile_information:\n  storage_identifier: sqlite3\n  compression_format: zstd\n  compression_mode: storage\n",
                "`storage`",
            ),
            (
                "rosbag2_bagfile_information:\n  storage_identifier: [\n",
                "not valid",
            ),
            ("something_else: 1\n", "rosbag2_bagfile_information"),
        ] {
            let e = plan(yaml).err().unwrap();
            assert!(
                e.starts_with("bag/metadata.yaml: ") && e.contains(says),
                "{e}"
            );
        }
    }
}
