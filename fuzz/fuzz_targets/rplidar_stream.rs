//! Any bytes through the capture decoder (device bytes with host requests interleaved), the
//! revolution assembler and the ROS conversion: no panic, and every sample plausible.
#![no_main]
use libfuzzer_sys::fuzz_target;
use lidarcam::rplidar::{decode_capture, to_laser_scan};

fuzz_target!(|data: &[u8]| {
    let decoded = decode_capture(data);
    assert!(decoded.stats.skipped_bytes <= data.len() as u64);
    for scan in &decoded.scans {
        for s in &scan.samples {
            assert!(s.angle_deg >= 0.0 && s.angle_deg < 360.0);
            assert!(s.distance_mm >= 0.0);
        }
        if let Some(ros) = to_laser_scan(&scan.samples, 1.0, 1e-4, 0.15, 12.0) {
            assert!(ros.ranges.len() <= lidarcam::rplidar::scan::MAX_SAMPLES_PER_SCAN);
            assert!(ros.angle_min.is_finite());
        }
    }
});
