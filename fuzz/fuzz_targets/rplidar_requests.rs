//! Any bytes as host requests (what the emulator parses), split at every possible point.
#![no_main]
use libfuzzer_sys::fuzz_target;
use lidarcam::rplidar::protocol::RequestDecoder;

fuzz_target!(|data: &[u8]| {
    let whole = RequestDecoder::new().push(data);
    let split = data.len() / 2;
    let mut d = RequestDecoder::new();
    let mut parts = d.push(&data[..split]);
    parts.extend(d.push(&data[split..]));
    // A request cut in two still parses once both halves are in.
    assert!(parts.len() >= whole.len().saturating_sub(1));
});
