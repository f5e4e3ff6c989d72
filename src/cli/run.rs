//! `lidarcam run`: the live robot (or its emulation): record, map, report.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;

use lidarcam::contour::detect::ContourDetector;
use lidarcam::live::emulate::{EmulateOptions, EmulatedWorld};
use lidarcam::live::{RunConfig, RunReport, run};
use lidarcam::rig::Rig;
use lidarcam::sim::drive::DRIVE_START;

use crate::cli::lidar::interrupted;
use crate::cli::values::{MAX_FPS, MAX_RUN_SECONDS, positive_up_to};
use crate::print_json;

#[derive(Args)]
pub struct RunArgs {
    /// The rig: every LiDAR, the base and the camera it lists are opened.
    #[arg(long)]
    rig: PathBuf,
    /// Record every message into this MCAP log.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Build the map while driving and write it here on exit (needs a calibrated rig).
    #[arg(long)]
    map: Option<PathBuf>,
    /// Stop after this many seconds (default: until Ctrl-C; 20 with --emulate; at most 30
    /// days).
    #[arg(long, value_parser = positive_up_to(MAX_RUN_SECONDS))]
    duration: Option<f64>,
    /// No hardware: emulators for every device (LiDARs and base on pseudo-terminals, the
    /// camera from the simulator), all in one simulated world; drives a short path, records
    /// and maps (into --out unless --record and --map say otherwise).
    #[arg(long)]
    emulate: bool,
    /// With --emulate: where the log and the map go by default.
    #[arg(long, default_value = "run-out")]
    out: PathBuf,
    /// With --emulate: the world's seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// With --emulate: the rendered camera's frame rate (rendering is slow on a small CPU).
    #[arg(long, default_value_t = 2.0, value_parser = positive_up_to(MAX_FPS))]
    camera_fps: f64,
    /// The contour detector's ONNX model (for --map; default: the model built into lidarcam).
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

pub fn run_cmd(args: RunArgs) -> Result<()> {
    {
        use lidarcam::output_file::{Output, refuse_overlap};
        let mut inputs = vec![args.rig.as_path()];
        inputs.extend(args.model.as_deref());
        let mut outputs = Vec::new();
        outputs.extend(args.record.as_deref().map(Output::File));
        outputs.extend(args.map.as_deref().map(Output::Dir));
        if args.emulate {
            outputs.push(Output::Dir(&args.out));
        }
        refuse_overlap(&inputs, &outputs)?;
    }
    let rig = Rig::load(&args.rig)?;
    let stop = interrupted();
    let mut config = RunConfig::new(&args.rig);
    config.record = args.record.clone();
    config.map_dir = args.map.clone();
    config.duration = args.duration.map(Duration::from_secs_f64);
    let mut world = None;
    let rig = if args.emulate {
        let seconds = args.duration.unwrap_or(20.0);
        config.duration = Some(Duration::from_secs_f64(seconds));
        if config.record.is_none() {
            config.record = Some(args.out.join("run.mcap"));
        }
        if config.map_dir.is_none() {
            config.map_dir = Some(args.out.join("map"));
        }
        std::fs::create_dir_all(&args.out)
            .with_context(|| format!("creating {}", args.out.display()))?;
        let mut options = EmulateOptions::new(args.seed, seconds);
        options.camera_fps = args.camera_fps;
        let w = EmulatedWorld::start(&rig, &options).context("starting the emulators")?;
        config.cameras = vec![w.camera_source()];
        config.drive = Some(w.drive_plan());
        config.extra_json = vec![("/sim/truth".into(), w.truth_json())];
        config.truth = Some((w.track.clone(), w.unix_at_epoch));
        config.odom_start = DRIVE_START;
        eprintln!(
            "emulating {} LiDAR(s), the base and the camera at {} for {seconds} s",
            w.rig.lidars.len(),
            w.link_dir().display()
        );
        let r = w.rig.clone();
        // The rig as emulated (ports, exact calibration), for `lidarcam map` on the log.
        let rig_out = args.out.join("rig.toml");
        r.save(
            &rig_out,
            "The rig `lidarcam run --emulate` ran: emulator ports, exact calibration.",
        )
        .with_context(|| format!("writing {}", rig_out.display()))?;
        world = Some(w);
        r
    } else {
        rig
    };
    if let Some(p) = &config.record
        && let Some(dir) = p.parent()
        && !dir.as_os_str().is_empty()
    {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    if config.map_dir.is_some() {
        config.detector = Some(Arc::new(ContourDetector::load_or_shipped(
            args.model.as_deref(),
        )?));
    }
    let report = run(&rig, config, stop)?;
    let emulated = world.map(|w| w.stop());
    if args.json {
        let mut v = serde_json::to_value(&report)?;
        if let Some(e) = &emulated {
            v["emulated"] = serde_json::to_value(e)?;
        }
        print_json(&v)?;
    } else {
        print_report(&report);
        if let Some(e) = &emulated {
            println!(
                "emulators: base sent {} frames and drove {:.2} m; LiDARs sent {}",
                e.base.frames_sent,
                e.base.true_distance_m,
                e.lidars
                    .iter()
                    .map(|(n, s)| format!("{n} {} revolutions", s.revolutions))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
    }
    Ok(())
}

fn print_report(r: &RunReport) {
    println!(
        "ran {:.1} s: {} messages, CPU {:.0}% of a core, memory {:.0} -> {:.0} MiB (peak {:.0})",
        r.seconds,
        r.messages,
        100.0 * r.cpu_share,
        r.rss_mib_start,
        r.rss_mib_end,
        r.rss_mib_max
    );
    for d in &r.devices {
        println!(
            "  {:<12} {:<6} {:>7} messages on {:<32} CPU {:5.1}%  {}",
            d.name,
            d.kind,
            d.messages,
            d.topic,
            100.0 * d.cpu_seconds / r.seconds.max(1e-9),
            d.source
        );
        for e in &d.events {
            println!("      at {:.1} s: {}", e.at_s, e.message);
        }
        if let Some(e) = &d.error {
            println!("      stopped: {e}");
        }
    }
    println!(
        "  writer CPU {:.1}%, deepest queue {} messages",
        100.0 * r.writer_cpu_seconds / r.seconds.max(1e-9),
        r.max_queue
    );
    if let Some(rec) = &r.recording {
        println!(
            "recorded {} messages, {:.1} MiB, to {}",
            rec.messages,
            rec.bytes as f64 / (1024.0 * 1024.0),
            rec.path.display()
        );
        if let Some(s) = &rec.stopped {
            println!("  {s}");
        }
    }
    if let Some(m) = &r.map {
        match &m.error {
            None => println!(
                "mapped {} frames, {} objects, into {} (mapper CPU {:.1}%, backlog at most {} messages)",
                m.frames,
                m.objects,
                m.dir.display(),
                100.0 * m.cpu_seconds / r.seconds.max(1e-9),
                m.max_backlog
            ),
            Some(e) => println!("map: {e}"),
        }
        if let Some(t) = &m.truth {
            let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.1}"));
            println!(
                "  against the truth: {} of {} objects found, {} duplicated, {} invented; position {} cm, height {}% (proportion factor), {}% (rays)",
                t.objects_found,
                t.objects_true,
                t.objects_duplicated,
                t.objects_invented,
                f(t.position_error_cm),
                f(t.height_error_pct),
                f(t.height_ray_error_pct)
            );
        }
    }
}
