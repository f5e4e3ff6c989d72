//! `lidarcam record` and `lidarcam log ...`: write and inspect sensor logs.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use serde_json::json;

use lidarcam::log::LogReader;
use lidarcam::log::reader::decode_scan;
use lidarcam::log::record::{RecordConfig, record};
use lidarcam::output_file::{AtomicFile, Output};
use lidarcam::rig::Rig;

use crate::cli::lidar::interrupted;
use crate::print_json;

#[derive(Subcommand)]
pub enum LogCommand {
    /// Topics (name, type, count) and the time span of an MCAP log or ROS 1 bag.
    Info {
        log: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Rewrites a damaged log (MCAP, ROS 1 bag, rosbag2) whole as a clean MCAP at OUT, keeping
    /// every intact message, and says what was dropped. Refuses an OUT that is the input.
    Repair {
        log: PathBuf,
        out: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Every ray of every scan on a topic as CSV, for quick inspection.
    ExportScans {
        log: PathBuf,
        #[arg(long)]
        topic: String,
        #[arg(long)]
        csv: PathBuf,
    },
}

/// `NAME=PORT` of `--lidar`.
pub fn parse_lidar_port(s: &str) -> Result<(String, String), String> {
    match s.split_once('=') {
        Some((n, p)) if !n.is_empty() && !p.is_empty() => Ok((n.to_string(), p.to_string())),
        _ => Err(format!("expected NAME=PORT, got `{s}`")),
    }
}

pub fn run_record(
    rig: PathBuf,
    out: PathBuf,
    duration: Option<f64>,
    lidar: Vec<(String, String)>,
    mode: Option<String>,
    capture_dir: Option<PathBuf>,
    json: bool,
) -> Result<()> {
    // The log is written under its final name as it goes (each chunk synced), so a killed
    // recorder leaves what it recorded readable; it must not be one of the inputs.
    let mut outputs = vec![Output::File(&out)];
    outputs.extend(capture_dir.as_deref().map(Output::Dir));
    lidarcam::output_file::refuse_overlap(&[&rig], &outputs)?;
    let rig = Rig::load(&rig)?;
    if let Some(d) = &capture_dir {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let config = RecordConfig {
        out: out.clone(),
        duration: duration.map(Duration::from_secs_f64),
        ports: lidar,
        mode,
        capture_dir,
    };
    if !json {
        eprintln!(
            "recording {} LiDAR(s) to {}{}",
            rig.lidars.len(),
            out.display(),
            if duration.is_none() {
                " (Ctrl-C to stop)"
            } else {
                ""
            }
        );
    }
    let report = record(&rig, &config, interrupted())?;
    if json {
        print_json(&serde_json::to_value(&report)?)?;
    } else {
        println!(
            "recorded {:.1} s to {} ({} messages, {:.1} MiB)",
            report.seconds,
            report.out.display(),
            report.messages,
            report.bytes as f64 / 1048576.0
        );
        for l in &report.lidars {
            println!(
                "  {:<12} {} {} serial {} mode {}: {} scans, {} reconnects, {} restarts, {} bytes skipped, {} resyncs{}",
                l.name,
                l.port,
                l.model,
                l.serial,
                l.mode,
                l.scans_recorded,
                l.driver.reconnects,
                l.driver.restarts,
                l.driver.decode.skipped_bytes,
                l.driver.decode.resyncs,
                l.error
                    .as_ref()
                    .map(|e| format!(" (stopped: {e})"))
                    .unwrap_or_default()
            );
        }
        if report.images_recorded > 0 {
            println!("  {} images", report.images_recorded);
        }
        println!(
            "CPU {:.2} s ({:.1}% of one core), peak memory {:.1} MiB",
            report.cpu_seconds,
            100.0 * report.cpu_share,
            report.max_rss_mib
        );
    }
    if let Some(l) = report.lidars.iter().find(|l| l.error.is_some()) {
        bail!("LiDAR `{}` stopped early", l.name);
    }
    Ok(())
}

pub fn run(cmd: LogCommand) -> Result<()> {
    match cmd {
        LogCommand::Info { log, json } => {
            let mut reader = LogReader::open(&log)?;
            // topic -> (type, count)
            let mut topics: BTreeMap<String, (String, u64)> = BTreeMap::new();
            let (mut start, mut end) = (u64::MAX, 0u64);
            let mut messages = 0u64;
            while let Some(m) = reader.next_message() {
                let e = topics
                    .entry(m.topic.clone())
                    .or_insert((m.type_name.clone(), 0));
                e.1 += 1;
                start = start.min(m.log_time_ns);
                end = end.max(m.log_time_ns);
                messages += 1;
            }
            let damage = reader.damage();
            let secs = |t: u64| {
                if messages == 0 {
                    None
                } else {
                    Some(t as f64 * 1e-9)
                }
            };
            if json {
                print_json(&json!({
                    "log": log,
                    "format": reader.format(),
                    "topics": topics.iter().map(|(name, (t, count))| json!({
                        "name": name, "type": t, "count": count,
                    })).collect::<Vec<_>>(),
                    "start": secs(start),
                    "end": secs(end),
                    "messages": messages,
                    "damage": damage,
                    "messages_lost": damage.iter().filter_map(|d| d.messages_lost).sum::<u64>(),
                    "skipped_bytes": reader.skipped_bytes(),
                }))?;
            } else {
                println!(
                    "{} ({}): {messages} messages",
                    log.display(),
                    reader.format()
                );
                if let (Some(s), Some(e)) = (secs(start), secs(end)) {
                    println!("  from {s:.3} to {e:.3} ({:.3} s)", e - s);
                }
                for (name, (t, count)) in &topics {
                    println!("  {name:<32} {t:<32} {count}");
                }
                for d in &damage {
                    println!(
                        "  damage at byte {}: {} ({}; {} bytes skipped{})",
                        d.offset,
                        d.message,
                        d.kind,
                        d.skipped_bytes,
                        d.messages_lost
                            .map(|n| format!(", {n} messages lost"))
                            .unwrap_or_default()
                    );
                }
            }
        }
        LogCommand::Repair { log, out, json } => {
            let report = lidarcam::log::repair::repair(&log, &out)?;
            if json {
                print_json(&serde_json::to_value(&report)?)?;
            } else {
                println!(
                    "wrote {} messages from {} ({}) to {}",
                    report.messages,
                    log.display(),
                    report.format,
                    out.display()
                );
                for t in &report.topics {
                    println!("  {:<32} {:<32} {}", t.name, t.type_name, t.count);
                }
                for d in &report.damage {
                    println!(
                        "  dropped at byte {}: {} ({}; {} bytes, {} messages)",
                        d.offset,
                        d.message,
                        d.kind,
                        d.bytes,
                        d.messages_lost
                            .map(|n| n.to_string())
                            .unwrap_or_else(|| "unknown".into())
                    );
                }
                if report.damage.is_empty() {
                    println!("  no damage found");
                } else {
                    println!(
                        "  {} messages known lost{}",
                        report.messages_lost,
                        if report.damage_unknown_loss > 0 {
                            format!(
                                ", and {} damaged places whose loss is unknown",
                                report.damage_unknown_loss
                            )
                        } else {
                            String::new()
                        }
                    );
                }
            }
        }
        LogCommand::ExportScans { log, topic, csv } => {
            lidarcam::output_file::refuse_overlap(&[&log], &[Output::File(&csv)])?;
            let mut reader = LogReader::open(&log)?;
            // Renamed into place once complete (`commit` below): a failed or killed export
            // leaves the previous CSV or none.
            let mut out =
                AtomicFile::create(&csv).with_context(|| format!("creating {}", csv.display()))?;
            writeln!(out, "scan,stamp,ray,angle_rad,range_m,intensity,ray_time")?;
            let (mut scans, mut bad) = (0u64, 0u64);
            let mut seen_topic = false;
            while let Some(m) = reader.next_message() {
                if m.topic != topic {
                    continue;
                }
                seen_topic = true;
                match decode_scan(&m) {
                    Some(Ok(s)) => {
                        for i in 0..s.ranges.len() {
                            writeln!(
                                out,
                                "{scans},{:.9},{i},{:.6},{},{},{:.9}",
                                s.stamp,
                                s.angle(i),
                                s.ranges[i],
                                s.intensities.get(i).copied().unwrap_or(0.0),
                                s.stamp + s.time_increment * i as f64
                            )?;
                        }
                        scans += 1;
                    }
                    Some(Err(e)) => {
                        bad += 1;
                        eprintln!(
                            "warning: {}: scan at {} ns: {e}",
                            log.display(),
                            m.log_time_ns
                        );
                    }
                    None => bail!(
                        "topic {topic} carries {}, not sensor_msgs/msg/LaserScan",
                        m.type_name
                    ),
                }
            }
            if !seen_topic {
                bail!("{}: no messages on topic {topic}", log.display());
            }
            out.commit()
                .with_context(|| format!("writing {}", csv.display()))?;
            println!(
                "wrote {scans} scans to {}{}",
                csv.display(),
                if bad > 0 {
                    format!(" ({bad} undecodable skipped)")
                } else {
                    String::new()
                }
            );
        }
    }
    Ok(())
}
