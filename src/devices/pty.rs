//! What every emulator shares: a pseudo-terminal behind a symlink that a driver opens like a
//! serial port, the faults a real line suffers, and writes that give up when nobody reads.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

use rand::Rng;
use serialport::{SerialPort, TTYPort};

/// Longest fault period or length, seconds (a day).
pub const MAX_FAULT_SECONDS: f64 = 86400.0;

/// The message of a thread's panic, from `JoinHandle::join`'s error.
pub(crate) fn panic_message(payload: Box<dyn std::any::Any + Send>) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".into())
}

/// Faults to inject, for tests of a driver's resilience.
#[derive(Debug, Clone, Default)]
pub struct Faults {
    /// Probability per written piece of data that a burst of 1-16 junk bytes goes first.
    pub junk_rate: f64,
    /// Probability that any one byte of data is dropped.
    pub drop_rate: f64,
    /// Every this many seconds of streaming, send nothing for `stall_for_s`.
    pub stall_every_s: Option<f64>,
    pub stall_for_s: f64,
    /// Every this many seconds, close the pseudo-terminal and remove the link; recreate both
    /// after `down_for_s`.
    pub hangup_every_s: Option<f64>,
    pub down_for_s: f64,
}

/// Bytes a fault added or took away.
#[derive(Debug, Clone, Copy, Default)]
pub struct FaultCounts {
    pub junk_bytes: u64,
    pub dropped_bytes: u64,
}

impl Faults {
    /// Why these faults cannot be injected, if they cannot: probabilities outside [0, 1],
    /// periods that are not positive and finite, lengths that are negative or not finite.
    /// (`Duration::from_secs_f64` panics on those, in the emulator's thread.)
    pub fn problem(&self) -> Option<String> {
        for (name, p) in [("junk rate", self.junk_rate), ("drop rate", self.drop_rate)] {
            if !(0.0..=1.0).contains(&p) {
                return Some(format!(
                    "the {name} must be a probability in [0, 1], got {p}"
                ));
            }
        }
        for (name, period) in [
            ("stall period", self.stall_every_s),
            ("hang-up period", self.hangup_every_s),
        ] {
            if let Some(s) = period
                && !(s.is_finite() && s > 0.0 && s <= MAX_FAULT_SECONDS)
            {
                return Some(format!(
                    "the {name} must be in (0, {MAX_FAULT_SECONDS}] seconds, got {s}"
                ));
            }
        }
        for (name, s) in [
            ("stall length", self.stall_for_s),
            ("down time", self.down_for_s),
        ] {
            if !(s.is_finite() && (0.0..=MAX_FAULT_SECONDS).contains(&s)) {
                return Some(format!(
                    "the {name} must be in [0, {MAX_FAULT_SECONDS}] seconds, got {s}"
                ));
            }
        }
        None
    }

    /// [`Faults::problem`] as the error an emulator's `spawn` returns.
    pub(crate) fn check(&self) -> std::io::Result<()> {
        match self.problem() {
            Some(p) => Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, p)),
            None => Ok(()),
        }
    }
    /// Applies the junk and drop faults to one piece of data about to be written.
    pub fn corrupt(&self, bytes: Vec<u8>, rng: &mut impl Rng) -> (Vec<u8>, FaultCounts) {
        let mut counts = FaultCounts::default();
        if self.junk_rate <= 0.0 && self.drop_rate <= 0.0 {
            return (bytes, counts);
        }
        let mut out = bytes;
        if rng.random::<f64>() < self.junk_rate {
            let at = rng.random_range(0..=out.len());
            let n = rng.random_range(1..=16);
            let junk: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            out.splice(at..at, junk);
            counts.junk_bytes = n as u64;
        }
        if self.drop_rate > 0.0 {
            let before = out.len();
            out.retain(|_| rng.random::<f64>() >= self.drop_rate);
            counts.dropped_bytes = (before - out.len()) as u64;
        }
        (out, counts)
    }
}

/// A pseudo-terminal with a symlink to its slave side. The emulator keeps its own slave handle
/// open so the master does not see a hang-up before a client connects.
pub struct Pty {
    pub master: TTYPort,
    _slave: TTYPort,
    link: PathBuf,
}

impl Pty {
    /// Opens a pseudo-terminal whose master reads time out after `read_timeout`, and links
    /// `link` to its slave (replacing whatever was there).
    pub fn open(link: &Path, read_timeout: Duration) -> std::io::Result<Pty> {
        let (mut master, slave) = TTYPort::pair().map_err(std::io::Error::other)?;
        master
            .set_timeout(read_timeout)
            .map_err(std::io::Error::other)?;
        let name = slave
            .name()
            .ok_or_else(|| std::io::Error::other("pseudo-terminal without a name"))?;
        let _ = std::fs::remove_file(link);
        std::os::unix::fs::symlink(&name, link)?;
        Ok(Pty {
            master,
            _slave: slave,
            link: link.to_path_buf(),
        })
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.link);
    }
}

/// Writes everything, giving up (the data is lost, as on a real line nobody reads) after a
/// few timeouts.
pub fn write_all(port: &mut TTYPort, mut bytes: &[u8]) -> std::io::Result<()> {
    let mut timeouts = 0;
    while !bytes.is_empty() {
        match port.write(bytes) {
            Ok(n) => bytes = &bytes[n..],
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut && timeouts < 20 => timeouts += 1,
            Err(e) => return Err(e),
        }
    }
    Ok(())
}
