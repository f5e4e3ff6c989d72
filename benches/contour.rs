//! Contour detector speed: `cargo bench --bench contour`.
//!
//! Per frame on one thread: pre-processing (resize, normalise), inference (tract, the shipped
//! `models/contour.onnx`) and post-processing (thinning, threshold, tracing), on rendered
//! 320x320 views and on 640x480 frames (resized first). Then throughput with one detector per
//! core, frames in parallel. Medians over the frames; the machine is shared, so compare
//! figures from one run.

use std::time::Instant;

use lidarcam::contour::detect::ContourDetector;
use lidarcam::sim::contours::render_contour_sample;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let quick = !std::env::args().any(|a| a == "--bench");
    let frames = if quick { 3 } else { 60 };
    let detector = ContourDetector::shipped().expect("the shipped model");
    let views: Vec<image::RgbImage> = (0..frames.min(12))
        .map(|i| {
            render_contour_sample(
                4242,
                i as u64,
                lidarcam::sim::camera::CameraProfile::Realistic,
            )
            .image
        })
        .collect();
    for (label, resize) in [
        ("320x320 view", None),
        ("640x480 frame", Some((640u32, 480u32))),
    ] {
        let imgs: Vec<image::RgbImage> = views
            .iter()
            .map(|v| match resize {
                None => v.clone(),
                Some((w, h)) => {
                    image::imageops::resize(v, w, h, image::imageops::FilterType::Triangle)
                }
            })
            .collect();
        // Warm up.
        detector.detect(&imgs[0]).unwrap();
        let (mut pre, mut run, mut post, mut total) = (vec![], vec![], vec![], vec![]);
        for i in 0..frames {
            let t = Instant::now();
            let d = detector.detect(&imgs[i % imgs.len()]).unwrap();
            total.push(t.elapsed().as_secs_f64() * 1e3);
            pre.push(d.timings_ms[0]);
            run.push(d.timings_ms[1]);
            post.push(d.timings_ms[2]);
        }
        let t = median(&mut total);
        println!(
            "{label:<14} one thread: {t:6.2} ms/frame ({:5.1} fps): pre {:.2}, inference {:.2}, post {:.2} ms",
            1e3 / t,
            median(&mut pre),
            median(&mut run),
            median(&mut post)
        );
    }
    // Throughput: one detector per thread, frames in parallel.
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let start = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                let d = ContourDetector::shipped().unwrap();
                for i in 0..frames {
                    d.detect(&views[i % views.len()]).unwrap();
                }
            });
        }
    });
    let per = start.elapsed().as_secs_f64() / (threads * frames) as f64;
    println!(
        "320x320 view   {threads} threads (one detector each): {:.1} fps in all (model loading included)",
        1.0 / per
    );
    println!(
        "model: 51,348 parameters, 160.6 M multiply-adds per 320x320 frame (models/contour.train.json)"
    );
}
