//! Log containers from an independent writer: the fixtures under tests/fixtures/bags/ were
//! written by the Python `rosbags` library (tools/make_bag_fixtures.py) from one simulated
//! drive: a bare MCAP file (the reference), rosbag2 directories (Humble's sqlite3 layout, MCAP
//! storage split in two files, zstd compression by file and by message), the Humble `.db3`
//! alone, and ROS 1 bags with lz4 and bz2 chunks. Each must read as the same messages, count
//! the same in `log info`, and map to the same objects; damaged copies read what they hold.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use lidarcam::log::LogMessage;
use lidarcam::log::msgs::{CompressedImageMsg, LaserScanMsg, OdometryMsg, RosMessage, TfMessage};
use lidarcam::log::reader::{LogReader, decode};
use lidarcam::rig::default_rig;
use lidarcam::sim::drive::exactly_calibrated_rig;

use crate::common::lidarcam;
use crate::end_to_end::tempdir;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/bags")
}

fn reference() -> PathBuf {
    fixtures().join("drive.mcap")
}

/// Every container of the same drive, with the `format` it reports.
fn containers() -> Vec<(PathBuf, &'static str)> {
    let f = fixtures();
    vec![
        (f.join("humble-sqlite3"), "rosbag2-sqlite3"),
        (f.join("humble-sqlite3/humble-sqlite3.db3"), "sqlite3"),
        (f.join("humble-sqlite3/metadata.yaml"), "rosbag2-sqlite3"),
        (f.join("mcap-split"), "rosbag2-mcap"),
        (f.join("sqlite3-zstd-file"), "rosbag2-sqlite3"),
        (f.join("mcap-zstd-message"), "rosbag2-mcap"),
        (f.join("drive-lz4.bag"), "ros1bag"),
        (f.join("drive-bz2.bag"), "ros1bag"),
    ]
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// All messages of a log, and its damage.
fn read(path: &Path) -> (Vec<LogMessage>, Vec<String>) {
    let mut r = LogReader::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let msgs: Vec<LogMessage> = r.by_ref().collect();
    let damage = r.damage().into_iter().map(|d| d.message).collect();
    (msgs, damage)
}

/// A message's content, decoded by type, so that ROS 1 and CDR encodings compare.
#[derive(Debug, PartialEq)]
enum Content {
    Scan(LaserScanMsg),
    Image(CompressedImageMsg),
    Odometry(Box<OdometryMsg>),
    Tf(TfMessage),
}

fn content(m: &LogMessage) -> Content {
    let what = || format!("{} at {} ns", m.topic, m.log_time_ns);
    match m.type_name.as_str() {
        LaserScanMsg::ROS2_TYPE => {
            Content::Scan(decode(m).unwrap_or_else(|e| panic!("{}: {e}", what())))
        }
        CompressedImageMsg::ROS2_TYPE => {
            Content::Image(decode(m).unwrap_or_else(|e| panic!("{}: {e}", what())))
        }
        OdometryMsg::ROS2_TYPE => Content::Odometry(Box::new(
            decode(m).unwrap_or_else(|e| panic!("{}: {e}", what())),
        )),
        TfMessage::ROS2_TYPE => {
            Content::Tf(decode(m).unwrap_or_else(|e| panic!("{}: {e}", what())))
        }
        other => panic!("{}: unexpected type {other}", what()),
    }
}

/// Messages by topic, each topic's in the order read.
fn by_topic(msgs: &[LogMessage]) -> BTreeMap<&str, Vec<&LogMessage>> {
    let mut out: BTreeMap<&str, Vec<&LogMessage>> = BTreeMap::new();
    for m in msgs {
        out.entry(m.topic.as_str()).or_default().push(m);
    }
    out
}

/// The reference's messages, read once.
fn reference_messages() -> &'static [LogMessage] {
    static REF: OnceLock<Vec<LogMessage>> = OnceLock::new();
    REF.get_or_init(|| {
        let (msgs, damage) = read(&reference());
        assert!(damage.is_empty(), "{damage:?}");
        msgs
    })
}

#[test]
fn every_container_holds_the_messages_of_the_mcap_it_came_from() {
    let _exclusive = crate::common::cpu_exclusive();
    let want = reference_messages();
    // The drive: two LiDARs, a camera with JPEG frames, odometry, tf.
    let topics = by_topic(want);
    assert_eq!(topics.len(), 6, "{:?}", topics.keys());
    assert!(topics["/camera/image_raw/compressed"].len() > 10);
    let Content::Image(frame) = content(topics["/camera/image_raw/compressed"][0]) else {
        unreachable!()
    };
    assert_eq!(frame.format, "jpeg");
    assert_eq!(&frame.data[..2], &[0xFF, 0xD8], "a JPEG stream");

    for (path, format) in containers() {
        let r = LogReader::open(&path).unwrap();
        assert_eq!(r.format(), format, "{}", path.display());
        let (got, damage) = read(&path);
        assert!(damage.is_empty(), "{}: {damage:?}", path.display());
        assert_eq!(got.len(), want.len(), "{}", path.display());
        assert!(
            got.windows(2).all(|w| w[0].log_time_ns <= w[1].log_time_ns),
            "{}: in time order",
            path.display()
        );
        let ros1 = format == "ros1bag";
        for (topic, want) in by_topic(want) {
            let got = &by_topic(&got)[topic];
            assert_eq!(got.len(), want.len(), "{}: {topic}", path.display());
            for (g, w) in got.iter().zip(&want) {
                assert_eq!(
                    (g.log_time_ns, &g.type_name),
                    (w.log_time_ns, &w.type_name),
                    "{}: {topic}",
                    path.display()
                );
                if ros1 {
                    assert_eq!(g.encoding, "ros1");
                    assert_eq!(content(g), content(w), "{}: {topic}", path.display());
                } else {
                    // The same CDR bytes, whatever the storage or compression.
                    assert_eq!(g.encoding, "cdr");
                    assert!(
                        g.data == w.data,
                        "{}: {topic} at {}",
                        path.display(),
                        g.log_time_ns
                    );
                }
            }
        }
    }
}

fn info(path: &Path) -> serde_json::Value {
    let (ok, out, err) = lidarcam(&["log", "info", s(path), "--json"]);
    assert!(ok, "{}: {err}", path.display());
    serde_json::from_str(&out).unwrap()
}

#[test]
fn log_info_counts_the_same_topics_in_every_container() {
    let _exclusive = crate::common::cpu_exclusive();
    let want = info(&reference());
    assert_eq!(want["format"], "mcap");
    let n = reference_messages().len() as u64;
    assert_eq!(want["messages"], n);
    for (path, format) in containers() {
        let got = info(&path);
        assert_eq!(got["format"], format, "{}", path.display());
        for key in ["topics", "messages", "start", "end", "skipped_bytes"] {
            assert_eq!(got[key], want[key], "{}: {key}", path.display());
        }
        assert_eq!(got["damage"], serde_json::json!([]), "{}", path.display());
    }
}

/// The rig the drive was simulated with, exactly calibrated.
fn calibrated_rig() -> &'static PathBuf {
    static RIG: OnceLock<PathBuf> = OnceLock::new();
    RIG.get_or_init(|| {
        let rig = tempdir("bags-rig").join("calibrated.toml");
        exactly_calibrated_rig(&default_rig())
            .save(&rig, "exactly calibrated (test)")
            .unwrap();
        rig
    })
}

fn map(log: &Path, out: &Path) -> serde_json::Value {
    let (ok, stdout, err) = lidarcam(&[
        "map",
        "--rig",
        s(calibrated_rig()),
        "--log",
        s(log),
        "--out",
        s(out),
        "--json",
    ]);
    assert!(ok, "{}: {err}", log.display());
    serde_json::from_str(&stdout).unwrap()
}

#[test]
fn every_container_maps_to_the_same_objects() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("bags-map");
    let want = map(&reference(), &dir.join("reference"));
    let want_objects = want["objects"].as_array().unwrap();
    assert!(!want_objects.is_empty(), "the drive passes objects: {want}");
    // The bare .db3 is the directory's file; metadata.yaml opens the directory.
    for (i, (path, format)) in containers()
        .into_iter()
        .filter(|(p, _)| !p.ends_with("metadata.yaml"))
        .enumerate()
    {
        let got = map(&path, &dir.join(format!("c{i}")));
        assert_eq!(got["format"], format);
        assert_eq!(got["frames"], want["frames"], "{}", path.display());
        let objects = got["objects"].as_array().unwrap();
        assert_eq!(objects.len(), want_objects.len(), "{}", path.display());
        for (a, b) in objects.iter().zip(want_objects) {
            for k in 0..2 {
                let (pa, pb) = (
                    a["position_m"][k].as_f64().unwrap(),
                    b["position_m"][k].as_f64().unwrap(),
                );
                assert!((pa - pb).abs() < 1e-9, "{}: {a} vs {b}", path.display());
            }
        }
    }
}

/// A copy of a fixture bag directory, to damage.
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

/// `got` is a part of the reference: each message equal to the reference's at its time.
fn assert_part_of_reference(got: &[LogMessage]) {
    let want: BTreeMap<(u64, &str), &LogMessage> = reference_messages()
        .iter()
        .map(|m| ((m.log_time_ns, m.topic.as_str()), m))
        .collect();
    for g in got {
        let w = want[&(g.log_time_ns, g.topic.as_str())];
        assert!(g.data == w.data, "{} at {}", g.topic, g.log_time_ns);
    }
}

#[test]
fn a_truncated_db3_gives_the_rows_it_holds_and_names_itself() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("bags-db3-cut");
    let bytes = std::fs::read(fixtures().join("humble-sqlite3/humble-sqlite3.db3")).unwrap();
    let cut = dir.join("cut.db3");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let (got, damage) = read(&cut);
    let all = reference_messages().len();
    assert!(
        got.len() > all / 4 && got.len() < all,
        "{} of {all}",
        got.len()
    );
    assert_part_of_reference(&got);
    assert!(
        !damage.is_empty() && damage.iter().all(|d| d.contains("cut.db3")),
        "{damage:?}"
    );
    // The cut falls inside a page: that page is not read (SQLite would pad it with zeros).
    assert!(!(bytes.len() * 6 / 10).is_multiple_of(4096));
    assert!(damage[0].contains("partial page"), "{damage:?}");
    // And through the CLI, as damage in `log info`.
    let v = info(&cut);
    assert_eq!(v["format"], "sqlite3");
    assert_eq!(v["messages"], got.len() as u64);
    assert!(
        v["damage"][0]["message"]
            .as_str()
            .unwrap()
            .contains("cut.db3")
    );

    // Cut inside the header: nothing to read, a clear error naming the file.
    std::fs::write(&cut, &bytes[..60]).unwrap();
    let (ok, _, err) = lidarcam(&["log", "info", s(&cut)]);
    assert!(!ok);
    assert!(err.contains("cut.db3") && err.contains("sqlite3"), "{err}");
}

#[test]
fn a_split_bag_missing_a_file_or_its_metadata_reads_what_is_there() {
    let _exclusive = crate::common::cpu_exclusive();
    let all = reference_messages().len();

    // The second file of the split bag is gone: the first is read, both losses are named.
    let bag = tempdir("bags-split-missing");
    copy_dir(&fixtures().join("mcap-split"), &bag);
    std::fs::remove_file(bag.join("mcap-split_1.mcap")).unwrap();
    let (got, damage) = read(&bag);
    assert!(
        got.len() > all / 3 && got.len() < all,
        "{} of {all}",
        got.len()
    );
    assert_part_of_reference(&got);
    let text = damage.join("\n");
    assert!(
        text.contains("mcap-split_1.mcap") && text.contains("missing"),
        "{text}"
    );
    assert!(text.contains(&format!("message_count is {all}")), "{text}");

    // Without metadata.yaml (a recorder killed before writing it): every file is read.
    let bag = tempdir("bags-no-metadata");
    copy_dir(&fixtures().join("mcap-split"), &bag);
    std::fs::remove_file(bag.join("metadata.yaml")).unwrap();
    let (got, damage) = read(&bag);
    assert_eq!(got.len(), all);
    assert_part_of_reference(&got);
    assert_eq!(damage.len(), 1, "{damage:?}");
    assert!(damage[0].contains("metadata.yaml") && damage[0].contains("missing"));

    // A file the metadata does not list is read too, with a note.
    let bag = tempdir("bags-unlisted");
    copy_dir(&fixtures().join("mcap-split"), &bag);
    let listed = std::fs::read_to_string(bag.join("metadata.yaml")).unwrap();
    let meta = listed.replace("  - mcap-split_1.mcap\n", "");
    assert_ne!(meta, listed);
    std::fs::write(bag.join("metadata.yaml"), meta).unwrap();
    let (got, damage) = read(&bag);
    assert_eq!(got.len(), all);
    assert!(
        damage
            .iter()
            .any(|d| d.contains("mcap-split_1.mcap") && d.contains("not listed")),
        "{damage:?}"
    );

    // A directory that is no bag at all.
    let empty = tempdir("bags-empty");
    let (ok, _, err) = lidarcam(&["log", "info", s(&empty)]);
    assert!(!ok);
    assert!(
        err.contains("metadata.yaml") && err.contains("not a rosbag2 bag"),
        "{err}"
    );
}

#[test]
fn an_unknown_storage_or_compression_is_a_clear_error_naming_the_metadata() {
    let _exclusive = crate::common::cpu_exclusive();
    let cases = [
        (
            "storage_identifier: sqlite3",
            "storage_identifier: rosbag_v2",
            "`rosbag_v2`",
        ),
        ("compression_format: ''", "compression_format: lz4", "`lz4`"),
        (
            "rosbag2_bagfile_information:",
            "rosbag2_bagfile_information: [",
            "metadata",
        ),
    ];
    for (i, (from, to, says)) in cases.iter().enumerate() {
        let bag = tempdir(&format!("bags-unknown-{i}"));
        copy_dir(&fixtures().join("humble-sqlite3"), &bag);
        let meta = std::fs::read_to_string(bag.join("metadata.yaml")).unwrap();
        assert!(meta.contains(from), "{meta}");
        std::fs::write(bag.join("metadata.yaml"), meta.replace(from, to)).unwrap();
        let (ok, _, err) = lidarcam(&["log", "info", s(&bag)]);
        assert!(!ok, "{to}");
        assert!(
            err.contains(&format!("{}", bag.join("metadata.yaml").display())) && err.contains(says),
            "{to}: {err}"
        );
    }
}

#[test]
fn a_compressed_ros1_bag_cut_short_reads_its_complete_chunks() {
    let _exclusive = crate::common::cpu_exclusive();
    let all = reference_messages().len();
    let dir = tempdir("bags-ros1-cut");
    for name in ["drive-lz4.bag", "drive-bz2.bag"] {
        let bytes = std::fs::read(fixtures().join(name)).unwrap();
        let cut = dir.join(name);
        std::fs::write(&cut, &bytes[..bytes.len() * 7 / 10]).unwrap();
        let (got, damage) = read(&cut);
        assert!(
            got.len() > all / 3 && got.len() < all,
            "{name}: {} of {all}",
            got.len()
        );
        let want: BTreeMap<(u64, &str), &LogMessage> = reference_messages()
            .iter()
            .map(|m| ((m.log_time_ns, m.topic.as_str()), m))
            .collect();
        for g in &got {
            assert_eq!(
                content(g),
                content(want[&(g.log_time_ns, g.topic.as_str())])
            );
        }
        assert!(
            damage
                .iter()
                .any(|d| d.contains("past the end of the file")),
            "{name}: {damage:?}"
        );
    }
}

#[test]
fn a_file_compressed_bag_cut_short_reads_what_decompresses() {
    let _exclusive = crate::common::cpu_exclusive();
    let all = reference_messages().len();
    let bag = tempdir("bags-zstd-cut");
    copy_dir(&fixtures().join("sqlite3-zstd-file"), &bag);
    let file = bag.join("sqlite3-zstd-file.db3.zstd");
    let bytes = std::fs::read(&file).unwrap();
    std::fs::write(&file, &bytes[..bytes.len() * 7 / 10]).unwrap();
    let (got, damage) = read(&bag);
    assert!(
        got.len() > all / 4 && got.len() < all,
        "{} of {all}",
        got.len()
    );
    assert_part_of_reference(&got);
    let text = damage.join("\n");
    assert!(
        text.contains("sqlite3-zstd-file.db3.zstd") && text.contains("zstd"),
        "{text}"
    );
    // The decompressed copy is a temporary file, gone with the reader.
    let temp = std::env::temp_dir();
    let pid = std::process::id();
    let left: Vec<_> = std::fs::read_dir(&temp)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&format!("lidarcam-{pid}-")) && n.ends_with(".db3"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn split_files_are_merged_by_time_whatever_their_listed_order() {
    let _exclusive = crate::common::cpu_exclusive();
    let bag = tempdir("bags-split-reversed");
    copy_dir(&fixtures().join("mcap-split"), &bag);
    let meta = std::fs::read_to_string(bag.join("metadata.yaml")).unwrap();
    let swapped = meta.replace(
        "  - mcap-split_0.mcap\n  - mcap-split_1.mcap\n",
        "  - mcap-split_1.mcap\n  - mcap-split_0.mcap\n",
    );
    assert_ne!(swapped, meta);
    std::fs::write(bag.join("metadata.yaml"), swapped).unwrap();
    let (got, damage) = read(&bag);
    assert!(damage.is_empty(), "{damage:?}");
    let want = reference_messages();
    assert_eq!(got.len(), want.len());
    let key = |m: &LogMessage| (m.log_time_ns, m.topic.clone());
    assert!(got.windows(2).all(|w| w[0].log_time_ns <= w[1].log_time_ns));
    let mut a: Vec<_> = got.iter().map(key).collect();
    let mut b: Vec<_> = want.iter().map(key).collect();
    a.sort();
    b.sort();
    assert_eq!(a, b);
}

#[test]
fn export_scans_reads_a_rosbag2_directory_as_the_mcap() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("bags-export");
    let mut csvs = Vec::new();
    for (i, log) in [reference(), fixtures().join("humble-sqlite3")]
        .iter()
        .enumerate()
    {
        let csv = dir.join(format!("{i}.csv"));
        let (ok, _, err) = lidarcam(&[
            "log",
            "export-scans",
            s(log),
            "--topic",
            "/lidar_low/scan",
            "--csv",
            s(&csv),
        ]);
        assert!(ok, "{err}");
        csvs.push(std::fs::read_to_string(&csv).unwrap());
    }
    assert!(csvs[0].lines().count() > 1000);
    assert_eq!(csvs[0], csvs[1]);
}
