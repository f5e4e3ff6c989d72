//! Shared fixtures: small simulated sessions, cached per seed within the test binary.

use std::sync::{Arc, Mutex, OnceLock};

use lidarcam::rig::{Rig, default_rig};
use lidarcam::sim::{SimulatedSession, VBoardSessionConfig, simulate_vboard_session};

pub fn rig() -> Rig {
    default_rig()
}

/// A simulated session of `poses` poses for `seed`, simulated once per test binary.
pub fn session(poses: usize, seed: u64) -> Arc<SimulatedSession> {
    static CACHE: OnceLock<Mutex<Vec<((usize, u64), Arc<SimulatedSession>)>>> = OnceLock::new();
    let cache = CACHE.get_or_init(|| Mutex::new(Vec::new()));
    if let Some((_, s)) = cache
        .lock()
        .unwrap()
        .iter()
        .find(|(k, _)| *k == (poses, seed))
    {
        return s.clone();
    }
    let s =
        Arc::new(simulate_vboard_session(&rig(), &VBoardSessionConfig::new(poses, seed)).unwrap());
    cache.lock().unwrap().push(((poses, seed), s.clone()));
    s
}

/// Runs the `lidarcam` binary: (success, stdout, stderr).
pub fn lidarcam(args: &[&str]) -> (bool, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lidarcam"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

/// A fresh path for a pseudo-terminal link, unique to this process and `name`.
pub fn link_path(name: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!("lidarcam-{}-{name}", std::process::id()))
}

/// Held by every integration test, so that they run one at a time: the device tests time an
/// emulator over a pseudo-terminal, and a starved emulator loses bytes the way a faulty line
/// does, which they count; the heavy tests (simulation, calibration, mapping) use both cores
/// on their own anyway.
pub fn cpu_exclusive() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// The entry of a `calibrate vboard --json` report's `skipped` array for `pose`, checked to
/// name the pose's image (ending in `image_suffix`) and a reason holding `reason_word`.
pub fn assert_pose_skipped<'a>(
    report: &'a serde_json::Value,
    pose: u64,
    image_suffix: &str,
    reason_word: &str,
) -> &'a serde_json::Value {
    let entry = report["skipped"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["pose"] == pose)
        .unwrap_or_else(|| panic!("pose {pose} not skipped: {report}"));
    assert!(
        entry["image"].as_str().unwrap().ends_with(image_suffix),
        "{entry}"
    );
    assert!(
        entry["reason"].as_str().unwrap().contains(reason_word),
        "{entry}"
    );
    entry
}

/// A `lidarcam` child process whose peak memory and run time are measured: stdin empty, the
/// output pipes read on threads (a chatty child never blocks on a full pipe).
pub struct Measured {
    child: std::process::Child,
    started: std::time::Instant,
    out: std::thread::JoinHandle<String>,
    err: std::thread::JoinHandle<String>,
}

/// How a [`Measured`] run ended.
pub struct MeasuredOutcome {
    /// Exited with status 0.
    pub ok: bool,
    /// Exited by a signal (a crash, or killed past its deadline).
    pub signalled: bool,
    /// Still running at the deadline: killed.
    pub timed_out: bool,
    pub stdout: String,
    pub stderr: String,
    /// Peak resident memory, kB (`ru_maxrss` from `wait4`).
    pub peak_kb: i64,
    pub seconds: f64,
}

impl Measured {
    pub fn spawn(args: &[&str]) -> Measured {
        use std::process::{Command, Stdio};
        let mut child = Command::new(env!("CARGO_BIN_EXE_lidarcam"))
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let reader = |mut r: Box<dyn std::io::Read + Send>| {
            std::thread::spawn(move || {
                let mut s = String::new();
                r.read_to_string(&mut s).ok();
                s
            })
        };
        let out = reader(Box::new(child.stdout.take().unwrap()));
        let err = reader(Box::new(child.stderr.take().unwrap()));
        Measured {
            child,
            started: std::time::Instant::now(),
            out,
            err,
        }
    }

    /// Waits for the child, killing it once `deadline` has passed since it started.
    pub fn finish(mut self, deadline: std::time::Duration) -> MeasuredOutcome {
        let pid = self.child.id() as libc::pid_t;
        let mut status = 0;
        // SAFETY: a zeroed rusage is a valid out-parameter; `pid` is our own child, reaped
        // here (and not by `Child::wait`) so that its resource usage is ours to read.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        let mut timed_out = false;
        loop {
            let r = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, &mut usage) };
            assert!(r >= 0, "wait4 failed");
            if r == pid {
                break;
            }
            if !timed_out && self.started.elapsed() > deadline {
                timed_out = true;
                let _ = self.child.kill();
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let seconds = self.started.elapsed().as_secs_f64();
        MeasuredOutcome {
            ok: libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0,
            signalled: libc::WIFSIGNALED(status),
            timed_out,
            stdout: self.out.join().unwrap(),
            stderr: self.err.join().unwrap(),
            peak_kb: usage.ru_maxrss,
            seconds,
        }
    }
}
