//! JPEG decoding speed beside OpenCV: `python3 tools/bench_jpeg_opencv.py && cargo bench --bench jpeg`.
//!
//! The Python peer writes the JPEG files (OpenCV's encoder, quality 90, 4:2:0, baseline and
//! progressive, 640x480 and 1920x1080) and times `cv2.imdecode` on one thread; this times the
//! decoder every command uses (`image_decode::decode_compressed`, the image crate over
//! zune-jpeg) on the same files, and zune-jpeg called directly, and prints the ratio; then the
//! grey decode (`image_decode::decode_bytes_grey`, luma only) beside OpenCV's
//! `IMREAD_GRAYSCALE`. Medians of the thread CPU time of repeated decodes, on both sides: the
//! machine is shared.
//!
//! For instruction counts (repeatable where times are not), both sides decode one file once:
//! `valgrind --tool=callgrind <this bench binary> --once KEY colour|grey|none` and
//! `python3 tools/bench_jpeg_opencv.py --once KEY colour|grey|none`; `none` reads the file
//! and decodes nothing, the count to subtract (README "JPEG decoding").

use std::path::Path;

use lidarcam::image_decode::{decode_bytes_grey, decode_compressed};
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

/// `--once KEY MODE`: one decode of `KEY.jpg` for callgrind (`MODE` colour, grey or none).
fn decode_once(dir: &Path, key: &str, mode: &str) {
    let path = dir.join(format!("{key}.jpg"));
    let data = std::fs::read(&path).unwrap_or_else(|e| {
        eprintln!(
            "{}: {e} (run `python3 tools/bench_jpeg_opencv.py` first)",
            path.display()
        );
        std::process::exit(1)
    });
    match mode {
        "colour" => drop(std::hint::black_box(
            decode_compressed("jpeg", &data).expect("decodes"),
        )),
        "grey" => drop(std::hint::black_box(
            decode_bytes_grey(&data).expect("decodes"),
        )),
        "none" => drop(std::hint::black_box(data)),
        _ => {
            eprintln!("--once KEY MODE: MODE is colour, grey or none, not `{mode}`");
            std::process::exit(2)
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/jpeg-bench");
    if let Some(i) = args.iter().position(|a| a == "--once") {
        match (args.get(i + 1), args.get(i + 2)) {
            (Some(key), Some(mode)) => return decode_once(&dir, key, mode),
            _ => {
                eprintln!("--once KEY MODE: e.g. --once 1920x1080-baseline grey");
                std::process::exit(2)
            }
        }
    }
    let quick = !args.iter().any(|a| a == "--bench");
    let min_s = if quick { 0.05 } else { 1.0 };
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
        "\n{:<24} {:>14} {:>14} {:>21}",
        "file, to grey", "lidarcam grey", "OpenCV grey", "lidarcam/OpenCV grey"
    );
    for size in ["640x480", "1920x1080"] {
        for kind in ["baseline", "progressive"] {
            let key = format!("{size}-{kind}");
            let data =
                std::fs::read(dir.join(format!("{key}.jpg"))).expect("the bench's JPEG file");
            let ours = median_ms(min_s, || {
                std::hint::black_box(decode_bytes_grey(&data).expect("decodes"));
            });
            let cv = opencv["ms_grey"][&key].as_f64().unwrap_or(f64::NAN);
            println!(
                "{key:<24} {ours:>11.2} ms {cv:>11.2} ms {:>21.2}",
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
