//! JPEG decoding speed beside OpenCV: `python3 tools/bench_jpeg_opencv.py && cargo bench --bench jpeg`.
//!
//! The Python peer writes the JPEG files (OpenCV's encoder, quality 90, 4:2:0, baseline and
//! progressive, 640x480 and 1920x1080) and times `cv2.imdecode` on one thread; this times the
//! decoder every command uses (`image_decode::decode_compressed`, the image crate over
//! zune-jpeg) on the same files, and zune-jpeg called directly, and prints the ratio. Medians
//! of the thread CPU time of repeated decodes, on both sides: the machine is shared.

use std::path::Path;

use lidarcam::image_decode::decode_compressed;
use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;

/// CPU time of this thread, ms: on a shared machine, wall time mostly measures the other
/// processes (the Python peer measures the same way, `time.thread_time`).
fn thread_cpu_ms() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 * 1e-6
}

/// Median CPU time of `f`, repeated for at least `min_s` seconds of CPU and 10 times.
fn median_ms(min_s: f64, mut f: impl FnMut()) -> f64 {
    let mut times = Vec::new();
    let start = thread_cpu_ms();
    while thread_cpu_ms() - start < min_s * 1e3 || times.len() < 10 {
        let t = thread_cpu_ms();
        f();
        times.push(thread_cpu_ms() - t);
    }
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn main() {
    let quick = !std::env::args().any(|a| a == "--bench");
    let min_s = if quick { 0.05 } else { 1.0 };
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/jpeg-bench");
    let opencv: Option<serde_json::Value> = std::fs::read(dir.join("opencv.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    if opencv.is_none() {
        eprintln!(
            "no {}: run `python3 tools/bench_jpeg_opencv.py` first (it writes the JPEG files and OpenCV's times)",
            dir.join("opencv.json").display()
        );
        if quick {
            return;
        }
        std::process::exit(1);
    }
    let opencv = opencv.expect("checked");
    println!(
        "{:<24} {:>10} {:>12} {:>10} {:>16}",
        "file", "lidarcam", "zune direct", "OpenCV", "lidarcam/OpenCV"
    );
    for size in ["640x480", "1920x1080"] {
        for kind in ["baseline", "progressive"] {
            let key = format!("{size}-{kind}");
            let data =
                std::fs::read(dir.join(format!("{key}.jpg"))).expect("the bench's JPEG file");
            let ours = median_ms(min_s, || {
                let img = decode_compressed("jpeg", &data).expect("decodes");
                std::hint::black_box(img);
            });
            let zune = median_ms(min_s, || {
                let options = DecoderOptions::new_fast().jpeg_set_out_colorspace(ColorSpace::RGB);
                let mut d = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(&data), options);
                std::hint::black_box(d.decode().expect("decodes"));
            });
            let cv = opencv["ms"][&key].as_f64().unwrap_or(f64::NAN);
            println!(
                "{key:<24} {ours:>7.2} ms {zune:>9.2} ms {cv:>7.2} ms {:>16.2}",
                ours / cv
            );
        }
    }
    println!(
        "(OpenCV {} from {}; CPU time of one thread, median)",
        opencv["opencv"].as_str().unwrap_or("?"),
        opencv["source"].as_str().unwrap_or("?")
    );
}
