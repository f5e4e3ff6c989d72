//! `lidarcam contour ...`: object contours in images.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use serde_json::json;

use lidarcam::contour::{ContourDetector, Detection, LabelOptions, paper_label};
use lidarcam::image_decode::read_image_file;
use lidarcam::output_file::{Output, refuse_overlap, save_image};

use crate::cli::values::{count_in, number_in, number_in_f32};
use crate::print_json;

/// Highest Canny threshold: the largest gradient magnitude imageproc's Sobel kernels give an
/// 8-bit image is 4 x 255 x sqrt(2), about 1442.
const MAX_CANNY: f32 = 1500.0;

#[derive(Subcommand)]
pub enum ContourCommand {
    /// Detect object outlines in an image with the CNN (tract, ONNX).
    Detect {
        #[arg(long)]
        image: PathBuf,
        /// The ONNX model (default: the model built into lidarcam).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Write an overlay: outlines over the image.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Probability above which a thinned pixel is an outline (default: the ODS threshold
        /// of the shipped model on its validation set).
        #[arg(long, default_value_t = 0.2, value_parser = number_in_f32(0.0, 1.0))]
        threshold: f32,
        #[arg(long)]
        json: bool,
    },
    /// The BSDS boundary benchmark (ODS, OIS, AP) and the paper's MSE on a dataset written by
    /// `sim contours` (DIR/images, DIR/labels), with a Canny baseline on the same data.
    Eval {
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        model: Option<PathBuf>,
        /// Use only the first N images.
        #[arg(long, value_parser = count_in(1usize, usize::MAX))]
        limit: Option<usize>,
        #[arg(long)]
        json: bool,
    },
    /// The paper's label pipeline on a photo: colour threshold, Canny, morphology, contour
    /// tracing and fill. Writes the outline label (255 on 0) the detector trains on.
    Label {
        #[arg(long)]
        image: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Pixels at least this saturated (HSV, 0-1) are object pixels.
        #[arg(long, default_value_t = 0.4, value_parser = number_in_f32(0.0, 1.0))]
        min_saturation: f32,
        /// Also take pixels farther than --background-distance from this colour: R,G,B.
        #[arg(long, value_parser = parse_rgb)]
        background: Option<[u8; 3]>,
        /// RGB distance, 0 to 442 (the cube's diagonal).
        #[arg(long, default_value_t = 60.0, value_parser = number_in_f32(0.0, 442.0))]
        background_distance: f32,
        /// Canny's low gradient threshold, 0 to 1500 (at most --canny-high).
        #[arg(long, default_value_t = 20.0, value_parser = number_in_f32(0.0, MAX_CANNY))]
        canny_low: f32,
        /// Canny's high gradient threshold, 0 to 1500 (at least --canny-low).
        #[arg(long, default_value_t = 50.0, value_parser = number_in_f32(0.0, MAX_CANNY))]
        canny_high: f32,
        /// Radius of the morphological closing, pixels (0 to 50).
        #[arg(long, default_value_t = 2, value_parser = count_in(0u8, 50))]
        close_radius: u8,
        /// Smallest object kept, pixels (0 to 1e9).
        #[arg(long, default_value_t = 60.0, value_parser = number_in(0.0, 1e9))]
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

fn load_detector(model: Option<PathBuf>) -> Result<ContourDetector> {
    Ok(ContourDetector::load_or_shipped(model.as_deref())?)
}

pub fn run(cmd: ContourCommand) -> Result<()> {
    match cmd {
        ContourCommand::Detect {
            image,
            model,
            out,
            threshold,
            json,
        } => {
            let model_path = model.clone();
            let mut detector = load_detector(model)?;
            detector.threshold = threshold;
            let mut inputs = vec![image.as_path()];
            inputs.extend(model_path.as_deref());
            if let Some(o) = &out {
                refuse_overlap(&inputs, &[Output::File(o)])?;
            }
            let img = read_image_file(&image)?.into_rgb8();
            let d = detector.detect(&img)?;
            if let Some(o) = &out {
                save_image(&overlay_contours(&img, &d), o)
                    .with_context(|| format!("writing {}", o.display()))?;
            }
            if json {
                print_json(&json!({
                    "image": image,
                    "width": img.width(),
                    "height": img.height(),
                    "objects": d.objects,
                    "timings_ms": {"pre": d.timings_ms[0], "inference": d.timings_ms[1], "post": d.timings_ms[2]},
                }))?;
            } else {
                println!(
                    "{}: {} object(s) in {:.1} ms (pre {:.1}, inference {:.1}, post {:.1})",
                    image.display(),
                    d.objects.len(),
                    d.timings_ms.iter().sum::<f64>(),
                    d.timings_ms[0],
                    d.timings_ms[1],
                    d.timings_ms[2]
                );
                for o in &d.objects {
                    println!("  area {:>8.0} px  bbox {:?}", o.area_px, o.bbox);
                }
            }
        }
        ContourCommand::Eval {
            data,
            model,
            limit,
            json,
        } => {
            let detector = load_detector(model)?;
            let report = lidarcam::contour::eval::evaluate_dataset(&detector, &data, limit)?;
            if json {
                print_json(&serde_json::to_value(&report)?)?;
            } else {
                println!(
                    "{} images: ODS F {:.3} (threshold {:.2}), OIS F {:.3}, AP {:.3}, MSE {:.4}; Canny ODS F {:.3}; {:.1} ms per image on one thread",
                    report.images,
                    report.ods_f,
                    report.ods_threshold,
                    report.ois_f,
                    report.ap,
                    report.mse,
                    report.canny_ods_f,
                    report.ms_per_image
                );
            }
        }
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
            refuse_overlap(&[&image], &[Output::File(&out)])?;
            if let Some(f) = &filled {
                refuse_overlap(&[&image], &[Output::File(f)])?;
            }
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
            if let Some(problem) = opts.problem() {
                bail!("{problem}");
            }
            let img = read_image_file(&image)?.into_rgb8();
            let r = paper_label(&img, &opts);
            save_image(&r.label, &out).with_context(|| format!("writing {}", out.display()))?;
            if let Some(f) = &filled {
                save_image(&r.filled, f).with_context(|| format!("writing {}", f.display()))?;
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

/// The image with the detected outlines drawn over it, in yellow.
fn overlay_contours(img: &image::RgbImage, d: &Detection) -> image::RgbImage {
    let mut out = img.clone();
    for o in &d.objects {
        let n = o.polygon.len();
        for i in 0..n {
            let (a, b) = (o.polygon[i], o.polygon[(i + 1) % n]);
            imageproc::drawing::draw_line_segment_mut(
                &mut out,
                (a[0], a[1]),
                (b[0], b[1]),
                image::Rgb([255, 230, 0]),
            );
        }
    }
    out
}
