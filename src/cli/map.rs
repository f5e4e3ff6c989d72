//! `lidarcam map`: a log into a 3D map of the objects the robot drove past.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};

use lidarcam::contour::detect::ContourDetector;
use lidarcam::log::reader::LogReader;
use lidarcam::map::build::{
    ContourSource, MapConfig, MapReport, MapResult, build_map, build_map_from,
};
use lidarcam::map::write::write_map_outputs;
use lidarcam::output_file::Output;
use lidarcam::rig::Rig;

use crate::cli::values::{count_in, number_in, positive_up_to};

#[derive(clap::Args)]
pub struct MapArgs {
    /// A calibrated rig (as `calibrate vboard` writes it).
    #[arg(long)]
    pub rig: PathBuf,
    /// An MCAP log or a ROS 1 bag with the rig's topics (each sensor's `topic`, by default
    /// `/<lidar>/scan`, `/<camera>/image_raw/compressed` or `/<camera>/image_raw`; the base's
    /// `odom_topic`, by default `/odom`, or `/tf`).
    #[arg(long)]
    pub log: PathBuf,
    /// Where to write map.ply, map.pcd, objects.csv, objects.json, map.mcap and overview.png.
    #[arg(long, default_value = "map-out")]
    pub out: PathBuf,
    /// The contour model (ONNX; default: the model built into lidarcam).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Voxel side of the merged point map, metres (0.001 to 10).
    #[arg(long, default_value_t = 0.02, value_parser = number_in(0.001, 10.0))]
    pub voxel: f64,
    /// Keep objects seen in at least this many frames.
    #[arg(long, default_value_t = 3, value_parser = count_in(1usize, usize::MAX))]
    pub min_frames: usize,
    /// Largest gap between an image and the middle of a scan's sweep, seconds (at most 10).
    #[arg(long, default_value_t = 0.12, value_parser = positive_up_to(10.0))]
    pub max_scan_gap: f64,
    /// Odometry topic (nav_msgs/msg/Odometry), instead of the rig's `odom_topic` (default
    /// `/odom`); `/tf` stands in when the log has none.
    #[arg(long)]
    pub odom_topic: Option<String>,
    /// Map only the first N frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Write every N-th frame (`--frames-every`) with its contours and projected LiDAR hits
    /// into this folder, to check the map by eye.
    #[arg(long)]
    pub frames_dir: Option<PathBuf>,
    #[arg(long, default_value_t = 10, value_parser = count_in(1usize, usize::MAX))]
    pub frames_every: usize,
    /// Print one JSON object instead of the tables.
    #[arg(long)]
    pub json: bool,
}

/// Runs the map job with a progress bar on a terminal (not with `--json`).
pub fn map_log(
    rig_path: &Path,
    log: &Path,
    model: Option<&Path>,
    config: &MapConfig,
    show_progress: bool,
) -> Result<MapResult> {
    let rig = Rig::load(rig_path)?;
    let detector = ContourDetector::load_or_shipped(model)?;
    // A log through a FIFO or a pipe (`--log /dev/stdin`) is read whole into a temporary file
    // first (the readers seek); another file that is not regular (a device) is refused.
    let spooled = if lidarcam::input::is_stream(log) {
        Some(
            lidarcam::input::spool_stream(log, lidarcam::input::STREAM_WAIT, |head| {
                looks_like_a_log(head).then_some(()).ok_or_else(|| {
                    format!(
                        "not an MCAP file, ROS 1 bag or rosbag2 sqlite3 file: its first bytes are {head:02x?}"
                    )
                })
            })
            .with_context(|| format!("reading the log stream {}", log.display()))?,
        )
    } else {
        let meta = std::fs::metadata(log).with_context(|| format!("reading {}", log.display()))?;
        anyhow::ensure!(
            meta.is_file() || meta.is_dir(),
            "{}: not a regular file, a directory or a pipe; give the log's path",
            log.display()
        );
        None
    };
    let bar = if show_progress && std::io::stderr().is_terminal() {
        let b = ProgressBar::new(0);
        b.set_style(
            ProgressStyle::with_template(
                "{spinner} mapping [{bar:30}] {percent}% {msg} ({elapsed} gone, {eta} left)",
            )
            .expect("a valid template")
            .progress_chars("=> "),
        );
        Some(b)
    } else {
        None
    };
    let started = std::time::Instant::now();
    let mut on_progress = |p: lidarcam::map::build::Progress| {
        if let Some(b) = &bar {
            b.set_length(p.total_bytes.max(1));
            b.set_position(p.bytes);
            let rate = p.frames as f64 / started.elapsed().as_secs_f64().max(1e-3);
            b.set_message(format!("{} frames, {rate:.1} frames/s", p.frames));
        }
    };
    let result = match &spooled {
        Some(s) => LogReader::open(&s.path)
            .map_err(lidarcam::map::build::MapError::from)
            .and_then(|mut reader| {
                build_map_from(
                    &rig,
                    rig_path,
                    log,
                    &mut reader,
                    &ContourSource::Cnn(&detector),
                    config,
                    &mut on_progress,
                )
            }),
        None => build_map(
            &rig,
            rig_path,
            log,
            &ContourSource::Cnn(&detector),
            config,
            &mut on_progress,
        ),
    }
    .with_context(|| format!("mapping {}", log.display()))?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    Ok(result)
}

/// Whether `head` (a log's first bytes) starts as a log format the readers know.
fn looks_like_a_log(head: &[u8]) -> bool {
    head.starts_with(mcap::MAGIC)
        || head.starts_with(lidarcam::log::rosbag1::MAGIC)
        || head.starts_with(lidarcam::log::rosbag2::SQLITE_MAGIC)
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map(|x| format!("{x:.digits$}"))
        .unwrap_or_else(|| "-".into())
}

/// The object table (with errors against the truth where the log has it).
pub fn object_table(report: &MapReport) -> String {
    let mut s = format!(
        "{:>3} {:>8} {:>8} {:>8} {:>8} {:>9} {:>9} {:>7} {:>7} {:>7}\n",
        "id", "x m", "y m", "yaw deg", "width m", "height m", "ray m", "method", "frames", "spread"
    );
    for o in &report.objects {
        s.push_str(&format!(
            "{:>3} {:>8.3} {:>8.3} {:>8.1} {:>8.3} {:>9} {:>9} {:>7} {:>7} {:>6.1}cm\n",
            o.id,
            o.position_m[0],
            o.position_m[1],
            o.yaw_rad.to_degrees(),
            o.width_m,
            opt(o.height_m, 3),
            opt(o.height_ray_m, 3),
            match o.height_method {
                lidarcam::map::HeightMethod::ProportionFactor => "pf",
                lidarcam::map::HeightMethod::Ray => "ray",
                lidarcam::map::HeightMethod::None => "-",
            },
            o.frames_seen,
            100.0 * o.spread.position_m,
        ));
    }
    if let Some(t) = &report.truth {
        s.push_str(&format!(
            "\nagainst the truth: {} objects seen, {} found, {} missed, {} duplicated, {} invented\n",
            t.objects_true, t.objects_found, t.objects_missed, t.objects_duplicated, t.objects_invented
        ));
        s.push_str(&format!(
            "{:>5} {:>8} {:>8} {:>6} {:>10} {:>12} {:>10} {:>10}\n",
            "truth", "kind", "height", "map", "pos cm", "world pos cm", "pf err %", "ray err %"
        ));
        for e in &t.per_object {
            s.push_str(&format!(
                "{:>5} {:>8} {:>8.3} {:>6} {:>10} {:>12} {:>10} {:>10}\n",
                e.truth_id,
                format!("{:?}", e.kind).to_lowercase(),
                e.height_true_m,
                e.map_id.map_or("-".into(), |m| m.to_string()),
                opt(e.position_error_cm, 1),
                opt(e.position_error_world_cm, 1),
                opt(e.height_error_pct, 2),
                opt(e.height_ray_error_pct, 2),
            ));
        }
        s.push_str(&format!(
            "medians: position {} cm (world, odometry drift included: {} cm), height {} % by the proportion factor ({} objects), {} % by rays ({} objects)\n",
            opt(t.position_error_cm, 2),
            opt(t.position_error_world_cm, 2),
            opt(t.height_error_pct, 2),
            t.height_error_objects,
            opt(t.height_ray_error_pct, 2),
            t.height_ray_error_objects,
        ));
    }
    s
}

/// The report as the documented JSON object.
pub fn report_json(result: &MapResult, files: &[PathBuf]) -> serde_json::Value {
    let r = &result.report;
    let mut v = serde_json::json!({
        "frames": r.frames,
        "frames_skipped": r.frames_skipped,
        "objects": r.objects,
        "pairing": r.pairing,
        "images_undecodable": r.images_undecodable,
        "undecodable_reasons": r.undecodable_reasons,
        "messages_undecodable": r.messages_undecodable,
        "contours": r.contours,
        "contours_unplaced": r.contours_unplaced,
        "lidar_points": r.lidar_points,
        "virtual_points": r.virtual_points,
        "missing_topics": r.missing_topics,
        "damage": r.damage,
        "times_ms": r.times,
        "seconds": r.seconds,
        "log": r.log,
        "format": r.format,
        "files": files,
    });
    if let Some(t) = &r.truth {
        v["objects_true"] = t.objects_true.into();
        v["objects_found"] = t.objects_found.into();
        v["objects_missed"] = t.objects_missed.into();
        v["objects_duplicated"] = t.objects_duplicated.into();
        v["objects_invented"] = t.objects_invented.into();
        v["position_error_cm"] = serde_json::to_value(t.position_error_cm).unwrap_or_default();
        v["position_error_world_cm"] =
            serde_json::to_value(t.position_error_world_cm).unwrap_or_default();
        v["height_error_pct"] = serde_json::to_value(t.height_error_pct).unwrap_or_default();
        v["height_ray_error_pct"] =
            serde_json::to_value(t.height_ray_error_pct).unwrap_or_default();
        v["truth"] = serde_json::to_value(t).unwrap_or_default();
    }
    v
}

pub fn run(args: MapArgs) -> Result<()> {
    let config = MapConfig {
        voxel_m: args.voxel,
        min_frames: args.min_frames,
        odom_topic: args.odom_topic.clone(),
        max_frames: args.max_frames,
        frames_dir: args.frames_dir.clone().map(|d| (d, args.frames_every)),
        pairing: lidarcam::map::pairing::PairingConfig {
            max_scan_gap_s: args.max_scan_gap,
            ..Default::default()
        },
        ..MapConfig::default()
    };
    anyhow::ensure!(
        args.max_frames != Some(0),
        "--max-frames 0: no frames requested (give 1 or more, or leave it out to map every frame)"
    );
    anyhow::ensure!(
        args.voxel.is_finite() && args.voxel > 0.0,
        "--voxel must be a positive number of metres"
    );
    // Before any work: the outputs must not be (or hold) the inputs.
    let mut inputs = vec![args.rig.as_path(), args.log.as_path()];
    inputs.extend(args.model.as_deref());
    lidarcam::output_file::refuse_overlap_in_dir(
        &inputs,
        &args.out,
        &lidarcam::map::write::MAP_FILES,
    )?;
    if let Some(d) = &args.frames_dir {
        lidarcam::output_file::refuse_overlap(&inputs, &[Output::Dir(d)])?;
    }
    let result = map_log(
        &args.rig,
        &args.log,
        args.model.as_deref(),
        &config,
        !args.json,
    )?;
    let files = write_map_outputs(&args.out, &result)
        .with_context(|| format!("writing the map into {}", args.out.display()))?;
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report_json(&result, &files))?
        );
    } else {
        let r = &result.report;
        println!(
            "mapped {} frames of {} ({} skipped: {} without odometry, {} without a scan, {} undecodable); {} objects; {} LiDAR and {} virtual points; {:.1} s",
            r.frames,
            r.log.display(),
            r.frames_skipped,
            r.pairing.frames_without_odometry,
            r.pairing.frames_without_scans,
            r.images_undecodable,
            r.objects.len(),
            r.lidar_points,
            r.virtual_points,
            r.seconds
        );
        for (reason, u) in &r.undecodable_reasons {
            println!(
                "undecodable: {} frame(s) {reason}, first: {}",
                u.count, u.first_error
            );
        }
        if r.pairing.out_of_order > 0 || r.pairing.clock_jumps > 0 || !r.damage.is_empty() {
            println!(
                "log: {} messages out of order, {} clock jumps, {} damaged places",
                r.pairing.out_of_order,
                r.pairing.clock_jumps,
                r.damage.len()
            );
        }
        if !r.missing_topics.is_empty() {
            println!("missing topics: {}", r.missing_topics.join(", "));
        }
        println!();
        print!("{}", object_table(r));
        println!(
            "\nwrote {}",
            files
                .iter()
                .map(|f| f.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(())
}
