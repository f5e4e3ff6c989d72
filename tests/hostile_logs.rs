//! Damaged logs (issue 14): every intact message of a damaged log is read and `log repair`
//! writes exactly those; what is lost is reported with its cause; nothing damaged is handed
//! out; resynchronisation is linear. The damaged files are copies of a log `sim drive` writes
//! (and of the ROS 1 fixture), damaged by `tests/hostile/logs.rs`.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use lidarcam::log::{LogReader, McapReader};
use lidarcam::rig::default_rig;
use lidarcam::sim::drive::{DriveConfig, simulate_drive};

use crate::common::lidarcam;
use crate::end_to_end::tempdir;

#[path = "hostile/logs.rs"]
mod damage;
use damage::Msg;

/// A `sim drive` log of several chunks (written once per test run): chunks close at 1 MiB,
/// so its 16 camera frames of about 440 kB make six (PNG frames: the linear camera's; the
/// realistic camera's JPEG frames would fit in one chunk).
fn drive_log() -> &'static (PathBuf, Vec<u8>) {
    static LOG: OnceLock<(PathBuf, Vec<u8>)> = OnceLock::new();
    LOG.get_or_init(|| {
        let dir = tempdir("hostile-drive");
        let path = dir.join("drive.mcap");
        let mut cfg = DriveConfig::new(3.0, 4);
        cfg.camera_fps = 5.0;
        cfg.camera_profile = lidarcam::sim::camera::CameraProfile::Linear;
        simulate_drive(&default_rig(), &cfg, &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        (path, bytes)
    })
}

/// Every message our reader hands out, with the reader for its damage.
fn read_all(path: &Path) -> (Vec<Msg>, LogReader) {
    let mut r = LogReader::open(path).unwrap();
    let mut out = Vec::new();
    while let Some(m) = r.next_message() {
        out.push((m.topic, m.log_time_ns, m.data));
    }
    (out, r)
}

/// Writes `bytes` as `name`, runs `log info --json` and `log repair --json` on it, and checks
/// that the reader, the repaired file (read with the `mcap` crate) and the reports all hold
/// exactly `expected`. Returns the `log info` JSON.
fn check_recovery(
    name: &str,
    bytes: &[u8],
    expected: &[Msg],
    lost: Option<u64>,
) -> serde_json::Value {
    let dir = tempdir("hostile-recovery");
    let path = dir.join(format!("{name}.mcap"));
    std::fs::write(&path, bytes).unwrap();
    let (got, _) = read_all(&path);
    assert_eq!(
        damage::multiset(&got),
        damage::multiset(expected),
        "{name}: read {} messages, {} intact",
        got.len(),
        expected.len()
    );
    let (ok, out, err) = lidarcam(&["log", "info", path.to_str().unwrap(), "--json"]);
    assert!(ok, "{name}: {err}");
    let info: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(info["messages"], expected.len() as u64, "{name}");
    assert!(
        !info["damage"].as_array().unwrap().is_empty(),
        "{name}: {info}"
    );
    if let Some(lost) = lost {
        assert_eq!(info["messages_lost"], lost, "{name}: {info}");
    }
    for d in info["damage"].as_array().unwrap() {
        for field in [
            "offset",
            "bytes",
            "kind",
            "message",
            "skipped_bytes",
            "messages_lost",
        ] {
            assert!(d.get(field).is_some(), "{name}: {d} lacks {field}");
        }
    }
    let repaired = dir.join(format!("{name}-repaired.mcap"));
    let (ok, out, err) = lidarcam(&[
        "log",
        "repair",
        path.to_str().unwrap(),
        repaired.to_str().unwrap(),
        "--json",
    ]);
    assert!(ok, "{name}: {err}");
    let report: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(report["messages"], expected.len() as u64, "{name}");
    assert_eq!(report["damage"], info["damage"], "{name}");
    let clean = std::fs::read(&repaired).unwrap();
    let back = damage::mcap_messages(&clean);
    assert_eq!(
        damage::multiset(&back),
        damage::multiset(expected),
        "{name}: repaired"
    );
    // The repaired log is clean: our reader finds no damage in it.
    let (_, r) = read_all(&repaired);
    assert!(r.damage().is_empty(), "{name}: {:?}", r.damage());
    info
}

#[test]
fn damaged_mcap_logs_keep_every_intact_message_and_repair_writes_exactly_those() {
    let _exclusive = crate::common::cpu_exclusive();
    let (_, bytes) = drive_log();
    let chunks = damage::chunks(bytes);
    assert!(chunks.len() >= 5, "{} chunks", chunks.len());
    let all = damage::mcap_messages(bytes);
    assert_eq!(
        all.len(),
        chunks.iter().map(|c| c.messages.len()).sum::<usize>()
    );
    let count = |i: usize| chunks[i].messages.len() as u64;

    // One flipped bit in the first chunk (which holds the first schemas and channels): only
    // that chunk is lost; channels come from the summary.
    let c0 = &chunks[0].record;
    let info = check_recovery(
        "flip-chunk0",
        &damage::flip_bit(bytes, (c0.start + c0.end) / 2, 5),
        &damage::intact(&chunks, |i| i == 0),
        Some(count(0)),
    );
    // A flip in zstd data fails either the decoder's checks or the chunk's CRC.
    let kind = info["damage"][0]["kind"].as_str().unwrap();
    assert!(kind == "chunk_crc" || kind == "chunk_unreadable", "{info}");
    assert_eq!(info["damage"][0]["offset"], c0.start as u64);

    // A zeroed chunk in the middle.
    let c2 = chunks[2].record.clone();
    let info = check_recovery(
        "zeroed-chunk",
        &damage::zeroed(bytes, c2.clone()),
        &damage::intact(&chunks, |i| i == 2),
        Some(count(2)),
    );
    assert_eq!(info["damage"][0]["offset"], c2.start as u64, "{info}");
    assert_eq!(info["damage"][0]["kind"], "zero_filled", "{info}");

    // A power cut: written into chunk 3, then 4 MiB of zeros. The summary is gone too.
    let c3 = chunks[3].record.clone();
    let cut = c3.start + (c3.end - c3.start) / 3;
    let zeros = 4 << 20;
    let info = check_recovery(
        "zero-tail",
        &damage::zero_tail(bytes, cut, zeros),
        &damage::intact(&chunks, |i| i >= 3),
        None,
    );
    let last = info["damage"].as_array().unwrap().last().unwrap().clone();
    assert_eq!(last["kind"], "zero_filled", "{info}");
    assert_eq!(last["offset"], c3.start as u64, "{info}");
    assert_eq!(
        last["bytes"],
        (cut + zeros - c3.start) as u64,
        "the real count: {info}"
    );

    // Cut short inside chunk 3.
    check_recovery(
        "truncated",
        &bytes[..cut],
        &damage::intact(&chunks, |i| i >= 3),
        None,
    );

    // A damaged summary: nothing lost, the damage said.
    let info = check_recovery("summary", &damage::damaged_summary(bytes), &all, Some(0));
    assert_eq!(info["damage"][0]["kind"], "summary", "{info}");

    // The first chunk damaged and no summary: channels defined only in chunk 0 are lost with
    // their messages (counted as such); every other message of the intact chunks is read.
    let both = damage::zero_tail(
        &damage::flip_bit(bytes, (c0.start + c0.end) / 2, 5),
        cut,
        zeros,
    );
    let dir = tempdir("hostile-recovery");
    let path = dir.join("flip0-tail.mcap");
    std::fs::write(&path, &both).unwrap();
    let (got, r) = read_all(&path);
    let intact = damage::intact(&chunks, |i| i == 0 || i >= 3);
    let in_intact = damage::multiset(&intact);
    for m in &got {
        assert!(
            in_intact.contains_key(m),
            "a message not in an intact chunk: {}",
            m.0
        );
    }
    let unknown: u64 = r
        .damage()
        .iter()
        .filter(|d| d.kind == "unknown_channel")
        .map(|d| d.messages_lost.unwrap())
        .sum();
    assert_eq!(
        got.len() as u64 + unknown,
        intact.len() as u64,
        "{:?}",
        r.damage()
    );
    // Our writer (the `mcap` crate) defines each channel once, in the first chunk that uses
    // it: with chunk 0 and the summary both gone, every channel first used there is lost.
    // Each such loss is its own entry, naming the channel, with a count.
    assert!(unknown > 0, "{:?}", r.damage());
    for d in r.damage().iter().filter(|d| d.kind == "unknown_channel") {
        assert!(d.message.contains("channel"), "{d:?}");
        assert!(d.messages_lost.unwrap() > 0, "{d:?}");
    }
}

#[test]
fn a_message_index_turned_message_by_one_bit_is_not_handed_out() {
    let _exclusive = crate::common::cpu_exclusive();
    // Found by fuzzing (`damaged_mcap`): bit 1 of a message index record's opcode (0x07)
    // makes it a message record (0x05) between chunks, whose bytes no CRC covers.
    let (_, bytes) = drive_log();
    let chunks = damage::chunks(bytes);
    let at = chunks[1].record.end;
    assert_eq!(bytes[at], 0x07, "a message index follows the chunk");
    let mut flipped = bytes.clone();
    flipped[at] ^= 0x02;
    let dir = tempdir("hostile-index-flip");
    let path = dir.join("flipped.mcap");
    std::fs::write(&path, &flipped).unwrap();
    let (got, r) = read_all(&path);
    assert_eq!(
        damage::multiset(&got),
        damage::multiset(&damage::mcap_messages(bytes)),
        "every message, and nothing else"
    );
    let damage = r.damage().to_vec();
    let d = damage
        .iter()
        .find(|d| d.offset == at as u64)
        .unwrap_or_else(|| panic!("{damage:?}"));
    assert_eq!(d.kind, "record", "{d:?}");
}

#[test]
fn resync_is_linear_on_a_crafted_log() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("hostile-resync");
    for (name, bytes) in [
        ("fake-chunks", damage::fake_chunk_chain(6 << 20)),
        // A chunk opcode and a plausible length every 9 bytes.
        ("chunk-headers", {
            let mut b = mcap::MAGIC.to_vec();
            while b.len() < 6 << 20 {
                b.push(0x06);
                b.extend((1u64 << 20).to_le_bytes());
            }
            b
        }),
    ] {
        let path = dir.join(format!("{name}.mcap"));
        std::fs::write(&path, &bytes).unwrap();
        let t = Instant::now();
        let mut r = McapReader::open(&path).unwrap();
        assert!(r.next_message().is_none());
        let took = t.elapsed();
        // A quadratic resync reads the rest of the file at each of ~10^5 candidates.
        assert!(took < Duration::from_secs(5), "{name}: {took:?}");
        assert!(
            r.resync_work() <= 8 * bytes.len() as u64 + (256 << 20),
            "{name}: {} bytes read verifying candidates",
            r.resync_work()
        );
        assert_eq!(
            r.skipped_bytes(),
            bytes.len() as u64 - 8,
            "{name}: {:?}",
            r.damage()
        );
    }
}

#[test]
fn a_long_zero_tail_is_skipped_fast_and_counted() {
    let _exclusive = crate::common::cpu_exclusive();
    let (_, bytes) = drive_log();
    let chunks = damage::chunks(bytes);
    let cut = chunks[2].record.end;
    let zeros = 64 << 20;
    let dir = tempdir("hostile-zeros");
    let path = dir.join("tail.mcap");
    std::fs::write(&path, damage::zero_tail(bytes, cut, zeros)).unwrap();
    let t = Instant::now();
    let (got, r) = read_all(&path);
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
    assert_eq!(got.len(), damage::intact(&chunks, |i| i > 2).len());
    let last = r.damage().last().unwrap().clone();
    assert_eq!(last.kind, "zero_filled", "{last:?}");
    // The message indexes after chunk 2 are read as records; the zeros start after them.
    assert!(
        last.bytes >= zeros as u64 && last.bytes < zeros as u64 + 4096,
        "{last:?}"
    );
}

#[test]
fn repair_refuses_its_input_under_any_name_and_leaves_no_temp_file() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("hostile-repair-paths");
    let log = dir.join("in.mcap");
    std::fs::write(&log, &drive_log().1).unwrap();
    let before = std::fs::read(&log).unwrap();
    let link = dir.join("link.mcap");
    let _ = std::fs::remove_file(&link);
    std::os::unix::fs::symlink(&log, &link).unwrap();
    let hard = dir.join("hard.mcap");
    let _ = std::fs::remove_file(&hard);
    std::fs::hard_link(&log, &hard).unwrap();
    std::fs::create_dir_all(dir.join("sub")).unwrap();
    let dotted = dir.join("sub/../in.mcap");
    for out in [&log, &link, &hard, &dotted] {
        let (ok, _, err) = lidarcam(&[
            "log",
            "repair",
            log.to_str().unwrap(),
            out.to_str().unwrap(),
        ]);
        assert!(!ok, "{}", out.display());
        assert!(err.contains("is the input"), "{err}");
    }
    // A rosbag2 directory: OUT inside it is refused.
    let bag = dir.join("bag");
    std::fs::create_dir_all(&bag).unwrap();
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/bags/mcap-zstd-message/metadata.yaml"),
        bag.join("metadata.yaml"),
    )
    .unwrap();
    let (ok, _, err) = lidarcam(&[
        "log",
        "repair",
        bag.to_str().unwrap(),
        bag.join("clean.mcap").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("inside the input"), "{err}");
    assert_eq!(
        std::fs::read(&log).unwrap(),
        before,
        "the input is untouched"
    );
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn damaged_bz2_chunks_of_a_ros1_bag_hand_out_nothing_damaged() {
    // bz2 always carries block CRCs. (The lz4 fixture's frames, written by python-lz4 with its
    // defaults, carry no content checksum: damage to their literals cannot be detected, and
    // this test fails on them. roslz4, which `rosbag record --lz4` uses, writes one.)
    let _exclusive = crate::common::cpu_exclusive();
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/bags/drive-bz2.bag");
    let (original, _) = read_all(&fixture);
    let mut bytes = std::fs::read(&fixture).unwrap();
    // Scribble over the middle of every other chunk's compressed data.
    let positions: Vec<usize> = bytes
        .windows(14)
        .enumerate()
        .filter(|(_, w)| w == b"compression=bz")
        .map(|(i, _)| i)
        .collect();
    assert!(positions.len() >= 4, "{} chunks", positions.len());
    for (k, &p) in positions.iter().enumerate().step_by(2) {
        let end = positions.get(k + 1).copied().unwrap_or(bytes.len());
        let mid = (p + end) / 2;
        for b in &mut bytes[mid..mid + 64] {
            *b ^= 0x5A;
        }
    }
    let dir = tempdir("hostile-bag");
    let path = dir.join("damaged-bz2.bag");
    std::fs::write(&path, &bytes).unwrap();
    let (got, r) = read_all(&path);
    let known = damage::multiset(&original);
    for m in &got {
        assert!(
            known.contains_key(m),
            "a damaged message handed out on {}",
            m.0
        );
    }
    let lost: u64 = r.damage().iter().filter_map(|d| d.messages_lost).sum();
    assert!(!got.is_empty() && got.len() < original.len());
    assert_eq!(
        got.len() as u64 + lost,
        original.len() as u64,
        "{:?}",
        r.damage()
    );
    // Repair writes those messages to a clean MCAP.
    let out = dir.join("repaired.mcap");
    let (ok, json, err) = lidarcam(&[
        "log",
        "repair",
        path.to_str().unwrap(),
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(ok, "{err}");
    let report: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(report["messages"], got.len() as u64);
    assert_eq!(report["messages_lost"], lost);
    let back = damage::mcap_messages(&std::fs::read(&out).unwrap());
    assert_eq!(damage::multiset(&back), damage::multiset(&got));
}
