//! `calibrate vboard --log` and `sim vboard --log`: V-board calibration from a recorded log.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};

use lidarcam::calib::from_log::{LogPoses, LogPosesConfig, poses_from_log};
use lidarcam::calib::session::{PoseSource, calibrate_poses};
use lidarcam::calib::vboard::VBoardCalibrationConfig;
use lidarcam::demo::{notes, summary_table, write_calibration};
use lidarcam::rig::Rig;
use lidarcam::session::Session;
use lidarcam::sim::vboard_log::{VBoardLogConfig, simulate_vboard_log};

/// Calibrates from the still intervals of `log`; prints the session report plus `intervals`
/// and `log` (with `--json`).
pub fn run_calibrate(
    rig_path: &Path,
    log: &Path,
    save_session: Option<&Path>,
    out: Option<PathBuf>,
    scans: usize,
    json: bool,
) -> Result<()> {
    if scans == 0 {
        bail!("--scans must be at least 1");
    }
    let rig = Rig::load(rig_path)?;
    // Before any work: no output may be (or hold) the rig or the log.
    let inputs = [rig_path, log];
    if let Some(dir) = save_session {
        lidarcam::output_file::refuse_overlap(&inputs, &[lidarcam::output_file::Output::Dir(dir)])?;
    }
    let default_out = match save_session {
        Some(dir) => dir.join("calibrated-rig.toml"),
        None => log
            .parent()
            .unwrap_or(Path::new("."))
            .join("calibrated-rig.toml"),
    };
    lidarcam::demo::refuse_calibration_overlap(
        &inputs,
        &rig,
        out.as_deref().unwrap_or(&default_out),
    )?;
    let cfg = LogPosesConfig {
        scans_per_pose: scans,
        ..LogPosesConfig::default()
    };
    let taken: LogPoses = poses_from_log(log, &rig, &cfg)?;
    if let Some(dir) = save_session {
        Session::write(
            dir,
            &taken.camera,
            &taken.lidars,
            &taken.poses,
            taken.truth.as_ref(),
        )
        .with_context(|| format!("writing the session to {}", dir.display()))?;
    }
    // As for `--data DIR`: the calibrated rig goes into the saved session, else beside the log.
    let out = out.unwrap_or_else(|| match save_session {
        Some(dir) => dir.join("calibrated-rig.toml"),
        None => log
            .parent()
            .unwrap_or(Path::new("."))
            .join("calibrated-rig.toml"),
    });
    let source = PoseSource {
        camera: &taken.camera,
        lidars: &taken.lidars,
        count: taken.poses.len(),
        load: &mut |i| Ok(taken.poses[i].clone()),
        truth: taken.truth.as_ref(),
    };
    let (report, loaded) =
        calibrate_poses(source, &rig, rig_path, &VBoardCalibrationConfig::default()).with_context(
            || format!("calibrating from the still intervals of {}", log.display()),
        )?;
    let files = write_calibration(&report, &loaded, &rig, rig_path, &out, log)
        .map_err(|e| anyhow::anyhow!(e))?;
    if json {
        let mut v = serde_json::to_value(&report)?;
        v["files"] = serde_json::to_value(&files)?;
        v["intervals"] = serde_json::to_value(&taken.intervals)?;
        v["log"] = serde_json::to_value(&taken.summary)?;
        if let Some(dir) = save_session {
            v["session_dir"] = serde_json::to_value(dir)?;
        }
        crate::print_json(&v)?;
    } else {
        println!(
            "{}: {} still intervals, {} poses taken",
            log.display(),
            taken.intervals.len(),
            taken.poses.len()
        );
        for iv in &taken.intervals {
            let scans = iv
                .scans
                .iter()
                .map(|s| format!("{} {}/{}", s.lidar, s.taken, s.available))
                .collect::<Vec<_>>()
                .join(", ");
            match (&iv.pose, &iv.skipped) {
                (Some(p), _) => println!(
                    "  pose {p:>2}: {:.2}-{:.2} s ({:.1} s), scans {scans}, frame {:.2} s of {} (sharpness {:.0}, least {:.0})",
                    iv.start_s,
                    iv.end_s,
                    iv.duration_s,
                    iv.frame_stamp_s.unwrap_or(f64::NAN),
                    iv.frames,
                    iv.sharpness.unwrap_or(f64::NAN),
                    iv.least_sharpness.unwrap_or(f64::NAN),
                ),
                (None, reason) => println!(
                    "  skipped: {:.2}-{:.2} s: {}",
                    iv.start_s,
                    iv.end_s,
                    reason.as_deref().unwrap_or("?")
                ),
            }
        }
        for w in &taken.summary.warnings {
            println!("warning: {w}");
        }
        println!();
        print!("{}", summary_table(&report));
        println!();
        print!("{}", notes(&report));
        println!("\nwrote {}", files.rig.display());
        if let Some(dir) = save_session {
            println!("wrote the session to {}", dir.display());
        }
    }
    if !report.failed.is_empty() {
        bail!("{} LiDAR(s) could not be calibrated", report.failed.len());
    }
    Ok(())
}

/// Writes a simulated V-board log; prints what it holds.
pub fn run_sim(
    rig: &Rig,
    mut cfg: VBoardLogConfig,
    fps: f64,
    out: &Path,
    json: bool,
) -> Result<()> {
    if !(fps > 0.0 && fps <= 60.0) {
        bail!("--fps must be in (0, 60], got {fps}");
    }
    cfg.fps = fps;
    let start = Instant::now();
    let report = simulate_vboard_log(rig, &cfg, out)
        .with_context(|| format!("simulating the V-board log {}", out.display()))?;
    if json {
        let mut v = serde_json::to_value(&report)?;
        v["log"] = serde_json::to_value(out)?;
        v["elapsed_seconds"] = start.elapsed().as_secs_f64().into();
        crate::print_json(&v)?;
    } else {
        println!(
            "wrote {} ({:.1} s, {} poses): {} frames ({} blurred by the board's motion), scans {} (truth on /sim/truth)",
            out.display(),
            report.seconds,
            report.poses,
            report.images,
            report.images_blurred,
            report
                .scans
                .iter()
                .map(|(n, c)| format!("{n} {c}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(())
}
