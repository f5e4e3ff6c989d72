//! Reading an input file with a size bound, whatever it is: a regular file is read whole if it
//! is no larger than the bound; a device, FIFO or stdin (`/dev/zero`, `<(cmd)`) is read up to
//! the bound and refused past it, never until the machine runs out of memory.

use std::io::{self, Read};
use std::path::Path;

/// The most read from an input that is not a regular file (its size is not known before):
/// 256 MiB, so `/dev/zero` costs a few hundred MiB at worst.
pub const MAX_STREAM_BYTES: u64 = 256 << 20;

/// Reads `path` whole, refusing more than `limit` bytes (with a message that gives both); an
/// input that is not a regular file is read up to `min(limit, MAX_STREAM_BYTES)`.
pub fn read_bounded(path: &Path, limit: u64) -> io::Result<Vec<u8>> {
    let file = std::fs::File::open(path)?;
    let meta = file.metadata()?;
    if meta.is_dir() {
        return Err(io::Error::new(
            io::ErrorKind::IsADirectory,
            "it is a folder, not a file",
        ));
    }
    if meta.is_file() && meta.len() > limit {
        return Err(io::Error::new(
            io::ErrorKind::FileTooLarge,
            format!(
                "the file is {} bytes, more than the {limit} bytes this input may have",
                meta.len()
            ),
        ));
    }
    let limit = if meta.is_file() {
        limit
    } else {
        limit.min(MAX_STREAM_BYTES)
    };
    let mut out = Vec::with_capacity(if meta.is_file() {
        meta.len() as usize
    } else {
        0
    });
    file.take(limit + 1).read_to_end(&mut out)?;
    if out.len() as u64 > limit {
        return Err(io::Error::new(
            io::ErrorKind::FileTooLarge,
            format!(
                "it is not a regular file and gave more than the {limit} bytes this input may have (it was read with that bound)"
            ),
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_are_read_up_to_the_bound_and_refused_past_it() {
        let e = read_bounded(Path::new("/dev/zero"), 1 << 20).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::FileTooLarge);
        assert!(e.to_string().contains("1048576 bytes"), "{e}");
        assert!(read_bounded(Path::new("/dev/null"), 10).unwrap().is_empty());
        let f = std::env::temp_dir().join(format!("lidarcam-input-{}", std::process::id()));
        std::fs::write(&f, [7u8; 100]).unwrap();
        assert_eq!(read_bounded(&f, 100).unwrap(), [7u8; 100]);
        let e = read_bounded(&f, 99).unwrap_err();
        assert!(e.to_string().contains("100 bytes, more than the 99"), "{e}");
        std::fs::remove_file(&f).unwrap();
    }
}
