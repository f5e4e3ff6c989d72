//! Damaged copies of real logs, and an account of what the undamaged log holds chunk by chunk,
//! read with the `mcap` crate's own reader (not ours), to check recovery against.

use std::collections::BTreeMap;
use std::ops::Range;

/// A message as compared across files: topic, log time, bytes.
pub type Msg = (String, u64, Vec<u8>);

/// One chunk of the undamaged log: where its record lies and the messages in it.
pub struct Chunk {
    pub record: Range<usize>,
    pub messages: Vec<Msg>,
}

/// The chunks of a finished MCAP log in file order, from its summary's chunk index.
pub fn chunks(bytes: &[u8]) -> Vec<Chunk> {
    let summary = mcap::read::Summary::read(bytes).unwrap().unwrap();
    let mut out: Vec<Chunk> = summary
        .chunk_indexes
        .iter()
        .map(|ix| {
            let start = ix.chunk_start_offset as usize;
            let messages = summary
                .stream_chunk(bytes, ix)
                .unwrap()
                .map(|m| {
                    let m = m.unwrap();
                    (m.channel.topic.clone(), m.log_time, m.data.into_owned())
                })
                .collect();
            Chunk {
                record: start..start + ix.chunk_length as usize,
                messages,
            }
        })
        .collect();
    out.sort_by_key(|c| c.record.start);
    out
}

/// Every message of an MCAP file as the `mcap` crate reads it (fails on damage).
pub fn mcap_messages(bytes: &[u8]) -> Vec<Msg> {
    mcap::MessageStream::new(bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            (m.channel.topic.clone(), m.log_time, m.data.into_owned())
        })
        .collect()
}

/// The messages of the chunks not in `lost`, in file order.
pub fn intact(chunks: &[Chunk], lost: impl Fn(usize) -> bool) -> Vec<Msg> {
    chunks
        .iter()
        .enumerate()
        .filter(|(i, _)| !lost(*i))
        .flat_map(|(_, c)| c.messages.iter().cloned())
        .collect()
}

/// Counts of each distinct message, for comparing collections whatever their order.
pub fn multiset(msgs: &[Msg]) -> BTreeMap<&Msg, usize> {
    let mut m = BTreeMap::new();
    for x in msgs {
        *m.entry(x).or_insert(0) += 1;
    }
    m
}

pub fn flip_bit(bytes: &[u8], at: usize, bit: u8) -> Vec<u8> {
    let mut b = bytes.to_vec();
    b[at] ^= 1 << bit;
    b
}

pub fn zeroed(bytes: &[u8], range: Range<usize>) -> Vec<u8> {
    let mut b = bytes.to_vec();
    b[range].fill(0);
    b
}

/// The file as a power cut leaves it: written up to `cut`, then `zeros` zero bytes (blocks the
/// file system allocated but never got data for).
pub fn zero_tail(bytes: &[u8], cut: usize, zeros: usize) -> Vec<u8> {
    let mut b = bytes[..cut].to_vec();
    b.resize(cut + zeros, 0);
    b
}

/// A byte flipped inside the summary section (after the data end record).
pub fn damaged_summary(bytes: &[u8]) -> Vec<u8> {
    let footer = bytes.len() - 8 - 29;
    let summary_start = u64::from_le_bytes(bytes[footer + 9..footer + 17].try_into().unwrap());
    flip_bit(bytes, summary_start as usize + 20, 3)
}

/// An MCAP file crafted to make a naive resync quadratic: after a bad record, a fake
/// uncompressed chunk header every 53 bytes, each consistent with itself, claiming to run to
/// the end of the file, with a CRC that does not match (so checking each costs a pass over the
/// rest of the file).
pub fn fake_chunk_chain(total: usize) -> Vec<u8> {
    let mut b = mcap::MAGIC.to_vec();
    b.push(0x00); // a reserved opcode: reading resynchronises from here
    b.extend(0u64.to_le_bytes());
    const HEAD: usize = 9 + 8 + 8 + 8 + 4 + 4 + 8;
    while b.len() + HEAD < total {
        let at = b.len();
        let body_len = (total - at - 9) as u64;
        let records_len = body_len - 40;
        b.push(0x06);
        b.extend(body_len.to_le_bytes());
        b.extend(0u64.to_le_bytes());
        b.extend(0u64.to_le_bytes());
        b.extend(records_len.to_le_bytes()); // uncompressed size = records length
        b.extend(0xDEAD_BEEFu32.to_le_bytes()); // a CRC, wrong
        b.extend(0u32.to_le_bytes()); // compression ""
        b.extend(records_len.to_le_bytes());
        b.extend([0x55; 53 - HEAD]);
    }
    b.resize(total, 0x55);
    b
}
