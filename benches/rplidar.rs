//! Decoding throughput of RPLiDAR streams on one core: `cargo bench --bench rplidar`.
//!
//! Streams are built once in memory (revolutions of a simulated room's distances, as the
//! emulator sends them) and decoded in 4 KiB pieces, as reads from a serial port arrive:
//! - standard nodes (0x81) with this crate's plausibility checks, then also cut into
//!   revolutions (the driver's whole path short of the ROS conversion);
//! - the same bytes through a framing-only loop with the SDK's checks (two bits a node), the
//!   floor any decoder pays, for comparison in the same run;
//! - legacy express capsules (0x82) and dense capsules (0x85);
//! - standard nodes with a burst of junk every 10 kB (resynchronisation cost).
//!
//! Figures are millions of samples per second (median of the runs). The machine is shared:
//! compare figures from one run.

use std::hint::black_box;
use std::time::Instant;

use lidarcam::rplidar::encode::{encode_dense_capsule, encode_express_capsule, encode_node};
use lidarcam::rplidar::protocol::{Descriptor, ans};
use lidarcam::rplidar::{ResponseDecoder, ScanAssembler};

const PIECE: usize = 4096;

fn distance_mm(i: usize) -> u16 {
    // A room-like profile: smooth walls with steps, some dropouts.
    if i.is_multiple_of(37) {
        0
    } else {
        800 + ((i * 7919) % 3000) as u16
    }
}

fn standard_stream(samples: usize, per_rev: usize) -> Vec<u8> {
    let mut out = Descriptor::looping(ans::MEASUREMENT, 5).encode().to_vec();
    for i in 0..samples {
        let k = i % per_rev;
        let angle_q6 = (k * 360 * 64 / per_rev) as u16;
        out.extend(encode_node(angle_q6, distance_mm(i) * 4, 15, k == 0));
    }
    out
}

fn capsule_stream(samples: usize, per_rev: usize, dense: bool) -> Vec<u8> {
    let per_capsule = if dense { 40 } else { 32 };
    let t = if dense {
        ans::DENSE_CAPSULED
    } else {
        ans::CAPSULED
    };
    let mut out = Descriptor::looping(t, 84).encode().to_vec();
    for c in 0..samples / per_capsule {
        let first = c * per_capsule;
        let start_q6 = ((first % per_rev) * 360 * 64 / per_rev) as u16;
        if dense {
            let d: [u16; 40] = std::array::from_fn(|j| distance_mm(first + j));
            out.extend(encode_dense_capsule(start_q6, c == 0, &d));
        } else {
            let d: [(u16, u8); 32] = std::array::from_fn(|j| (distance_mm(first + j), 0));
            out.extend(encode_express_capsule(start_q6, c == 0, &d));
        }
    }
    out
}

fn with_junk(stream: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(stream.len() + stream.len() / 1000);
    for (i, chunk) in stream.chunks(10_000).enumerate() {
        out.extend_from_slice(chunk);
        out.extend((0..7).map(|k| ((i * 31 + k * 17) % 251) as u8));
    }
    out
}

/// Decodes `bytes` in pieces; returns samples decoded (and revolutions, when assembling).
fn decode(bytes: &[u8], assemble: bool) -> (usize, usize) {
    let mut d = ResponseDecoder::new();
    let mut asm = ScanAssembler::new();
    let (mut samples, mut events) = (Vec::with_capacity(PIECE), Vec::new());
    let (mut total, mut revs) = (0, 0);
    for piece in bytes.chunks(PIECE) {
        d.push(piece, &mut samples, &mut events);
        total += samples.len();
        if assemble {
            for s in samples.drain(..) {
                if asm.push(s).is_some() {
                    revs += 1;
                }
            }
        } else {
            samples.clear();
        }
        events.clear();
    }
    (total, revs)
}

/// The SDK's checks alone: bit 0 != bit 1 of byte 0 and bit 0 of byte 1, nothing else.
fn framing_only(bytes: &[u8]) -> usize {
    let mut count = 0;
    let mut checksum = 0u32;
    let body = &bytes[7..];
    let mut i = 0;
    while i + 5 <= body.len() {
        let n = &body[i..i + 5];
        if (n[0] & 1) != ((n[0] >> 1) & 1) && n[1] & 1 == 1 {
            let angle = (u16::from_le_bytes([n[1], n[2]]) >> 1) as u32;
            let dist = u16::from_le_bytes([n[3], n[4]]) as u32;
            checksum = checksum.wrapping_add(angle ^ dist);
            count += 1;
            i += 5;
        } else {
            i += 1;
        }
    }
    black_box(checksum);
    count
}

fn rate(name: &str, reps: usize, samples_expected: usize, mut f: impl FnMut() -> usize) {
    let mut secs: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            let n = black_box(f());
            assert!(
                n + 64 >= samples_expected,
                "{name}: {n} of {samples_expected} samples"
            );
            t.elapsed().as_secs_f64()
        })
        .collect();
    secs.sort_by(f64::total_cmp);
    let med = secs[secs.len() / 2];
    println!(
        "{name:<52} {:>7.1} M samples/s  (best {:.1}, {reps} runs, {} samples)",
        samples_expected as f64 / med / 1e6,
        samples_expected as f64 / secs[0] / 1e6,
        samples_expected
    );
}

fn main() {
    let quick = !std::env::args().any(|a| a == "--bench");
    let (n, reps) = if quick { (200_000, 1) } else { (4_000_000, 9) };
    let per_rev = 727; // an A1 in express mode at 5.5 Hz
    let standard = standard_stream(n, per_rev / 2);
    let express = capsule_stream(n, per_rev, false);
    let dense = capsule_stream(n, 920, true);
    let junky = with_junk(&standard);
    println!("RPLiDAR stream decoding, one thread, {PIECE}-byte pieces");
    rate("standard 0x81, plausibility checks", reps, n, || {
        decode(&standard, false).0
    });
    rate("standard 0x81, checks + revolutions", reps, n, || {
        decode(&standard, true).0
    });
    rate(
        "standard 0x81, framing bits only (SDK's checks)",
        reps,
        n,
        || framing_only(&standard),
    );
    rate("express 0x82", reps, n - 64, || decode(&express, false).0);
    rate("express 0x82 + revolutions", reps, n - 64, || {
        decode(&express, true).0
    });
    rate("dense 0x85", reps, n - 80, || decode(&dense, false).0);
    rate(
        "standard 0x81 with 7 junk bytes every 10 kB",
        reps,
        n - n / 2000 * 8,
        || decode(&junky, false).0,
    );
}
