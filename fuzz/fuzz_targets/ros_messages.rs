//! Any bytes as every message type, in both wire encodings: an error or a value, never a panic;
//! what decodes re-encodes to bytes that decode and re-encode identically.
#![no_main]
use libfuzzer_sys::fuzz_target;
use lidarcam::log::msgs::{
    CompressedImageMsg, ImageMsg, LaserScanMsg, OdometryMsg, RosMessage, TfMessage,
};

/// Byte-level idempotence (NaN-safe, unlike comparing values): what decodes, encodes to bytes
/// that decode and encode to the same bytes.
fn check<M: RosMessage>(data: &[u8]) {
    if let Ok(m) = M::from_cdr(data) {
        let once = m.to_cdr();
        let again = M::from_cdr(&once).expect("our own CDR decodes").to_cdr();
        assert_eq!(once, again);
    }
    if let Ok(m) = M::from_ros1(data) {
        let once = m.to_ros1(0);
        let again = M::from_ros1(&once)
            .expect("our own ROS 1 bytes decode")
            .to_ros1(0);
        assert_eq!(once, again);
    }
}

fuzz_target!(|data: &[u8]| {
    check::<LaserScanMsg>(data);
    check::<ImageMsg>(data);
    check::<CompressedImageMsg>(data);
    check::<TfMessage>(data);
    check::<OdometryMsg>(data);
});
