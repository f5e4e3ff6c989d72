//! Any bytes after the ROS 1 bag magic through the bag reader: no panic.
#![no_main]
use std::io::Cursor;

use libfuzzer_sys::fuzz_target;
use lidarcam::log::msgs::LaserScanMsg;
use lidarcam::log::rosbag1::{BagReader, MAGIC};

fuzz_target!(|data: &[u8]| {
    let mut bytes = MAGIC.to_vec();
    bytes.extend_from_slice(data);
    let Ok(reader) = BagReader::new(Cursor::new(bytes)) else {
        return;
    };
    for m in reader.take(10_000).flatten() {
        let _ = m.decode::<LaserScanMsg>();
    }
});
