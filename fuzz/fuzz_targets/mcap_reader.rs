//! Any bytes after the MCAP magic through the log reader: no panic, damage accounted for.
#![no_main]
use std::io::Cursor;
use std::path::Path;

use libfuzzer_sys::fuzz_target;
use lidarcam::log::McapReader;
use lidarcam::log::reader::decode_scan;

fuzz_target!(|data: &[u8]| {
    let mut bytes = mcap::MAGIC.to_vec();
    bytes.extend_from_slice(data);
    let len = bytes.len() as u64;
    let Ok(mut r) = McapReader::from_reader(Cursor::new(bytes), len, Path::new("fuzz.mcap")) else {
        return;
    };
    while let Some(m) = r.next_message() {
        let _ = decode_scan(&m);
    }
    assert!(r.skipped_bytes() <= len);
});
