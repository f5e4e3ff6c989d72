//! `lidarcam contour ...`: object contours in images.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use serde_json::json;

use lidarcam::contour::{LabelOptions, paper_label};

use crate::print_json;

#[derive(Subcommand)]
pub enum ContourCommand {
    /// The paper's label pipeline on a photo: colour threshold, Canny, morphology, contour
    /// tracing and fill. Writes the outline label (255 on 0) the detector trains on.
    Label {
        #[arg(long)]
        image: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Pixels at least this saturated (HSV, 0-1) are object pixels.
        #[arg(long, default_value_t = 0.4)]
        min_saturation: f32,
        /// Also take pixels farther than --background-distance from this colour: R,G,B.
        #[arg(long, value_parser = parse_rgb)]
        background: Option<[u8; 3]>,
        #[arg(long, default_value_t = 60.0)]
        background_distance: f32,
        #[arg(long, default_value_t = 20.0)]
        canny_low: f32,
        #[arg(long, default_value_t = 50.0)]
        canny_high: f32,
        /// Radius of the morphological closing, pixels.
        #[arg(long, default_value_t = 2)]
        close_radius: u8,
        /// Smallest object kept, pixels.
        #[arg(long, default_value_t = 60.0)]
        min_area: f64,
        /// Also write the filled objects (255 on 0) here.
        #[arg(long)]
        filled: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

fn parse_rgb(s: &str) -> Result<[u8; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    match parts.as_slice() {
        [r, g, b] => {
            let c = |v: &str| v.parse::<u8>().map_err(|_| format!("`{v}` is not 0-255"));
            Ok([c(r)?, c(g)?, c(b)?])
        }
        _ => Err(format!("expected R,G,B, got `{s}`")),
    }
}

pub fn run(cmd: ContourCommand) -> Result<()> {
    match cmd {
        ContourCommand::Label {
            image,
            out,
            min_saturation,
            background,
            background_distance,
            canny_low,
            canny_high,
            close_radius,
            min_area,
            filled,
            json,
        } => {
            if !(0.0..=1.0).contains(&min_saturation) {
                bail!("--min-saturation must be in [0, 1], got {min_saturation}");
            }
            let img = image::open(&image)
                .with_context(|| format!("reading the image {}", image.display()))?
                .to_rgb8();
            let opts = LabelOptions {
                min_saturation,
                background,
                background_distance,
                canny_low,
                canny_high,
                close_radius,
                min_area,
                ..LabelOptions::default()
            };
            let r = paper_label(&img, &opts);
            r.label
                .save(&out)
                .with_context(|| format!("writing {}", out.display()))?;
            if let Some(f) = &filled {
                r.filled
                    .save(f)
                    .with_context(|| format!("writing {}", f.display()))?;
            }
            if json {
                print_json(&json!({
                    "image": image,
                    "label": out,
                    "width": img.width(),
                    "height": img.height(),
                    "objects": r.regions.iter().map(|g| json!({
                        "area_px": g.area, "bbox": g.bbox, "points": g.polygon.len(),
                    })).collect::<Vec<_>>(),
                }))?;
            } else {
                println!(
                    "{}: {} object(s); wrote {}",
                    image.display(),
                    r.regions.len(),
                    out.display()
                );
                for g in &r.regions {
                    println!("  area {:>7.0} px  bbox {:?}", g.area, g.bbox);
                }
            }
        }
    }
    Ok(())
}
