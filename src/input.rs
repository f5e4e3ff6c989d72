//! Inputs that may not be regular files (a FIFO, `/dev/stdin` as a pipe, a device): opened
//! without blocking for ever, read whole with a size bound, or spooled to a file for the
//! seeking readers.

use std::fs::{File, OpenOptions};
use std::io::{self, Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// How long an input that is a FIFO may take to get a writer and its first bytes.
pub const STREAM_WAIT: Duration = Duration::from_secs(10);

/// Whether `path` is a FIFO or a pipe (as `/dev/stdin` is under `cat log | lidarcam ...`).
pub fn is_stream(path: &Path) -> bool {
    std::fs::metadata(path).is_ok_and(|m| m.file_type().is_fifo())
}

/// Opens `path` for reading. A FIFO is opened without blocking (a plain open waits for a
/// writer for ever) and then waited on for at most `wait` for its first bytes, or for a writer
/// that came and went; after that its reads block as usual.
pub fn open_for_reading(path: &Path, wait: Duration) -> io::Result<File> {
    if !is_stream(path) {
        return File::open(path);
    }
    let file = OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)?;
    let fd = file.as_raw_fd();
    let mut poll = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    let millis = wait.as_millis().min(i32::MAX as u128) as i32;
    // SAFETY: one valid pollfd for a descriptor this function owns.
    let ready = unsafe { libc::poll(&mut poll, 1, millis) };
    if ready < 0 {
        return Err(io::Error::last_os_error());
    }
    if ready == 0 {
        return Err(io::Error::new(
            io::ErrorKind::TimedOut,
            format!(
                "a FIFO that no program wrote to within {:.0} s (is its writer running?)",
                wait.as_secs_f64()
            ),
        ));
    }
    // SAFETY: F_GETFL/F_SETFL on a descriptor this function owns.
    unsafe {
        let flags = libc::fcntl(fd, libc::F_GETFL);
        if flags < 0 || libc::fcntl(fd, libc::F_SETFL, flags & !libc::O_NONBLOCK) < 0 {
            return Err(io::Error::last_os_error());
        }
    }
    Ok(file)
}

/// A streamed input copied to a temporary file, removed when this is dropped.
pub struct Spooled {
    pub path: PathBuf,
}

impl Drop for Spooled {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Copies the stream at `path` (a FIFO or pipe) into a temporary file, for readers that seek:
/// a log on stdin is read whole first. `accept` sees the first bytes (up to 16) and may refuse
/// the stream before the rest is read.
pub fn spool_stream(
    path: &Path,
    wait: Duration,
    accept: impl Fn(&[u8]) -> Result<(), String>,
) -> io::Result<Spooled> {
    let mut from = open_for_reading(path, wait)?;
    let mut head = [0u8; 16];
    let mut got = 0;
    while got < head.len() {
        match from.read(&mut head[got..])? {
            0 => break,
            n => got += n,
        }
    }
    accept(&head[..got]).map_err(io::Error::other)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "stream".into());
    let spooled = Spooled {
        path: std::env::temp_dir().join(format!("lidarcam-{}-{name}.spool", std::process::id())),
    };
    let mut to = File::create(&spooled.path)?;
    to.write_all(&head[..got])?;
    // A stream has no size to check first: the copy stops before it fills the disk.
    let mut guard = DiskGuard::new(&spooled.path, None);
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = match from.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
        guard.wrote(n as u64).map_err(|why| {
            io::Error::new(
                io::ErrorKind::StorageFull,
                format!("copying the stream to {}: {why}", spooled.path.display()),
            )
        })?;
        to.write_all(&buf[..n])?;
    }
    to.sync_all()?;
    Ok(spooled)
}

/// Space a spooled stream or a decompressed file leaves free on its disk: 1 GiB, so that
/// the user's own recordings on the same disk never run out of room because of lidarcam.
pub const KEEP_FREE_BYTES: u64 = 1 << 30;

/// Bytes free to an unprivileged writer on the file system holding `path`, `None` where the
/// system cannot say.
pub fn free_bytes(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
    // SAFETY: a NUL-terminated path and a zeroed statvfs the call fills in.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 {
        return None;
    }
    Some((st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
}

/// Watches a file being written from data whose size is not known before (a stream, a
/// decompression): refuses to go past `limit` bytes, or past the point where the file's disk
/// would have less than [`KEEP_FREE_BYTES`] free (checked every 64 MiB written).
pub struct DiskGuard {
    path: PathBuf,
    limit: Option<u64>,
    written: u64,
    next_check: u64,
}

impl DiskGuard {
    const CHECK_EVERY: u64 = 64 << 20;

    pub fn new(path: &Path, limit: Option<u64>) -> DiskGuard {
        DiskGuard {
            path: path.to_path_buf(),
            limit,
            written: 0,
            next_check: 0,
        }
    }

    /// Bytes written so far.
    pub fn written(&self) -> u64 {
        self.written
    }

    /// Counts `n` more bytes about to be written; `Err` says why they may not be.
    pub fn wrote(&mut self, n: u64) -> Result<(), String> {
        let total = self.written + n;
        if let Some(limit) = self.limit
            && total > limit
        {
            return Err(format!(
                "more than the {limit} bytes allowed ({} written)",
                self.written
            ));
        }
        if total >= self.next_check {
            if let Some(free) = free_bytes(&self.path)
                && free < KEEP_FREE_BYTES + n
            {
                return Err(format!(
                    "stopped after {} bytes with {free} bytes left free on the disk (at least \
                     {KEEP_FREE_BYTES} are kept free)",
                    self.written
                ));
            }
            self.next_check = total + Self::CHECK_EVERY;
        }
        self.written = total;
        Ok(())
    }
}

// Reading an input whole with a size bound, whatever it is: a regular file is read whole if it
// is no larger than the bound; a device, FIFO or stdin (`/dev/zero`, `<(cmd)`) is read up to
// the bound and refused past it, never until the machine runs out of memory.

/// The most read from an input that is not a regular file (its size is not known before):
/// 256 MiB, so `/dev/zero` costs a few hundred MiB at worst.
pub const MAX_STREAM_BYTES: u64 = 256 << 20;

/// Reads `path` whole, refusing more than `limit` bytes (with a message that gives both); an
/// input that is not a regular file is read up to `min(limit, MAX_STREAM_BYTES)`.
pub fn read_bounded(path: &Path, limit: u64) -> io::Result<Vec<u8>> {
    // A FIFO without a writer is waited on for `STREAM_WAIT`, not for ever.
    let file = open_for_reading(path, STREAM_WAIT)?;
    let meta = file.metadata()?;
    if meta.is_dir() {
        // The system's own wording ("Is a directory"), as a plain open of a folder gives it.
        return Err(io::Error::from_raw_os_error(libc::EISDIR));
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

    fn fifo(name: &str) -> PathBuf {
        let p = std::env::temp_dir().join(format!("lidarcam-input-{}-{name}", std::process::id()));
        let _ = std::fs::remove_file(&p);
        let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
        // SAFETY: a NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        p
    }

    #[test]
    fn the_disk_guard_stops_at_its_limit_and_knows_the_free_space() {
        let dir = std::env::temp_dir();
        let free = free_bytes(&dir).expect("statvfs of the temporary folder");
        assert!(free > 0);
        let mut g = DiskGuard::new(&dir, Some(100));
        g.wrote(60).unwrap();
        g.wrote(40).unwrap();
        let e = g.wrote(1).unwrap_err();
        assert!(e.contains("100 bytes allowed (100 written)"), "{e}");
        assert_eq!(g.written(), 100);
        // Without a limit, a write that would leave less than KEEP_FREE_BYTES is refused.
        let mut g = DiskGuard::new(&dir, None);
        let e = g.wrote(free).unwrap_err();
        assert!(e.contains("left free on the disk"), "{e}");
    }

    #[test]
    fn a_fifo_without_a_writer_times_out() {
        let p = fifo("nowriter");
        let t = std::time::Instant::now();
        let e = open_for_reading(&p, Duration::from_millis(300)).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::TimedOut);
        assert!(t.elapsed() < Duration::from_secs(3));
        assert!(e.to_string().contains("FIFO"), "{e}");
        std::fs::remove_file(p).ok();
    }

    #[test]
    fn a_fifo_with_a_writer_is_spooled_whole() {
        let p = fifo("writer");
        let data: Vec<u8> = (0..200_000u32).map(|i| (i * 7 % 251) as u8).collect();
        let (p2, d2) = (p.clone(), data.clone());
        let writer = std::thread::spawn(move || {
            std::fs::OpenOptions::new()
                .write(true)
                .open(&p2)
                .unwrap()
                .write_all(&d2)
                .unwrap();
        });
        let spooled = spool_stream(&p, Duration::from_secs(10), |head| {
            (head == &data[..16]).then_some(()).ok_or("bad head".into())
        })
        .unwrap();
        writer.join().unwrap();
        assert_eq!(std::fs::read(&spooled.path).unwrap(), data);
        let kept = spooled.path.clone();
        drop(spooled);
        assert!(!kept.exists());
        std::fs::remove_file(p).ok();
    }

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
