//! The RPLiDAR protocol, sans I/O: requests and replies ([`protocol`]), the device byte stream
//! with resynchronisation ([`stream`]), revolutions and their ROS form ([`scan`]), and the
//! device side of scanning ([`encode`]) for the emulator and tests.
//!
//! Facts: `shared/reference/rplidar-protocol.md`. The serial driver and the emulator live in
//! [`crate::devices`]; offline decoding of captures is [`decode_capture`].

pub mod encode;
pub mod protocol;
pub mod scan;
pub mod stream;

pub use protocol::{DeviceInfo, Health, ScanMode};
pub use scan::{ScanAssembler, to_laser_scan};
pub use stream::{DecodeStats, Event, ResponseDecoder, Sample};

/// One revolution decoded from a capture, in the device's clockwise degrees and order.
#[derive(Debug, Clone, PartialEq)]
pub struct CapturedScan {
    pub samples: Vec<Sample>,
    /// Byte offset in the capture where the revolution's last sample ended (roughly).
    pub end_offset: u64,
}

/// What an offline decode of a byte capture found.
#[derive(Debug, Clone, Default)]
pub struct CaptureDecode {
    pub scans: Vec<CapturedScan>,
    pub events: Vec<Event>,
    pub stats: DecodeStats,
}

/// Decodes a raw capture of a session (device bytes, with host requests possibly interleaved):
/// every revolution it holds, the replies and commands, and counts of what was skipped.
pub fn decode_capture(bytes: &[u8]) -> CaptureDecode {
    let mut decoder = ResponseDecoder::for_capture();
    let mut assembler = ScanAssembler::new();
    let mut out = CaptureDecode::default();
    let mut samples = Vec::new();
    // Feed in pieces so that loop starts and commands reset the assembler at the right place;
    // the last piece (`None`) flushes what the stream left unfinished.
    for chunk in bytes.chunks(4096).map(Some).chain([None]) {
        let mut events = Vec::new();
        match chunk {
            Some(c) => decoder.push(c, &mut samples, &mut events),
            None => decoder.finish(&mut samples, &mut events),
        }
        collect(
            &mut assembler,
            &mut samples,
            &events,
            decoder.offset(),
            &mut out,
        );
        out.events.extend(events);
    }
    out.stats = decoder.stats;
    out
}

fn collect(
    assembler: &mut ScanAssembler,
    samples: &mut Vec<Sample>,
    events: &[Event],
    offset: u64,
    out: &mut CaptureDecode,
) {
    // A new loop or a host command ends the revolution in progress, as a device restart does:
    // reset the assembler exactly where it happened in the sample sequence.
    let mut resets: Vec<usize> = events
        .iter()
        .filter_map(|e| match e {
            Event::LoopStarted { at_sample, .. } | Event::Command { at_sample, .. } => {
                Some(*at_sample)
            }
            Event::Reply { .. } => None,
        })
        .collect();
    resets.sort_unstable();
    let mut next_reset = resets.into_iter().peekable();
    for (i, s) in samples.drain(..).enumerate() {
        while next_reset.peek().is_some_and(|&r| r <= i) {
            next_reset.next();
            assembler.reset();
        }
        if let Some(scan) = assembler.push(s) {
            out.scans.push(CapturedScan {
                samples: scan,
                end_offset: offset,
            });
        }
    }
    if next_reset.next().is_some() {
        assembler.reset();
    }
}
