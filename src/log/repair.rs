//! `lidarcam log repair`: a damaged log rewritten whole as a clean MCAP, keeping every intact
//! message.
//!
//! An MCAP input keeps its schema and channel ids, sequence numbers and publish times (from
//! [`McapReader::next_mcap_message`]); any other container (ROS 1 bag, rosbag2) is written with
//! one channel per topic and type, in the message encoding it had (`ros1` or `cdr`), and a
//! schema named after the type (without its definition text, which those readers do not pass
//! on). Attachments and metadata records are not copied.
//!
//! The output is written to a temporary name in its folder and renamed over OUT only when
//! complete, and an OUT that is (or lies inside) the input is refused, however it is spelt.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use mcap::records::MessageHeader;

use crate::log::LogReader;
use crate::log::mcap_log::{Damage, LogError, LogMessage};

/// Messages on one topic in the repaired log.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TopicCount {
    pub name: String,
    #[serde(rename = "type")]
    pub type_name: String,
    pub count: u64,
}

/// What `log repair` kept and dropped.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RepairReport {
    pub log: PathBuf,
    pub out: PathBuf,
    /// Input container: `mcap`, `ros1bag`, `sqlite3`, `rosbag2-sqlite3`, `rosbag2-mcap`.
    pub format: String,
    /// Messages written to OUT: every intact message of the input.
    pub messages: u64,
    pub topics: Vec<TopicCount>,
    /// What was lost and why, in the input (see [`Damage`]).
    pub damage: Vec<Damage>,
    /// Messages known to be lost (the sum of the damage entries' `messages_lost`).
    pub messages_lost: u64,
    /// Damage entries whose loss the log's indexes could not tell.
    pub damage_unknown_loss: u64,
    pub skipped_bytes: u64,
}

fn refuse(path: &Path, message: impl Into<String>) -> LogError {
    LogError::Bag {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Refuses an `out` that is the input or lies inside it: the same file by any path (symlink,
/// hard link, `..`), or a file inside an input bag directory.
pub fn check_output_path(input: &Path, out: &Path) -> Result<(), LogError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| LogError::Io { path, source }
    };
    let input_real = std::fs::canonicalize(input).map_err(io(input))?;
    // A rosbag2 bag named by its metadata.yaml: the whole folder is the input.
    let input_dir = if input_real.file_name().is_some_and(|n| n == "metadata.yaml") {
        input_real.parent().map(Path::to_path_buf)
    } else if input_real.is_dir() {
        Some(input_real.clone())
    } else {
        None
    };
    if out.is_dir() {
        return Err(refuse(
            out,
            "is a folder; give the repaired log's file name",
        ));
    }
    let name = out
        .file_name()
        .ok_or_else(|| refuse(out, "names no file"))?;
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let parent_real = std::fs::canonicalize(parent).map_err(io(parent))?;
    let mut out_real = parent_real.join(name);
    if out_real.exists() {
        // Follows a symlink at OUT to what it points at.
        out_real = std::fs::canonicalize(&out_real).map_err(io(out))?;
    }
    let same_file = || {
        use std::os::unix::fs::MetadataExt;
        match (std::fs::metadata(input), std::fs::metadata(out)) {
            (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
            _ => false,
        }
    };
    if out_real == input_real || same_file() {
        return Err(refuse(
            out,
            format!(
                "is the input {} itself: repair writes a new file",
                input.display()
            ),
        ));
    }
    if let Some(dir) = input_dir
        && out_real.starts_with(&dir)
    {
        return Err(refuse(
            out,
            format!(
                "lies inside the input bag {}: write it elsewhere",
                dir.display()
            ),
        ));
    }
    Ok(())
}

/// The temporary name OUT is written under: hidden, in OUT's folder (so the rename is atomic),
/// unique to this process.
fn temp_path(out: &Path) -> PathBuf {
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    out.with_file_name(format!(".{name}.repair-{}.tmp", std::process::id()))
}

/// Rewrites `input` (any log [`LogReader`] opens) as a clean MCAP at `out`.
pub fn repair(input: &Path, out: &Path) -> Result<RepairReport, LogError> {
    check_output_path(input, out)?;
    let reader = LogReader::open(input)?;
    let tmp = temp_path(out);
    let result = write_repaired(reader, input, out, &tmp);
    match result {
        Ok(report) => {
            std::fs::rename(&tmp, out).map_err(|source| LogError::Io {
                path: out.to_path_buf(),
                source,
            })?;
            Ok(report)
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

fn write_repaired(
    mut reader: LogReader,
    input: &Path,
    out: &Path,
    tmp: &Path,
) -> Result<RepairReport, LogError> {
    let mcap_err = |source| LogError::Mcap {
        path: tmp.to_path_buf(),
        source,
    };
    let file = File::create(tmp).map_err(|source| LogError::Io {
        path: tmp.to_path_buf(),
        source,
    })?;
    let profile = match &reader {
        LogReader::Mcap(r) => r.profile().to_string(),
        _ => "ros2".to_string(),
    };
    let mut w = mcap::WriteOptions::new()
        .profile(profile)
        .library(concat!(
            "lidarcam ",
            env!("CARGO_PKG_VERSION"),
            " log repair"
        ))
        .chunk_size(Some(1 << 20))
        .create(BufWriter::with_capacity(1 << 16, file))
        .map_err(mcap_err)?;
    let mut topics: BTreeMap<(String, String), u64> = BTreeMap::new();
    let mut messages = 0u64;
    let mut count = |m: &LogMessage| {
        *topics
            .entry((m.topic.clone(), m.type_name.clone()))
            .or_insert(0) += 1;
        messages += 1;
    };
    if let LogReader::Mcap(r) = &mut reader {
        // Ids as in the input: channel and schema ids mean the same in both files.
        let (mut schemas, mut channels) = (HashMap::new(), HashMap::new());
        while let Some(m) = r.next_mcap_message() {
            if let std::collections::hash_map::Entry::Vacant(e) = channels.entry(m.channel_id) {
                let ch = r
                    .channel(m.channel_id)
                    .cloned()
                    .expect("messages are handed out only with their channel");
                let mut schema_id = 0;
                if ch.schema_id != 0 {
                    if let Some(&id) = schemas.get(&ch.schema_id) {
                        schema_id = id;
                    } else if let Some(s) = r.schema(ch.schema_id) {
                        schema_id = w
                            .add_schema_with_id(ch.schema_id, &s.name, &s.encoding, &s.data)
                            .map_err(mcap_err)?;
                        schemas.insert(ch.schema_id, schema_id);
                    }
                }
                e.insert(
                    w.add_channel_with_id(
                        m.channel_id,
                        schema_id,
                        &ch.topic,
                        &ch.message_encoding,
                        &ch.metadata,
                    )
                    .map_err(mcap_err)?,
                );
            }
            let header = MessageHeader {
                channel_id: channels[&m.channel_id],
                sequence: m.sequence,
                log_time: m.message.log_time_ns,
                publish_time: m.publish_time,
            };
            w.write_to_known_channel(&header, &m.message.data)
                .map_err(mcap_err)?;
            count(&m.message);
        }
    } else {
        let mut channels: HashMap<(String, String, String), u16> = HashMap::new();
        let mut schemas: HashMap<(String, String), u16> = HashMap::new();
        let mut sequences: HashMap<u16, u32> = HashMap::new();
        while let Some(m) = reader.next_message() {
            let key = (m.topic.clone(), m.type_name.clone(), m.encoding.clone());
            let channel_id = match channels.get(&key) {
                Some(&id) => id,
                None => {
                    let schema_encoding = match m.encoding.as_str() {
                        "ros1" => "ros1msg",
                        "cdr" => "ros2msg",
                        _ => "",
                    };
                    let schema_id = if m.type_name.is_empty() || schema_encoding.is_empty() {
                        0
                    } else {
                        let skey = (m.type_name.clone(), schema_encoding.to_string());
                        match schemas.get(&skey) {
                            Some(&id) => id,
                            None => {
                                let id = w
                                    .add_schema(&m.type_name, schema_encoding, &[])
                                    .map_err(mcap_err)?;
                                schemas.insert(skey, id);
                                id
                            }
                        }
                    };
                    let id = w
                        .add_channel(schema_id, &m.topic, &m.encoding, &BTreeMap::new())
                        .map_err(mcap_err)?;
                    channels.insert(key, id);
                    id
                }
            };
            let seq = sequences.entry(channel_id).or_insert(0);
            *seq += 1;
            let header = MessageHeader {
                channel_id,
                sequence: *seq,
                log_time: m.log_time_ns,
                publish_time: m.log_time_ns,
            };
            w.write_to_known_channel(&header, &m.data)
                .map_err(mcap_err)?;
            count(&m);
        }
    }
    w.finish().map_err(mcap_err)?;
    let mut sink = w.into_inner();
    let io = |source| LogError::Io {
        path: tmp.to_path_buf(),
        source,
    };
    sink.flush().map_err(io)?;
    sink.get_ref().sync_all().map_err(io)?;
    let damage = reader.damage();
    Ok(RepairReport {
        log: input.to_path_buf(),
        out: out.to_path_buf(),
        format: reader.format().to_string(),
        messages,
        topics: topics
            .into_iter()
            .map(|((name, type_name), count)| TopicCount {
                name,
                type_name,
                count,
            })
            .collect(),
        messages_lost: damage.iter().filter_map(|d| d.messages_lost).sum(),
        damage_unknown_loss: damage
            .iter()
            .filter(|d| d.messages_lost.is_none() && d.kind != "note")
            .count() as u64,
        skipped_bytes: reader.skipped_bytes(),
        damage,
    })
}
