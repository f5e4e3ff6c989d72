//! `lidarcam lidar ...`: talk to an RPLiDAR, emulate one, decode a capture.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use serde_json::json;

use lidarcam::devices::rplidar_emulator::{self, EmulatorConfig, Faults, NoReturnAngles};
use lidarcam::devices::{Rplidar, RplidarConfig};
use lidarcam::lidar2d::LidarModel;
use lidarcam::rig::Rig;
use lidarcam::rplidar::decode_capture;

use crate::cli::values::{MAX_RUN_SECONDS, count_in, number_in, positive_up_to, probability};
use crate::{parse_model, print_json};

/// Fastest serial line a USB adapter offers (the RPLiDAR S-series runs at 1 Mbaud).
pub const MAX_BAUD: u32 = 4_000_000;
/// Shortest period of a stall or hang-up: a link that is never up is a dead one.
pub const MIN_FAULT_PERIOD_S: f64 = 0.01;
/// Longest period or length of an injected fault, seconds (a day).
pub const MAX_FAULT_S: f64 = 86400.0;

#[derive(Subcommand)]
pub enum LidarCommand {
    /// Device information, health and scan modes.
    Info {
        #[arg(long)]
        port: String,
        #[arg(long, default_value_t = 115_200, value_parser = count_in(1u32, MAX_BAUD))]
        baud: u32,
        /// Give up after waiting this many seconds for the device's answers (identity,
        /// health, scan modes), saying which answer never came; the exit status is 1.
        #[arg(long, default_value_t = 10.0, value_parser = parse_timeout)]
        timeout: f64,
        #[arg(long)]
        json: bool,
    },
    /// Scan and print revolutions in the ROS LaserScan form.
    Scan {
        #[arg(long)]
        port: String,
        #[arg(long, default_value_t = 115_200, value_parser = count_in(1u32, MAX_BAUD))]
        baud: u32,
        /// Scan mode id or name (default: the typical mode if decodable, else the fastest
        /// decodable one).
        #[arg(long)]
        mode: Option<String>,
        /// Revolutions to read (1 to 100000).
        #[arg(long, default_value_t = 1, value_parser = count_in(1usize, 100_000))]
        count: usize,
        /// Also save every byte sent and received, in order, for `lidar decode`.
        #[arg(long)]
        capture: Option<PathBuf>,
        /// Give up after waiting this many seconds for the device's answers on connect, or for
        /// any one revolution (every scan restart and reconnection counted in); the
        /// revolutions read by then are printed, with why it gave up, and the exit status is 1.
        #[arg(long, default_value_t = 10.0, value_parser = parse_timeout)]
        timeout: f64,
        #[arg(long)]
        json: bool,
    },
    /// Decode a raw byte capture of a session offline (host commands may be interleaved).
    Decode {
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Behave like an RPLiDAR on a pseudo-terminal linked at PATH.
    Emulate {
        #[arg(long)]
        link: PathBuf,
        #[arg(long, value_parser = parse_model, default_value = "a1")]
        model: LidarModel,
        /// Place the LiDAR as this rig places LiDAR `--lidar` (and take its model).
        #[arg(long, requires = "lidar")]
        rig: Option<PathBuf>,
        #[arg(long, requires = "rig")]
        lidar: Option<String>,
        /// Serial number to report (up to 32 hex digits).
        #[arg(long)]
        serial: Option<String>,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Stop after this many seconds (default: until Ctrl-C; at most 30 days).
        #[arg(long, value_parser = positive_up_to(MAX_RUN_SECONDS))]
        duration: Option<f64>,
        /// Angle fields of standard nodes with no return: `scattered` (out of sequence by
        /// several to tens of degrees, as real A1 firmware sends them) or `exact`.
        #[arg(long, default_value = "scattered", value_parser = ["scattered", "exact"])]
        no_return_angles: String,
        /// Share of all nodes with no return (real A1 in a living room: 0.42); the room's own
        /// no-returns are made up to it, far returns lost first. 0 keeps the room's own.
        #[arg(long, default_value_t = 0.42, value_parser = number_in(0.0, 0.99))]
        no_return_share: f64,
        #[command(flatten)]
        faults: FaultArgs,
    },
}

/// Faults an emulator injects (the same for every device).
#[derive(clap::Args, Debug, Clone)]
pub struct FaultArgs {
    /// Probability per written piece of data of a junk burst (0 to 1).
    #[arg(long, default_value_t = 0.0, value_parser = probability)]
    pub junk_rate: f64,
    /// Probability that any byte of data is dropped (0 to 1).
    #[arg(long, default_value_t = 0.0, value_parser = probability)]
    pub drop_rate: f64,
    /// Stall (send nothing) every S seconds of streaming (0.01 to 86400)...
    #[arg(long, value_parser = number_in(MIN_FAULT_PERIOD_S, MAX_FAULT_S))]
    pub stall_every: Option<f64>,
    /// ...for this long (0 to 86400).
    #[arg(long, default_value_t = 3.0, value_parser = number_in(0.0, MAX_FAULT_S))]
    pub stall_for: f64,
    /// Hang up every S seconds (the link disappears; 0.01 to 86400)...
    #[arg(long, value_parser = number_in(MIN_FAULT_PERIOD_S, MAX_FAULT_S))]
    pub hangup_every: Option<f64>,
    /// ...and come back after this long (0 to 86400).
    #[arg(long, default_value_t = 1.0, value_parser = number_in(0.0, MAX_FAULT_S))]
    pub down_for: f64,
}

impl FaultArgs {
    pub fn faults(&self) -> Faults {
        Faults {
            junk_rate: self.junk_rate,
            drop_rate: self.drop_rate,
            stall_every_s: self.stall_every,
            stall_for_s: self.stall_for,
            hangup_every_s: self.hangup_every,
            down_for_s: self.down_for,
        }
    }
}

/// Waits until Ctrl-C, `duration` seconds or `ended()` (an emulator's thread that stopped).
pub fn wait_for(duration: Option<f64>, ended: impl Fn() -> bool) {
    let stop = interrupted();
    let start = Instant::now();
    while !stop.load(Ordering::SeqCst)
        && !ended()
        && duration.is_none_or(|d| start.elapsed().as_secs_f64() < d)
    {
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A `--timeout` in seconds: finite and positive.
pub fn parse_timeout(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(t) if t.is_finite() && t > 0.0 && t < 1e9 => Ok(t),
        Ok(t) => Err(format!("{t} is not a positive number of seconds")),
        Err(e) => Err(format!("`{s}`: {e}")),
    }
}

pub fn parse_serial(s: &str) -> Result<[u8; 16]> {
    let s = s.trim();
    if s.len() > 32 || !s.len().is_multiple_of(2) || !s.chars().all(|c| c.is_ascii_hexdigit()) {
        bail!("--serial must be up to 32 hex digits (an even number), got `{s}`");
    }
    let mut out = [0u8; 16];
    for (i, pair) in s.as_bytes().chunks(2).enumerate() {
        out[i] = u8::from_str_radix(std::str::from_utf8(pair)?, 16)?;
    }
    Ok(out)
}

/// A flag set by Ctrl-C (installed once per process).
pub fn interrupted() -> Arc<AtomicBool> {
    static FLAG: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();
    FLAG.get_or_init(|| {
        let flag = Arc::new(AtomicBool::new(false));
        let f = flag.clone();
        if let Err(e) = ctrlc::set_handler(move || f.store(true, Ordering::SeqCst)) {
            eprintln!("warning: cannot catch Ctrl-C: {e}");
        }
        flag
    })
    .clone()
}

/// Connects to the RPLiDAR at `port`, every wait of the driver bounded by `timeout_s`
/// (`--timeout`).
fn connect_within(port: &str, baud: u32, timeout_s: f64) -> Result<Rplidar> {
    let mut config = RplidarConfig::new(port, baud);
    config.wait_limit = Some(Duration::from_secs_f64(timeout_s));
    Ok(Rplidar::connect(config)?)
}

pub fn run(cmd: LidarCommand) -> Result<()> {
    match cmd {
        LidarCommand::Info {
            port,
            baud,
            timeout,
            json,
        } => {
            let mut lidar = connect_within(&port, baud, timeout)?;
            let health = lidar.health()?;
            let (modes, typical) = lidar.scan_modes()?;
            let info = lidar.info().clone();
            if json {
                print_json(&json!({
                    "port": port,
                    "baud": baud,
                    "model": info.model_name(),
                    "model_id": info.model,
                    "firmware": info.firmware(),
                    "hardware": info.hardware,
                    "serial": info.serial_hex(),
                    "health": health.status_name(),
                    "health_error_code": health.error_code,
                    "typical_mode": typical,
                    "scan_modes": modes.iter().map(|m| json!({
                        "id": m.id,
                        "name": m.name,
                        "answer_type": m.answer_type,
                        "us_per_sample": m.us_per_sample,
                        "max_distance_m": m.max_distance_m,
                        "decodable": m.is_decodable(),
                    })).collect::<Vec<_>>(),
                }))?;
            } else {
                println!("port      {port} at {baud} baud");
                println!("model     {} (0x{:02X})", info.model_name(), info.model);
                println!("firmware  {}", info.firmware());
                println!("hardware  {}", info.hardware);
                println!("serial    {}", info.serial_hex());
                println!("health    {health}");
                println!("scan modes (typical: {typical}):");
                for m in &modes {
                    println!(
                        "  {:>2} {:<12} answer 0x{:02X}  {:>7.2} us/sample  {:>5.1} m{}",
                        m.id,
                        m.name,
                        m.answer_type,
                        m.us_per_sample,
                        m.max_distance_m,
                        if m.is_decodable() {
                            ""
                        } else {
                            "  (not decoded here)"
                        }
                    );
                }
            }
        }
        LidarCommand::Scan {
            port,
            baud,
            mode,
            count,
            capture,
            timeout,
            json,
        } => {
            let mut lidar = connect_within(&port, baud, timeout)?;
            if let Some(path) = &capture {
                let file = std::fs::File::create(path)
                    .with_context(|| format!("creating {}", path.display()))?;
                lidar.set_capture(Box::new(std::io::BufWriter::new(file)));
            }
            lidar.set_interrupt(interrupted());
            let mode = lidar.choose_mode(mode.as_deref())?;
            lidar.start_scan(&mode)?;
            let mut scans = Vec::with_capacity(count.min(1 << 16));
            // A wait that gives up (or a device gone for good) ends the command with what it
            // has: the revolutions so far are still printed, then the error says why.
            let mut gave_up = None;
            for _ in 0..count {
                match lidar.next_scan() {
                    Ok(scan) => scans.push(scan),
                    Err(e) => {
                        gave_up = Some(e);
                        break;
                    }
                }
            }
            if let Err(e) = lidar.stop()
                && gave_up.is_none()
            {
                gave_up = Some(e);
            }
            let stats = lidar.stats();
            if json {
                print_json(&json!({
                    "mode": {"id": mode.id, "name": mode.name},
                    "scans": scans,
                    "stats": stats,
                    "requested": count,
                    "complete": gave_up.is_none(),
                    "gave_up": gave_up.as_ref().map(|e| e.to_string()),
                }))?;
            } else {
                println!(
                    "mode {} ({}), {} revolution(s)",
                    mode.id,
                    mode.name,
                    scans.len()
                );
                for s in &scans {
                    let valid = (0..s.ranges.len()).filter(|&i| s.is_valid(i)).count();
                    println!(
                        "  stamp {:.6}  {} rays, {} returns, angle_min {:.4} rad, increment {:.5} rad, time_increment {:.3e} s",
                        s.stamp,
                        s.ranges.len(),
                        valid,
                        s.angle_min,
                        s.angle_increment,
                        s.time_increment
                    );
                }
                println!(
                    "skipped {} bytes, {} resyncs",
                    stats.decode.skipped_bytes, stats.decode.resyncs
                );
            }
            if let Some(e) = gave_up {
                return Err(anyhow::Error::new(e)
                    .context(format!("{} of {count} revolution(s) read", scans.len())));
            }
        }
        LidarCommand::Decode { input, json } => {
            let bytes = lidarcam::input::read_bounded(&input, 1 << 30)
                .with_context(|| format!("reading {}", input.display()))?;
            let decoded = decode_capture(&bytes);
            if json {
                print_json(&json!({
                    "input": input,
                    "bytes": bytes.len(),
                    "scans": decoded.scans.iter().map(|s| json!({
                        "samples": s.samples.iter()
                            .map(|x| json!([x.angle_deg, x.distance_mm, x.quality]))
                            .collect::<Vec<_>>(),
                    })).collect::<Vec<_>>(),
                    "skipped_bytes": decoded.stats.skipped_bytes,
                    "resyncs": decoded.stats.resyncs,
                    "checksum_errors": decoded.stats.checksum_errors,
                    "implausible_records": decoded.stats.implausible_records,
                    "undecoded_records": decoded.stats.undecoded_records,
                    "samples": decoded.stats.samples,
                }))?;
            } else {
                println!(
                    "{}: {} bytes, {} revolutions, {} samples",
                    input.display(),
                    bytes.len(),
                    decoded.scans.len(),
                    decoded.stats.samples
                );
                for (i, s) in decoded.scans.iter().enumerate() {
                    let valid = s.samples.iter().filter(|x| x.distance_mm > 0.0).count();
                    println!("  scan {i}: {} samples, {valid} returns", s.samples.len());
                }
                println!(
                    "skipped {} bytes, {} resyncs, {} checksum errors, {} implausible records",
                    decoded.stats.skipped_bytes,
                    decoded.stats.resyncs,
                    decoded.stats.checksum_errors,
                    decoded.stats.implausible_records
                );
            }
            // What was found is printed either way; a capture without one sample is no
            // capture of an RPLiDAR (empty, the wrong file, a line at the wrong baud rate).
            anyhow::ensure!(
                decoded.stats.samples > 0,
                "{}: no RPLiDAR sample in its {} bytes ({} skipped as not RPLiDAR data): is it a \
                 capture (`lidar scan --capture`, `record --capture-dir`)?",
                input.display(),
                bytes.len(),
                decoded.stats.skipped_bytes
            );
        }
        LidarCommand::Emulate {
            link,
            model,
            rig,
            lidar,
            serial,
            seed,
            duration,
            no_return_angles,
            no_return_share,
            faults,
        } => {
            let mut config = EmulatorConfig::new(&link, model);
            config.no_returns.share = no_return_share;
            config.no_returns.angles = if no_return_angles == "exact" {
                NoReturnAngles::Exact
            } else {
                NoReturnAngles::Scattered
            };
            if let (Some(rig), Some(name)) = (rig, lidar) {
                let rig = Rig::load(&rig)?;
                let spec = rig
                    .lidars
                    .iter()
                    .find(|l| l.name == name)
                    .with_context(|| format!("the rig has no LiDAR named `{name}`"))?;
                config.model = spec.model;
                config.world_from_lidar = spec.base_from_lidar.to_pose()?;
            }
            if let Some(s) = serial {
                config.serial = parse_serial(&s)?;
            }
            config.seed = seed;
            config.faults = faults.faults();
            interrupted();
            let handle = rplidar_emulator::spawn(config)
                .with_context(|| format!("creating the pseudo-terminal at {}", link.display()))?;
            eprintln!(
                "emulating an RPLiDAR {} at {} (Ctrl-C to stop)",
                model.name(),
                link.display()
            );
            wait_for(duration, || handle.is_finished());
            let stats = handle
                .finish()
                .map_err(|m| anyhow::anyhow!("the RPLiDAR emulator failed: {m}"))?;
            eprintln!(
                "served {} requests, sent {} samples in {} revolutions, {} junk bytes, {} dropped, {} hang-ups",
                stats.requests,
                stats.samples_sent,
                stats.revolutions,
                stats.junk_bytes,
                stats.dropped_bytes,
                stats.hangups
            );
        }
    }
    Ok(())
}
