//! `lidarcam rig`: rig files.

use std::path::PathBuf;

use anyhow::Result;

use lidarcam::rig_draft::draft_rig;

#[derive(clap::Subcommand)]
pub enum RigCommand {
    /// Write a starting rig from a log: each LaserScan topic a 2D LiDAR, each image topic a
    /// camera, the Odometry topic the base, a PointCloud2 topic the 3D LiDAR, mountings from
    /// /tf_static; every guessed value is marked `# guessed:` in the file.
    Draft {
        /// An MCAP log or a ROS 1 bag.
        #[arg(long)]
        log: PathBuf,
        /// The rig file to write.
        #[arg(long)]
        out: PathBuf,
        /// Replace OUT if it exists.
        #[arg(long)]
        force: bool,
        /// Print one JSON object instead of the summary.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(what: RigCommand) -> Result<()> {
    match what {
        RigCommand::Draft {
            log,
            out,
            force,
            json,
        } => {
            lidarcam::output_file::refuse_overlap(
                &[&log],
                &[lidarcam::output_file::Output::File(&out)],
            )?;
            let draft = draft_rig(&log)?;
            draft.write(&out, force)?;
            let rig = &draft.rig;
            if json {
                let v = serde_json::json!({
                    "log": log,
                    "out": out,
                    "lidar2d": rig.lidars.iter().map(|l| serde_json::json!({
                        "name": l.name, "topic": l.topic(), "model": l.model, "height_m": l.height_m,
                    })).collect::<Vec<_>>(),
                    "cameras": rig.cameras.iter().map(|c| serde_json::json!({
                        "name": c.name, "topic": c.topic, "width": c.width, "height": c.height,
                        "intrinsics": c.intrinsics.is_some(),
                    })).collect::<Vec<_>>(),
                    "odom_topic": rig.base.as_ref().map(|b| b.odom_topic()),
                    "lidar3d": rig.lidar3d.as_ref().map(|l| serde_json::json!({
                        "name": l.name, "topic": l.topic(), "model": l.model,
                    })),
                    "guessed": draft.guessed,
                });
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                println!(
                    "wrote {}: {} 2D LiDAR(s), {} camera(s){}{}; {} guessed values marked `# guessed:`",
                    out.display(),
                    rig.lidars.len(),
                    rig.cameras.len(),
                    if rig.base.is_some() { ", the base" } else { "" },
                    if rig.lidar3d.is_some() {
                        ", a 3D LiDAR"
                    } else {
                        ""
                    },
                    draft.guessed.len()
                );
            }
            Ok(())
        }
    }
}
