//! Device-side encoding of loop records: what an RPLiDAR sends while scanning. Used by the
//! emulator and by tests; the inverse of [`crate::rplidar::stream`].

use crate::rplidar::protocol::xor_checksum;

/// One standard node (0x81): start flag, 6-bit quality, Q6 angle, Q2 distance.
pub fn encode_node(angle_q6: u16, distance_q2: u16, quality: u8, start: bool) -> [u8; 5] {
    let flags = if start { 0b01 } else { 0b10 };
    let b0 = ((quality & 0x3F) << 2) | flags;
    let a = ((angle_q6 << 1) | 1).to_le_bytes();
    let d = distance_q2.to_le_bytes();
    [b0, a[0], a[1], d[0], d[1]]
}

/// Writes the capsule sync nibbles and checksum over bytes 2.. (both capsule types).
fn seal_capsule(rec: &mut [u8]) {
    let cs = xor_checksum(&rec[2..]);
    rec[0] = 0xA0 | (cs & 0x0F);
    rec[1] = 0x50 | (cs >> 4);
}

/// One legacy express capsule (0x82): 32 samples as `(distance_mm, offset_q3)`, offsets in
/// eighths of a degree (0..64) subtracted from the interpolated angle by the decoder.
pub fn encode_express_capsule(
    start_q6: u16,
    new_scan: bool,
    samples: &[(u16, u8); 32],
) -> [u8; 84] {
    let mut rec = [0u8; 84];
    let start = (start_q6 & 0x7FFF) | if new_scan { 0x8000 } else { 0 };
    rec[2..4].copy_from_slice(&start.to_le_bytes());
    for cabin in 0..16 {
        let (d1, o1) = samples[2 * cabin];
        let (d2, o2) = samples[2 * cabin + 1];
        let w1 = ((d1.min(16383) << 2) & 0xFFFC) | ((o1 as u16 >> 4) & 3);
        let w2 = ((d2.min(16383) << 2) & 0xFFFC) | ((o2 as u16 >> 4) & 3);
        let c = &mut rec[4 + cabin * 5..4 + cabin * 5 + 5];
        c[0..2].copy_from_slice(&w1.to_le_bytes());
        c[2..4].copy_from_slice(&w2.to_le_bytes());
        c[4] = (o1 & 0x0F) | ((o2 & 0x0F) << 4);
    }
    seal_capsule(&mut rec);
    rec
}

/// One dense capsule (0x85): 40 distances in millimetres.
pub fn encode_dense_capsule(start_q6: u16, new_scan: bool, distances_mm: &[u16; 40]) -> [u8; 84] {
    let mut rec = [0u8; 84];
    let start = (start_q6 & 0x7FFF) | if new_scan { 0x8000 } else { 0 };
    rec[2..4].copy_from_slice(&start.to_le_bytes());
    for (i, d) in distances_mm.iter().enumerate() {
        rec[4 + 2 * i..6 + 2 * i].copy_from_slice(&d.to_le_bytes());
    }
    seal_capsule(&mut rec);
    rec
}
