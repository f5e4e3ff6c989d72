//! `lidarcam kobuki ...`: talk to a Kobuki base, or emulate one.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use serde_json::json;

use lidarcam::devices::kobuki::{Kobuki, KobukiConfig, KobukiError};
use lidarcam::devices::kobuki_emulator::{self, KobukiEmulatorConfig};
use lidarcam::kobuki::{HeadingSource, OdometryConfig, VelocityLimits};
use lidarcam::rig::Rig;

use crate::cli::lidar::{FaultArgs, interrupted, wait_for};
use crate::cli::values::{MAX_RUN_SECONDS, count_in, number_in, positive_up_to, probability};
use crate::print_json;

/// Hard bounds of `--linear` and `--angular`: beyond them a number is a typo, not a speed
/// to clamp (a Kobuki is rated 0.7 m/s and 180 deg/s).
const MAX_LINEAR_ARG_M_S: f64 = 10.0;
const MAX_ANGULAR_ARG_RAD_S: f64 = 20.0;

#[derive(Subcommand)]
pub enum KobukiCommand {
    /// Hardware and firmware versions, unique id, battery and charger.
    Info {
        #[arg(long)]
        port: String,
        #[arg(long)]
        json: bool,
    },
    /// Stream odometry poses (x, y, yaw in the odom frame, velocities), optionally driving.
    Odom {
        #[arg(long)]
        port: String,
        /// Stop after this many seconds (default: until Ctrl-C or --count; at most 30 days).
        #[arg(long, value_parser = positive_up_to(MAX_RUN_SECONDS))]
        duration: Option<f64>,
        /// Stop after this many poses.
        #[arg(long, value_parser = count_in(1usize, usize::MAX))]
        count: Option<usize>,
        /// Drive at this linear velocity meanwhile, m/s (stopped at the end): -10 to 10,
        /// then clamped to the base's `max_linear_m_s` (Kobuki: 0.7).
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true,
              value_parser = number_in(-MAX_LINEAR_ARG_M_S, MAX_LINEAR_ARG_M_S))]
        linear: f64,
        /// ...and this angular velocity, rad/s: -20 to 20, then clamped to the base's
        /// `max_angular_rad_s` (Kobuki: pi).
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true,
              value_parser = number_in(-MAX_ANGULAR_ARG_RAD_S, MAX_ANGULAR_ARG_RAD_S))]
        angular: f64,
        /// Take the base's velocity limits (`[base] max_linear_m_s`, `max_angular_rad_s`),
        /// wheel base and encoder scale from this rig (default: a Kobuki's).
        #[arg(long)]
        rig: Option<PathBuf>,
        /// Heading from the gyro (default, as kobuki_node) or the encoders.
        #[arg(long, value_parser = parse_heading, default_value = "gyro")]
        heading: HeadingSource,
        /// Print a line every N poses (50 Hz feedback: 10 prints 5 a second).
        #[arg(long, default_value_t = 10, value_parser = count_in(1usize, usize::MAX))]
        every: usize,
        /// Give up after this many seconds without a pose (silences and reconnections
        /// counted in): the poses read by then are printed, with why, and the exit status is 1.
        #[arg(long, default_value_t = 10.0, value_parser = crate::cli::lidar::parse_timeout)]
        timeout: f64,
        /// One JSON object at the end: every pose and the driver's counters.
        #[arg(long)]
        json: bool,
    },
    /// Behave like a Kobuki on a pseudo-terminal linked at PATH: 50 Hz feedback, answers to
    /// requests, simulated wheels that follow base-control commands.
    Emulate {
        #[arg(long)]
        link: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Stop after this many seconds (default: until Ctrl-C; at most 30 days).
        #[arg(long, value_parser = positive_up_to(MAX_RUN_SECONDS))]
        duration: Option<f64>,
        /// Fraction of wheel travel the ground does not take (0 to 1).
        #[arg(long, default_value_t = 0.0, value_parser = probability)]
        slip: f64,
        /// Relative noise of each wheel's speed (0 to 1).
        #[arg(long, default_value_t = 0.01, value_parser = probability)]
        wheel_noise: f64,
        #[command(flatten)]
        faults: FaultArgs,
    },
}

fn parse_heading(s: &str) -> Result<HeadingSource, String> {
    match s {
        "gyro" => Ok(HeadingSource::Gyro),
        "encoders" => Ok(HeadingSource::Encoders),
        _ => Err(format!("`{s}`: expected gyro or encoders")),
    }
}

pub fn run(cmd: KobukiCommand) -> Result<()> {
    match cmd {
        KobukiCommand::Info { port, json } => {
            let mut base = Kobuki::connect(KobukiConfig::new(&port))?;
            let info = base.info()?;
            let reading = base.next_odometry()?;
            let b = reading.basic;
            if json {
                print_json(&json!({
                    "port": port,
                    "hardware_version": info.hardware.to_string(),
                    "firmware_version": info.firmware.to_string(),
                    "udid": info.udid_hex(),
                    "battery_v": b.battery_v(),
                    "charger": b.charger_state(),
                    "on_adapter": b.on_adapter(),
                    "stats": base.stats(),
                }))?;
            } else {
                println!("{port}: Kobuki");
                println!("  hardware {}  firmware {}", info.hardware, info.firmware);
                println!("  unique id {}", info.udid_hex());
                println!(
                    "  battery {:.1} V, {:?}{}",
                    b.battery_v(),
                    b.charger_state(),
                    if b.on_adapter() { " (adapter)" } else { "" }
                );
            }
        }
        KobukiCommand::Odom {
            port,
            duration,
            count,
            linear,
            angular,
            rig,
            heading,
            every,
            timeout,
            json,
        } => {
            let mut config = KobukiConfig::new(&port);
            if let Some(path) = &rig {
                let rig = Rig::load(path)?;
                let Some(b) = &rig.base else {
                    bail!("rig file {} has no [base]", path.display());
                };
                config.odometry = OdometryConfig::from_base(b);
                config.limits = VelocityLimits::from_base(b);
            }
            config.odometry.heading = heading;
            let timeout = std::time::Duration::from_secs_f64(timeout);
            config.wait_limit = Some(timeout);
            // Clamped here, once, so that the warning names the options; the driver would
            // clamp (and warn) as well.
            let command = config.limits.clamp(linear, angular);
            if command.clamped {
                eprintln!(
                    "warning: --linear {linear} --angular {angular} is beyond the base's limits ({} m/s, {} rad/s): driving at {:.3} m/s, {:.3} rad/s",
                    config.limits.max_linear_m_s,
                    config.limits.max_angular_rad_s,
                    command.linear_m_s,
                    command.angular_rad_s
                );
            }
            let limits = config.limits;
            let (linear, angular) = (command.linear_m_s, command.angular_rad_s);
            let mut base = Kobuki::connect(config)?;
            base.set_interrupt(interrupted());
            let driving = linear != 0.0 || angular != 0.0;
            let start = Instant::now();
            let mut poses = Vec::new();
            let mut n = 0usize;
            let mut last_pose = Instant::now();
            let mut gave_up: Option<anyhow::Error> = None;
            if !json {
                println!("stamp_s x_m y_m yaw_deg v_m_s w_rad_s");
            }
            while duration.is_none_or(|d| start.elapsed().as_secs_f64() < d)
                && count.is_none_or(|c| n < c)
            {
                if driving && n.is_multiple_of(5) {
                    base.set_velocity(linear, angular)?;
                }
                let r = match base.next_odometry() {
                    Ok(r) => r,
                    Err(KobukiError::Interrupted { .. }) => break,
                    Err(e @ KobukiError::Silent { .. }) => {
                        if last_pose.elapsed() >= timeout {
                            gave_up = Some(anyhow::Error::new(e).context(format!(
                                "{port}: gave up after {:.1} s without a pose (--timeout)",
                                last_pose.elapsed().as_secs_f64()
                            )));
                            break;
                        }
                        eprintln!("warning: {e}");
                        continue;
                    }
                    Err(e) => {
                        gave_up = Some(e.into());
                        break;
                    }
                };
                last_pose = Instant::now();
                n += 1;
                let o = r.odom;
                if json {
                    poses.push(json!({
                        "stamp_s": r.stamp_s,
                        "firmware_time_s": o.firmware_time_s,
                        "x_m": o.x_m,
                        "y_m": o.y_m,
                        "yaw_rad": o.yaw_rad,
                        "v_m_s": o.v_m_s,
                        "w_rad_s": o.w_rad_s,
                        "distance_m": o.distance_m,
                        "pose_covariance": o.pose_covariance,
                    }));
                } else if n.is_multiple_of(every.max(1)) {
                    println!(
                        "{:.3} {:.4} {:.4} {:.2} {:.3} {:.3}",
                        r.stamp_s,
                        o.x_m,
                        o.y_m,
                        o.yaw_rad.to_degrees(),
                        o.v_m_s,
                        o.w_rad_s
                    );
                }
            }
            if driving && let Err(e) = base.set_velocity(0.0, 0.0) {
                gave_up.get_or_insert(e.into());
            }
            let stats = base.stats();
            if json {
                print_json(&json!({
                    "port": port,
                    "heading": heading,
                    "linear_m_s": linear,
                    "angular_rad_s": angular,
                    "clamped": command.clamped,
                    "limits": limits,
                    "poses": poses,
                    "stats": stats,
                    "complete": gave_up.is_none(),
                    "gave_up": gave_up.as_ref().map(|e| lidarcam::error_chain::render_chain(e.as_ref())),
                }))?;
            } else {
                eprintln!(
                    "{} frames, {} checksum errors, {} bytes skipped, {} reconnects",
                    stats.frames,
                    stats.decode.checksum_errors,
                    stats.decode.skipped_bytes,
                    stats.reconnects
                );
            }
            if let Some(e) = gave_up {
                return Err(e);
            }
        }
        KobukiCommand::Emulate {
            link,
            seed,
            duration,
            slip,
            wheel_noise,
            faults,
        } => {
            let mut config = KobukiEmulatorConfig::new(&link);
            config.seed = seed;
            config.wheels.slip = slip;
            config.wheels.speed_noise = wheel_noise;
            config.faults = faults.faults();
            interrupted();
            let handle = kobuki_emulator::spawn(config)
                .with_context(|| format!("creating the pseudo-terminal at {}", link.display()))?;
            eprintln!("emulating a Kobuki at {} (Ctrl-C to stop)", link.display());
            wait_for(duration, || handle.is_finished());
            let stats = handle
                .finish()
                .map_err(|m| anyhow::anyhow!("the Kobuki emulator failed: {m}"))?;
            eprintln!(
                "sent {} frames, obeyed {} base-control commands, drove {:.2} m; {} junk bytes, {} dropped, {} stalls, {} hang-ups",
                stats.frames_sent,
                stats.base_control,
                stats.true_distance_m,
                stats.junk_bytes,
                stats.dropped_bytes,
                stats.stalls,
                stats.hangups
            );
        }
    }
    Ok(())
}
