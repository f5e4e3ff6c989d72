//! A real log (the writer's own output, `seeds/mcap_reader/writer-output`) damaged as the fuzz
//! input says (bit flips, zeroed runs, cuts, zero tails), then read and repaired: no panic,
//! damage inside the file, and no message handed out that the undamaged log does not hold
//! (chunks are CRC-checked, so damage costs messages, never corrupts them).
#![no_main]
use std::io::Cursor;
use std::path::Path;

use libfuzzer_sys::fuzz_target;
use lidarcam::log::McapReader;

const SEED: &[u8] = include_bytes!("../seeds/mcap_reader/writer-output");

fn log_bytes() -> Vec<u8> {
    let mut b = mcap::MAGIC.to_vec();
    b.extend_from_slice(SEED);
    b
}

fn messages(bytes: Vec<u8>) -> Option<(Vec<(String, u64, Vec<u8>)>, McapReader<Cursor<Vec<u8>>>)> {
    let len = bytes.len() as u64;
    let mut r = McapReader::from_reader(Cursor::new(bytes), len, Path::new("fuzz.mcap")).ok()?;
    let mut out = Vec::new();
    while let Some(m) = r.next_mcap_message() {
        assert!(
            r.channel(m.channel_id).is_some(),
            "a message without its channel"
        );
        out.push((m.message.topic, m.message.log_time_ns, m.message.data));
    }
    Some((out, r))
}

fuzz_target!(|data: &[u8]| {
    let original = messages(log_bytes()).expect("the seed reads").0;
    let mut bytes = log_bytes();
    let mut zeroed = false;
    for op in data.chunks_exact(4) {
        let at = u16::from_le_bytes([op[1], op[2]]) as usize % bytes.len().max(1);
        match op[0] % 4 {
            0 => bytes[at] ^= 1 << (op[3] % 8),
            1 => {
                let end = (at + op[3] as usize).min(bytes.len());
                bytes[at..end].fill(0);
                zeroed = true;
            }
            2 => bytes.truncate(at.max(8)),
            _ => bytes.resize(bytes.len() + 64 * op[3] as usize, 0),
        }
        if bytes.is_empty() {
            return;
        }
    }
    let len = bytes.len() as u64;
    let Some((got, r)) = messages(bytes) else {
        return;
    };
    for d in r.damage() {
        assert!(
            d.offset <= len && d.bytes <= len,
            "{d:?} in a file of {len} bytes"
        );
    }
    assert!(r.skipped_bytes() <= len);
    // A zeroed run may clear a chunk's CRC field (0 means "no CRC"): then its bytes are not
    // verified, and only the no-panic properties hold.
    if !zeroed {
        for m in &got {
            assert!(
                original.contains(m),
                "a damaged message handed out on {}",
                m.0
            );
        }
    }
});
