//! The map builder: speed per stage, accuracy against the simulator's truth, memory over a long
//! log. `cargo bench --bench map` runs all three; `-- speed`, `-- accuracy` or `-- memory`
//! (or `MAP_BENCH=speed,memory`) picks. Without `--bench` (a smoke run): an 8 s drive, one
//! seed, one timed run, three loops.
//!
//! - speed: a simulated drive (seed 1, 32 s) mapped with the exactly calibrated rig, on one
//!   thread: with the CNN, and with its contours given (the detector's results of a first
//!   pass, so the rest of the map alone is timed); frames per second and milliseconds per
//!   frame per stage, medians of 3 runs.
//! - accuracy: seeds 1-5, each a V-board session (nominal mounting) calibrated, then a drive
//!   mapped with the CNN and the calibrated rig: objects found, duplicated, invented, position
//!   and height errors; the same log mapped again on the true poses separates the map's own
//!   position error from the wheel odometry's drift.
//! - memory: the speed drive looped 10 times (about 5.5 minutes) into one log, mapped with
//!   the given contours; resident memory along the way, objects and voxels.
//!
//! Logs, rigs and calibrations are cached in `target/map-bench/` (delete it to start afresh);
//! the tables also go there as CSV.

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::time::Instant;

use lidarcam::contour::detect::{ContourDetector, DetectedObject};
use lidarcam::demo::{as_built_rig, calibrate_and_write, summary_table};
use lidarcam::log::mcap_log::LogWriter;
use lidarcam::log::msgs::{
    CompressedImageMsg, LaserScanMsg, OdometryMsg, RosMessage, TfMessage, Time,
};
use lidarcam::log::reader::{LogReader, decode};
use lidarcam::map::build::{
    ContourSource, GivenContours, MapConfig, MapReport, MapResult, Progress, build_map,
};
use lidarcam::map::truth::ObjectError;
use lidarcam::rig::{Rig, default_rig};
use lidarcam::session::Session;
use lidarcam::sim::drive::{DriveConfig, ObjectKind, exactly_calibrated_rig, simulate_drive};
use lidarcam::sim::vboard::{VBoardSessionConfig, simulate_vboard_session};

type Res<T> = Result<T, Box<dyn std::error::Error + Send + Sync>>;

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn median_of(it: impl Iterator<Item = f64>) -> f64 {
    let mut v: Vec<f64> = it.filter(|x| x.is_finite()).collect();
    median(&mut v)
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map(|x| format!("{x:.digits$}"))
        .unwrap_or_else(|| "-".into())
}

fn num(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        "-".into()
    }
}

/// CPU seconds of this thread and of the whole process.
fn cpu_seconds() -> (f64, f64) {
    let get = |who| {
        // SAFETY: getrusage writes the struct it is given; zeroed is a valid rusage.
        let mut u: libc::rusage = unsafe { std::mem::zeroed() };
        unsafe { libc::getrusage(who, &mut u) };
        let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        tv(u.ru_utime) + tv(u.ru_stime)
    };
    (get(libc::RUSAGE_THREAD), get(libc::RUSAGE_SELF))
}

/// `VmRSS` and `VmHWM` of this process, MiB.
fn rss_mib() -> (f64, f64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|kb| kb.parse::<f64>().ok())
            .map_or(f64::NAN, |kb| kb / 1024.0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// Resets the peak resident size (`VmHWM`) to the current one.
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn machine_notes() -> String {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    format!("machine: {cores} cores ({cpu}); shared, so compare figures from one run")
}

/// A full hash of an image's pixels.
fn image_hash(img: &image::RgbImage) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    img.as_raw().hash(&mut h);
    h.finish()
}

/// A cheap fingerprint of an image (every 97th byte).
fn fingerprint(img: &image::RgbImage) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for b in img.as_raw().iter().step_by(97) {
        b.hash(&mut h);
    }
    h.finish()
}

struct Bench {
    dir: PathBuf,
    quick: bool,
    detector: ContourDetector,
}

impl Bench {
    fn drive_seconds(&self) -> f64 {
        if self.quick { 8.0 } else { 32.0 }
    }

    /// Simulates a drive into `path` unless it is there (through a temporary file, so an
    /// interrupted run leaves no half log behind). Returns the seconds spent (0 if cached).
    fn drive(&self, rig: &Rig, seed: u64, path: &Path) -> Res<f64> {
        if path.exists() {
            return Ok(0.0);
        }
        let t = Instant::now();
        let tmp = path.with_extension("mcap.part");
        simulate_drive(rig, &DriveConfig::new(self.drive_seconds(), seed), &tmp)?;
        std::fs::rename(&tmp, path)?;
        Ok(t.elapsed().as_secs_f64())
    }
}

/// One map run, on this thread, with its wall time and CPU time (thread, process).
struct Run {
    result: MapResult,
    wall_s: f64,
    cpu_thread_s: f64,
    cpu_process_s: f64,
}

fn map_run(
    rig: &Rig,
    rig_path: &Path,
    log: &Path,
    source: &ContourSource,
    config: &MapConfig,
    progress: &mut dyn FnMut(Progress),
) -> Res<Run> {
    let (c0t, c0p) = cpu_seconds();
    let t = Instant::now();
    let result = build_map(rig, rig_path, log, source, config, progress)?;
    let wall_s = t.elapsed().as_secs_f64();
    let (c1t, c1p) = cpu_seconds();
    Ok(Run {
        result,
        wall_s,
        cpu_thread_s: c1t - c0t,
        cpu_process_s: c1p - c0p,
    })
}

/// The detector's results per frame index (and an index by image fingerprint), from one pass
/// over the log in the order the map sees the frames.
struct ContourCache {
    frames: Vec<(u64, GivenContours)>,
    by_fingerprint: HashMap<u64, usize>,
    seconds: f64,
}

impl ContourCache {
    fn build(
        detector: &ContourDetector,
        rig: &Rig,
        rig_path: &Path,
        log: &Path,
    ) -> Res<ContourCache> {
        let store: RefCell<HashMap<usize, (u64, GivenContours)>> = RefCell::new(HashMap::new());
        let given = |i: usize, img: &image::RgbImage| -> GivenContours {
            let out = match detector.detect(img) {
                Ok(d) => (d.objects, Some(d.edges)),
                Err(_) => (Vec::new(), None),
            };
            store
                .borrow_mut()
                .insert(i, (fingerprint(img), out.clone()));
            out
        };
        let t = Instant::now();
        build_map(
            rig,
            rig_path,
            log,
            &ContourSource::Given(&given),
            &MapConfig::default(),
            &mut |_| {},
        )?;
        let seconds = t.elapsed().as_secs_f64();
        let mut map = store.into_inner();
        let n = map.keys().max().map_or(0, |m| m + 1);
        let frames: Vec<(u64, GivenContours)> = (0..n)
            .map(|i| map.remove(&i).unwrap_or((0, (Vec::new(), None))))
            .collect();
        let by_fingerprint = frames
            .iter()
            .enumerate()
            .map(|(i, (fp, _))| (*fp, i))
            .collect();
        Ok(ContourCache {
            frames,
            by_fingerprint,
            seconds,
        })
    }

    /// Writes the cache (a plain little-endian dump) for the memory part's child processes,
    /// which must not run a map before the one they measure.
    fn save(&self, path: &Path) -> Res<()> {
        let mut out: Vec<u8> = Vec::new();
        let u32_ = |out: &mut Vec<u8>, v: usize| out.extend_from_slice(&(v as u32).to_le_bytes());
        u32_(&mut out, self.frames.len());
        for (fp, (objs, edges)) in &self.frames {
            out.extend_from_slice(&fp.to_le_bytes());
            u32_(&mut out, objs.len());
            for o in objs {
                u32_(&mut out, o.polygon.len());
                for p in &o.polygon {
                    out.extend_from_slice(&p[0].to_le_bytes());
                    out.extend_from_slice(&p[1].to_le_bytes());
                }
                out.extend_from_slice(&o.area_px.to_le_bytes());
                for v in o.bbox {
                    out.extend_from_slice(&v.to_le_bytes());
                }
                out.push(o.closed as u8);
            }
            match edges {
                Some(e) => {
                    out.push(1);
                    u32_(&mut out, e.width() as usize);
                    u32_(&mut out, e.height() as usize);
                    out.extend_from_slice(e.as_raw());
                }
                None => out.push(0),
            }
        }
        std::fs::write(path, out)?;
        Ok(())
    }

    fn load(path: &Path) -> Res<ContourCache> {
        let data = std::fs::read(path)?;
        let mut at = 0usize;
        let mut take = |n: usize| -> Res<&[u8]> {
            let s = data
                .get(at..at + n)
                .ok_or_else(|| format!("{}: truncated", path.display()))?;
            at += n;
            Ok(s)
        };
        fn arr<const N: usize>(s: &[u8]) -> [u8; N] {
            s.try_into().expect("sized by the caller")
        }
        let n = u32::from_le_bytes(arr(take(4)?)) as usize;
        let mut frames = Vec::with_capacity(n);
        for _ in 0..n {
            let fp = u64::from_le_bytes(arr(take(8)?));
            let nobj = u32::from_le_bytes(arr(take(4)?)) as usize;
            let mut objs = Vec::with_capacity(nobj);
            for _ in 0..nobj {
                let np = u32::from_le_bytes(arr(take(4)?)) as usize;
                let mut polygon = Vec::with_capacity(np);
                for _ in 0..np {
                    let x = f32::from_le_bytes(arr(take(4)?));
                    let y = f32::from_le_bytes(arr(take(4)?));
                    polygon.push([x, y]);
                }
                let area_px = f64::from_le_bytes(arr(take(8)?));
                let mut bbox = [0f32; 4];
                for v in &mut bbox {
                    *v = f32::from_le_bytes(arr(take(4)?));
                }
                let closed = take(1)?[0] != 0;
                objs.push(DetectedObject {
                    polygon,
                    area_px,
                    bbox,
                    closed,
                });
            }
            let edges = if take(1)?[0] == 1 {
                let w = u32::from_le_bytes(arr(take(4)?));
                let h = u32::from_le_bytes(arr(take(4)?));
                let px = take(w as usize * h as usize)?.to_vec();
                Some(image::GrayImage::from_raw(w, h, px).ok_or("edge map size")?)
            } else {
                None
            };
            frames.push((fp, (objs, edges)));
        }
        let by_fingerprint = frames
            .iter()
            .enumerate()
            .map(|(i, (fp, _))| (*fp, i))
            .collect();
        Ok(ContourCache {
            frames,
            by_fingerprint,
            seconds: 0.0,
        })
    }

    /// Bytes held (edge maps and polygons).
    fn bytes(&self) -> usize {
        self.frames
            .iter()
            .map(|(_, (objs, edges))| {
                edges.as_ref().map_or(0, |e| e.as_raw().len())
                    + objs.iter().map(|o| o.polygon.len() * 8 + 48).sum::<usize>()
            })
            .sum()
    }
}

// ---------------------------------------------------------------------------------------------
// Speed

struct SpeedSetup {
    rig: Rig,
    rig_path: PathBuf,
    log: PathBuf,
    cache: ContourCache,
}

fn cache_path(b: &Bench) -> PathBuf {
    b.dir
        .join(format!("contours-seed1-{:.0}s.bin", b.drive_seconds()))
}

/// The speed drive (simulated unless cached) and its exactly calibrated rig; the contour
/// cache from the CNN (`cnn`), or as the last CNN pass saved it.
fn speed_setup(b: &Bench, cnn: bool) -> Res<SpeedSetup> {
    let secs = b.drive_seconds();
    let log = b.dir.join(format!("drive-seed1-{secs:.0}s.mcap"));
    let sim = b.drive(&default_rig(), 1, &log)?;
    if sim > 0.0 {
        println!(
            "simulated the drive (seed 1, {secs:.0} s) in {sim:.1} s: {}",
            log.display()
        );
    } else {
        println!("drive (seed 1, {secs:.0} s) cached: {}", log.display());
    }
    let rig = exactly_calibrated_rig(&default_rig());
    let rig_path = b.dir.join("exact-rig.toml");
    if cnn {
        rig.save(
            &rig_path,
            "The default rig, exactly calibrated (sim::drive::exactly_calibrated_rig).",
        )?;
    }
    let cache = if cnn {
        let cache = ContourCache::build(&b.detector, &rig, &rig_path, &log)?;
        cache.save(&cache_path(b))?;
        println!(
            "contour cache: {} frames in {:.1} s (the CNN over every mapped frame once; {:.1} MiB held)",
            cache.frames.len(),
            cache.seconds,
            cache.bytes() as f64 / (1 << 20) as f64
        );
        cache
    } else {
        ContourCache::load(&cache_path(b))?
    };
    Ok(SpeedSetup {
        rig,
        rig_path,
        log,
        cache,
    })
}

/// A source's label, its runs' figures ([`run_figures`]) and CPU seconds (thread, process).
type SpeedRows = (&'static str, Vec<[f64; 7]>, Vec<(f64, f64)>);

/// Per-run figures: frames/s (whole job), frames/s without decoding, and ms per frame of
/// read, decode, contour, geometry, fusion.
fn run_figures(run: &Run) -> [f64; 7] {
    let r = &run.result.report;
    let f = r.frames.max(1) as f64;
    let t = &r.times;
    [
        f / run.wall_s,
        f / (run.wall_s - t.decode_ms * 1e-3),
        t.read_ms / f,
        t.decode_ms / f,
        t.contour_ms / f,
        t.geometry_ms / f,
        t.fusion_ms / f,
    ]
}

fn speed(b: &Bench, setup: &SpeedSetup) -> Res<()> {
    let runs = if b.quick { 1 } else { 3 };
    let config = MapConfig::default();
    let misses = Cell::new(0usize);
    let cache = &setup.cache;
    let given = |i: usize, img: &image::RgbImage| -> GivenContours {
        match cache.frames.get(i) {
            Some((fp, c)) if *fp == fingerprint(img) => c.clone(),
            _ => {
                misses.set(misses.get() + 1);
                (Vec::new(), None)
            }
        }
    };
    let mut csv = String::from(
        "source,run,frames,wall_s,fps,fps_without_decode,read_ms,decode_ms,contour_ms,geometry_ms,fusion_ms,cpu_thread_s,cpu_process_s\n",
    );
    let mut table: Vec<SpeedRows> = Vec::new();
    let mut maps: Vec<MapReport> = Vec::new();
    for (label, source) in [
        ("cnn", ContourSource::Cnn(&b.detector)),
        ("given", ContourSource::Given(&given)),
    ] {
        let mut figs = Vec::new();
        let mut cpu = Vec::new();
        for k in 0..runs {
            let run = map_run(
                &setup.rig,
                &setup.rig_path,
                &setup.log,
                &source,
                &config,
                &mut |_| {},
            )?;
            let f = run_figures(&run);
            csv.push_str(&format!(
                "{label},{k},{},{:.4},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}\n",
                run.result.report.frames,
                run.wall_s,
                f[0],
                f[1],
                f[2],
                f[3],
                f[4],
                f[5],
                f[6],
                run.cpu_thread_s,
                run.cpu_process_s
            ));
            figs.push(f);
            cpu.push((run.cpu_thread_s, run.cpu_process_s));
            if k == 0 {
                maps.push(run.result.report);
            }
        }
        table.push((label, figs, cpu));
    }
    std::fs::write(b.dir.join("speed.csv"), csv)?;
    let r = &maps[0];
    println!();
    println!(
        "speed: drive seed 1, {:.0} s, {} images, {} frames mapped, exactly calibrated rig; one thread; median of {runs} run(s)",
        b.drive_seconds(),
        r.pairing.images,
        r.frames
    );
    println!(
        "{:<34} {:>8} {:>9} {:>7} {:>7} {:>8} {:>9} {:>7}",
        "", "frames/s", "ms/frame", "read", "decode", "contour", "geometry", "fusion"
    );
    for (label, figs, _) in &table {
        let m = |i: usize| median_of(figs.iter().map(|f| f[i]));
        let rows: Vec<(String, f64, bool)> = if *label == "cnn" {
            vec![("with the CNN (whole job)".into(), m(0), true)]
        } else {
            vec![
                ("without the CNN (given contours)".into(), m(0), true),
                ("  and without image decoding".into(), m(1), false),
            ]
        };
        for (name, fps, with_decode) in rows {
            println!(
                "{name:<34} {fps:>8.1} {:>9.2} {:>7.2} {:>7} {:>8.2} {:>9.2} {:>7.2}",
                1e3 / fps,
                m(2),
                if with_decode {
                    format!("{:.2}", m(3))
                } else {
                    "-".into()
                },
                m(4),
                m(5),
                m(6)
            );
        }
    }
    println!(
        "(stage columns: ms per frame summed inside build_map; \"contour\" with given contours is the lookup and copy)"
    );
    for (label, _, cpu) in &table {
        let t: f64 = cpu.iter().map(|c| c.0).sum();
        let p: f64 = cpu.iter().map(|c| c.1).sum();
        println!(
            "{label}: CPU {t:.2} s on the mapping thread, {p:.2} s for the whole process (equal: nothing else ran)"
        );
    }
    let same = maps[0].objects == maps[1].objects;
    println!(
        "objects: CNN map {} ({} lidar + {} virtual voxels), given-contour map {} ({} + {}) ({}); given-contour misses: {}",
        maps[0].objects.len(),
        maps[0].lidar_points,
        maps[0].virtual_points,
        maps[1].objects.len(),
        maps[1].lidar_points,
        maps[1].virtual_points,
        if same {
            "identical"
        } else {
            "DIFFERENT from the CNN map"
        },
        misses.get()
    );
    if let Some(t) = &maps[0].truth {
        println!(
            "truth (CNN map): {} of {} objects found, {} duplicated, {} invented; position {} cm, height {} %",
            t.objects_found,
            t.objects_true,
            t.objects_duplicated,
            t.objects_invented,
            opt(t.position_error_cm, 1),
            opt(t.height_error_pct, 1)
        );
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Accuracy

const KINDS: [(ObjectKind, &str); 4] = [
    (ObjectKind::Cone, "cone"),
    (ObjectKind::Box, "box"),
    (ObjectKind::Ball, "ball"),
    (ObjectKind::Cabinet, "cabinet"),
];

fn kind_name(k: ObjectKind) -> &'static str {
    KINDS.iter().find(|(x, _)| *x == k).map_or("?", |(_, n)| n)
}

struct SeedResult {
    seed: u64,
    objects_true: usize,
    objects_in_scene: usize,
    found: usize,
    duplicated: usize,
    invented: usize,
    position_cm: Option<f64>,
    position_true_poses_cm: Option<f64>,
    world_cm: Option<f64>,
    height_pct: Option<f64>,
    height_ray_pct: Option<f64>,
    /// Per true object seen enough: its errors, and its position error on the true poses.
    objects: Vec<ObjectRow>,
}

/// A true object's errors and its position error on the true poses.
type ObjectRow = (ObjectError, Option<f64>);

fn accuracy_seed(b: &Bench, seed: u64, min_frames: usize) -> Res<SeedResult> {
    let dir = b.dir.join(format!("seed-{seed}"));
    std::fs::create_dir_all(&dir)?;
    let rig = default_rig();
    let calibrated_path = dir.join("calibrated-rig.toml");
    let log = dir.join(format!("drive-{:.0}s.mcap", b.drive_seconds()));
    let summary_path = dir.join("calibration.txt");
    let mut notes = Vec::new();
    if !calibrated_path.exists() || !log.exists() {
        let session_dir = dir.join("session");
        let session = match Session::open(&session_dir)
            .ok()
            .filter(|s| s.truth.is_some())
        {
            Some(s) => s,
            None => {
                let t = Instant::now();
                let mut cfg = VBoardSessionConfig::new(15, seed);
                cfg.perturb_mounting = false;
                let sim = simulate_vboard_session(&rig, &cfg)?;
                let s = Session::write(
                    &session_dir,
                    &sim.camera,
                    &sim.lidars,
                    &sim.poses,
                    Some(&sim.truth),
                )?;
                notes.push(format!(
                    "session simulated in {:.1} s",
                    t.elapsed().as_secs_f64()
                ));
                s
            }
        };
        if !calibrated_path.exists() {
            let t = Instant::now();
            let (report, _) = calibrate_and_write(
                &session,
                &rig,
                Path::new("calib/kobuki-two-rplidar.toml"),
                &calibrated_path,
            )?;
            std::fs::write(&summary_path, summary_table(&report))?;
            notes.push(format!("calibrated in {:.1} s", t.elapsed().as_secs_f64()));
        }
        let truth = session
            .truth
            .as_ref()
            .expect("a simulated session has its truth");
        let sim = b.drive(&as_built_rig(&rig, truth), seed, &log)?;
        if sim > 0.0 {
            notes.push(format!("drive simulated in {sim:.1} s"));
        }
    }
    if notes.is_empty() {
        notes.push("session, calibration and drive cached".into());
    }
    let calibrated = Rig::load(&calibrated_path)?;
    // The CNN over each frame once; the second map (true poses) sees the same images.
    let store: RefCell<HashMap<u64, GivenContours>> = RefCell::new(HashMap::new());
    let cnn = |_: usize, img: &image::RgbImage| -> GivenContours {
        let key = image_hash(img);
        if let Some(c) = store.borrow().get(&key) {
            return c.clone();
        }
        let out = match b.detector.detect(img) {
            Ok(d) => (d.objects, Some(d.edges)),
            Err(_) => (Vec::new(), None),
        };
        store.borrow_mut().insert(key, out.clone());
        out
    };
    let source = ContourSource::Given(&cnn);
    let odom = map_run(
        &calibrated,
        &calibrated_path,
        &log,
        &source,
        &MapConfig::default(),
        &mut |_| {},
    )?;
    let true_poses = map_run(
        &calibrated,
        &calibrated_path,
        &log,
        &source,
        &MapConfig {
            odom_topic: Some("/sim/ground_truth/odom".into()),
            ..MapConfig::default()
        },
        &mut |_| {},
    )?;
    notes.push(format!(
        "mapped in {:.1} s (CNN), again on the true poses in {:.1} s",
        odom.wall_s, true_poses.wall_s
    ));
    let t = odom
        .result
        .report
        .truth
        .clone()
        .ok_or("the drive log carries no truth")?;
    let tt = true_poses
        .result
        .report
        .truth
        .clone()
        .ok_or("the drive log carries no truth")?;
    let objects: Vec<(ObjectError, Option<f64>)> = t
        .per_object
        .iter()
        .filter(|e| e.frames_visible >= min_frames)
        .map(|e| {
            let on_true = tt
                .per_object
                .iter()
                .find(|x| x.truth_id == e.truth_id)
                .and_then(|x| x.position_error_cm);
            (e.clone(), on_true)
        })
        .collect();
    let res = SeedResult {
        seed,
        objects_true: t.objects_true,
        objects_in_scene: t.objects_in_scene,
        found: t.objects_found,
        duplicated: t.objects_duplicated,
        invented: t.objects_invented,
        position_cm: t.position_error_cm,
        position_true_poses_cm: tt.position_error_cm,
        world_cm: t.position_error_world_cm,
        height_pct: t.height_error_pct,
        height_ray_pct: t.height_ray_error_pct,
        objects,
    };
    println!();
    println!("accuracy, seed {seed}: {}", notes.join(", "));
    if let Ok(s) = std::fs::read_to_string(&summary_path) {
        println!("calibration (nominal mounting, 15 poses):");
        for l in s.lines() {
            println!("  {l}");
        }
    }
    println!(
        "objects: {} true (seen in >= {min_frames} frames; {} in the scene), {} found, {} duplicated, {} invented; true-pose map: {} found, {} duplicated, {} invented",
        res.objects_true,
        res.objects_in_scene,
        res.found,
        res.duplicated,
        res.invented,
        tt.objects_found,
        tt.objects_duplicated,
        tt.objects_invented
    );
    println!(
        "  {:>3} {:<8} {:>6} {:>6} {:>8} {:>14} {:>9} {:>9} {:>7}",
        "id", "kind", "frames", "found", "pos cm", "true-pose cm", "world cm", "height %", "ray %"
    );
    for (e, on_true) in &res.objects {
        println!(
            "  {:>3} {:<8} {:>6} {:>6} {:>8} {:>14} {:>9} {:>9} {:>7}",
            e.truth_id,
            kind_name(e.kind),
            e.frames_visible,
            if e.map_id.is_some() { "yes" } else { "no" },
            opt(e.position_error_cm, 1),
            opt(*on_true, 1),
            opt(e.position_error_world_cm, 1),
            opt(e.height_error_pct, 1),
            opt(e.height_ray_error_pct, 1)
        );
    }
    println!(
        "  medians: position {} cm (true poses {} cm), world {} cm, height {} % ({} objects), ray height {} % ({} objects)",
        opt(res.position_cm, 1),
        opt(res.position_true_poses_cm, 1),
        opt(res.world_cm, 1),
        opt(res.height_pct, 1),
        t.height_error_objects,
        opt(res.height_ray_pct, 1),
        t.height_ray_error_objects
    );
    Ok(res)
}

fn accuracy(b: &Bench) -> Res<()> {
    let seeds: Vec<u64> = if b.quick { vec![1] } else { (1..=5).collect() };
    let min_frames = MapConfig::default().min_frames;
    let mut results = Vec::new();
    for &seed in &seeds {
        match accuracy_seed(b, seed, min_frames) {
            Ok(r) => results.push(r),
            Err(e) => println!("accuracy, seed {seed}: failed: {e}"),
        }
    }
    let mut csv = String::from(
        "seed,objects_in_scene,objects_true,objects_found,objects_duplicated,objects_invented,position_error_cm,position_error_true_poses_cm,position_error_world_cm,height_error_pct,height_ray_error_pct\n",
    );
    let mut obj_csv = String::from(
        "seed,truth_id,kind,height_true_m,frames_visible,found,position_error_cm,position_error_true_poses_cm,position_error_world_cm,height_error_pct,height_ray_error_pct\n",
    );
    let o = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.3}"));
    for r in &results {
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{}\n",
            r.seed,
            r.objects_in_scene,
            r.objects_true,
            r.found,
            r.duplicated,
            r.invented,
            o(r.position_cm),
            o(r.position_true_poses_cm),
            o(r.world_cm),
            o(r.height_pct),
            o(r.height_ray_pct)
        ));
        for (e, t) in &r.objects {
            obj_csv.push_str(&format!(
                "{},{},{},{},{},{},{},{},{},{},{}\n",
                r.seed,
                e.truth_id,
                kind_name(e.kind),
                e.height_true_m,
                e.frames_visible,
                e.map_id.is_some(),
                o(e.position_error_cm),
                o(*t),
                o(e.position_error_world_cm),
                o(e.height_error_pct),
                o(e.height_ray_error_pct)
            ));
        }
    }
    std::fs::write(b.dir.join("accuracy.csv"), csv)?;
    std::fs::write(b.dir.join("accuracy-objects.csv"), obj_csv)?;
    println!();
    println!(
        "accuracy over {} seeds (CNN contours, V-board-calibrated rig, wheel odometry; \"true poses\": the same log on /sim/ground_truth/odom)",
        results.len()
    );
    println!(
        "{:>6} {:>5} {:>5} {:>4} {:>4} {:>7} {:>13} {:>9} {:>9} {:>7}",
        "seed",
        "true",
        "found",
        "dup",
        "inv",
        "pos cm",
        "true-pose cm",
        "world cm",
        "height %",
        "ray %"
    );
    for r in &results {
        println!(
            "{:>6} {:>5} {:>5} {:>4} {:>4} {:>7} {:>13} {:>9} {:>9} {:>7}",
            r.seed,
            r.objects_true,
            r.found,
            r.duplicated,
            r.invented,
            opt(r.position_cm, 1),
            opt(r.position_true_poses_cm, 1),
            opt(r.world_cm, 1),
            opt(r.height_pct, 1),
            opt(r.height_ray_pct, 1)
        );
    }
    let m = |f: &dyn Fn(&SeedResult) -> Option<f64>| median_of(results.iter().filter_map(f));
    let mi = |f: &dyn Fn(&SeedResult) -> usize| median_of(results.iter().map(|r| f(r) as f64));
    println!(
        "{:>6} {:>5} {:>5} {:>4} {:>4} {:>7} {:>13} {:>9} {:>9} {:>7}",
        "median",
        num(mi(&|r| r.objects_true), 0),
        num(mi(&|r| r.found), 0),
        num(mi(&|r| r.duplicated), 0),
        num(mi(&|r| r.invented), 0),
        num(m(&|r| r.position_cm), 1),
        num(m(&|r| r.position_true_poses_cm), 1),
        num(m(&|r| r.world_cm), 1),
        num(m(&|r| r.height_pct), 1),
        num(m(&|r| r.height_ray_pct), 1)
    );
    let total = |f: &dyn Fn(&SeedResult) -> usize| results.iter().map(f).sum::<usize>();
    println!(
        "{:>6} {:>5} {:>5} {:>4} {:>4}",
        "total",
        total(&|r| r.objects_true),
        total(&|r| r.found),
        total(&|r| r.duplicated),
        total(&|r| r.invented)
    );
    println!();
    println!(
        "per kind: median over all found objects of the kind in the {} seeds",
        results.len()
    );
    println!(
        "{:<8} {:>5} {:>7} {:>13} {:>9} {:>9} {:>7}",
        "kind", "found", "pos cm", "true-pose cm", "world cm", "height %", "ray %"
    );
    for (kind, name) in KINDS {
        let objs: Vec<&ObjectRow> = results
            .iter()
            .flat_map(|r| r.objects.iter())
            .filter(|(e, _)| e.kind == kind)
            .collect();
        let found: Vec<_> = objs.iter().filter(|(e, _)| e.map_id.is_some()).collect();
        let m =
            |f: &dyn Fn(&ObjectRow) -> Option<f64>| median_of(found.iter().filter_map(|x| f(x)));
        println!(
            "{name:<8} {:>5} {:>7} {:>13} {:>9} {:>9} {:>7}",
            format!("{}/{}", found.len(), objs.len()),
            num(m(&|x| x.0.position_error_cm), 1),
            num(m(&|x| x.1), 1),
            num(m(&|x| x.0.position_error_world_cm), 1),
            num(m(&|x| x.0.height_error_pct), 1),
            num(m(&|x| x.0.height_ray_error_pct), 1)
        );
    }
    println!(
        "tables: {}, {}",
        b.dir.join("accuracy.csv").display(),
        b.dir.join("accuracy-objects.csv").display()
    );
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Memory

/// Writes `loops` copies of `src` one after the other into `out` (every stamp shifted by the
/// log's span plus 0.5 s per loop; `/sim/*` dropped, `/tf_static` once). Returns the messages
/// written and the span.
fn loop_log(src: &Path, out: &Path, loops: usize) -> Res<(u64, f64)> {
    let (mut first, mut last) = (u64::MAX, 0u64);
    for m in LogReader::open(src)? {
        first = first.min(m.log_time_ns);
        last = last.max(m.log_time_ns);
    }
    let span_ns = last.saturating_sub(first);
    let step_ns = span_ns + 500_000_000;
    let tmp = out.with_extension("mcap.part");
    let mut w = LogWriter::create(&tmp)?;
    w.sync_chunks = false;
    let mut written = 0u64;
    for k in 0..loops as u64 {
        let shift = k * step_ns;
        let stamp = |t: Time| Time::from_nanos(t.to_nanos() + shift);
        for m in LogReader::open(src)? {
            if m.topic.starts_with("/sim/") || (k > 0 && m.topic == "/tf_static") {
                continue;
            }
            let at = m.log_time_ns + shift;
            let ty = m.type_name.as_str();
            if ty == LaserScanMsg::ROS2_TYPE {
                let mut s: LaserScanMsg = decode(&m)?;
                s.header.stamp = stamp(s.header.stamp);
                w.write(&m.topic, at, &s)?;
            } else if ty == CompressedImageMsg::ROS2_TYPE {
                let mut s: CompressedImageMsg = decode(&m)?;
                s.header.stamp = stamp(s.header.stamp);
                w.write(&m.topic, at, &s)?;
            } else if ty == OdometryMsg::ROS2_TYPE {
                let mut s: OdometryMsg = decode(&m)?;
                s.header.stamp = stamp(s.header.stamp);
                w.write(&m.topic, at, &s)?;
            } else if ty == TfMessage::ROS2_TYPE {
                let mut s: TfMessage = decode(&m)?;
                for t in &mut s.transforms {
                    t.header.stamp = stamp(t.header.stamp);
                }
                w.write(&m.topic, at, &s)?;
            } else {
                continue;
            }
            written += 1;
        }
    }
    w.finish()?;
    std::fs::rename(&tmp, out)?;
    Ok((written, span_ns as f64 * 1e-9))
}

#[derive(serde::Serialize, serde::Deserialize)]
struct MemoryRun {
    loops: usize,
    frames: u64,
    objects: usize,
    lidar_points: usize,
    virtual_points: usize,
    wall_s: f64,
    /// VmRSS (MiB) after the contour cache was built, before mapping.
    rss_before: f64,
    /// VmHWM over the mapping (reset before it).
    rss_peak: f64,
    /// After build_map returned, the map still held.
    rss_after: f64,
    /// (fraction of the log's bytes, frames, VmRSS MiB) at every progress call (every 100 ms).
    samples: Vec<(f64, u64, f64)>,
    /// Frames whose image did not match the cached frame index modulo the frames per loop.
    misses: usize,
    cache_mib: f64,
}

fn memory_run(setup: &SpeedSetup, log: &Path, loops: usize) -> Res<MemoryRun> {
    let cache = &setup.cache;
    let per_loop = cache.frames.len().max(1);
    let misses = Cell::new(0usize);
    let given = |i: usize, img: &image::RgbImage| -> GivenContours {
        let fp = fingerprint(img);
        let (want, c) = &cache.frames[i % per_loop];
        if *want == fp {
            return c.clone();
        }
        misses.set(misses.get() + 1);
        match cache.by_fingerprint.get(&fp) {
            Some(&j) => cache.frames[j].1.clone(),
            None => (Vec::new(), None),
        }
    };
    let mut samples = Vec::new();
    let mut progress = |p: Progress| {
        samples.push((
            p.bytes as f64 / p.total_bytes.max(1) as f64,
            p.frames,
            rss_mib().0,
        ));
    };
    reset_peak_rss();
    let rss_before = rss_mib().0;
    let run = map_run(
        &setup.rig,
        &setup.rig_path,
        log,
        &ContourSource::Given(&given),
        &MapConfig::default(),
        &mut progress,
    )?;
    let (rss_after, rss_peak) = rss_mib();
    let r = &run.result.report;
    Ok(MemoryRun {
        loops,
        frames: r.frames,
        objects: r.objects.len(),
        lidar_points: r.lidar_points,
        virtual_points: r.virtual_points,
        wall_s: run.wall_s,
        rss_before,
        rss_peak,
        rss_after,
        samples,
        misses: misses.get(),
        cache_mib: cache.bytes() as f64 / (1 << 20) as f64,
    })
}

fn long_log_path(b: &Bench, loops: usize) -> PathBuf {
    b.dir
        .join(format!("long-{loops}x{:.0}s.mcap", b.drive_seconds()))
}

fn memory_loops(b: &Bench) -> usize {
    if b.quick { 3 } else { 10 }
}

/// The child process of the memory part: a fresh process (so the figures are not those of
/// the allocator's leftovers from the other parts) builds the contour cache, maps one loop or
/// the long log, and prints its figures as one JSON line.
fn memory_child(b: &Bench, loops: usize) -> Res<()> {
    let setup = speed_setup(b, false)?;
    let log = if loops == 1 {
        setup.log.clone()
    } else {
        long_log_path(b, loops)
    };
    let run = memory_run(&setup, &log, loops)?;
    println!("RESULT {}", serde_json::to_string(&run)?);
    Ok(())
}

fn memory_in_child(b: &Bench, loops: usize) -> Res<MemoryRun> {
    let mut cmd = std::process::Command::new(std::env::current_exe()?);
    cmd.arg("--memory-child").arg(loops.to_string());
    if !b.quick {
        cmd.arg("--bench");
    }
    let out = cmd.output()?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    match stdout.lines().find_map(|l| l.strip_prefix("RESULT ")) {
        Some(json) => Ok(serde_json::from_str(json)?),
        None => Err(format!(
            "the memory child ({loops} loops) failed: {}{}",
            stdout,
            String::from_utf8_lossy(&out.stderr)
        )
        .into()),
    }
}

fn memory(b: &Bench, setup: &SpeedSetup) -> Res<()> {
    let loops = memory_loops(b);
    let long = long_log_path(b, loops);
    if !long.exists() {
        let t = Instant::now();
        let (n, span) = loop_log(&setup.log, &long, loops)?;
        println!(
            "long log: {loops} loops of the {span:.1} s drive, {n} messages, {:.0} MiB, written in {:.1} s: {}",
            std::fs::metadata(&long)?.len() as f64 / (1 << 20) as f64,
            t.elapsed().as_secs_f64(),
            long.display()
        );
    } else {
        println!("long log cached: {}", long.display());
    }
    let one = memory_in_child(b, 1)?;
    let many = memory_in_child(b, loops)?;
    let mut csv = String::from("loops,fraction_of_log,frames,rss_mib\n");
    for r in [&one, &many] {
        for (f, n, rss) in &r.samples {
            csv.push_str(&format!("{},{f:.4},{n},{rss:.2}\n", r.loops));
        }
    }
    std::fs::write(b.dir.join("memory.csv"), csv)?;
    println!();
    println!(
        "memory: the speed drive looped {loops} times ({:.1} min of driving), given contours, one thread; VmRSS of a fresh process each (holding the contour cache, {:.1} MiB, and the model)",
        loops as f64 * (b.drive_seconds() + 0.5) / 60.0,
        many.cache_mib
    );
    // The reader's byte count ends short of the file (the summary is not read): fractions
    // are of the last progress call's.
    let end = many.samples.last().map_or(1.0, |s| s.0).max(1e-9);
    println!("{:>8} {:>7} {:>9}", "log", "frames", "RSS MiB");
    println!("{:>8} {:>7} {:>9.1}", "start", 0, many.rss_before);
    for tenth in 1..=10 {
        let at = tenth as f64 / 10.0;
        if let Some((_, n, rss)) = many.samples.iter().find(|s| s.0 / end >= at - 1e-9) {
            println!("{:>7}% {n:>7} {rss:>9.1}", tenth * 10);
        }
    }
    println!();
    println!(
        "{:<9} {:>6} {:>7} {:>7} {:>12} {:>14} {:>9} {:>8} {:>7} {:>6}",
        "log",
        "frames",
        "seconds",
        "objects",
        "lidar voxels",
        "virtual voxels",
        "RSS start",
        "RSS peak",
        "RSS end",
        "growth"
    );
    for r in [&one, &many] {
        println!(
            "{:<9} {:>6} {:>7.1} {:>7} {:>12} {:>14} {:>9.1} {:>8.1} {:>7.1} {:>6.1}",
            format!("{} loop{}", r.loops, if r.loops == 1 { "" } else { "s" }),
            r.frames,
            r.wall_s,
            r.objects,
            r.lidar_points,
            r.virtual_points,
            r.rss_before,
            r.rss_peak,
            r.rss_after,
            r.rss_peak - r.rss_before
        );
    }
    println!(
        "(MiB; start: before build_map, the contour cache built; peak: VmHWM over build_map; end: after it returned, the map still held; growth: peak - start)"
    );
    println!(
        "frames whose image did not match the cached frame (index modulo {}; found by fingerprint instead): {} of {}",
        one.frames, many.misses, many.frames
    );
    println!("samples: {}", b.dir.join("memory.csv").display());
    Ok(())
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let quick = !args.iter().any(|a| a == "--bench");
    if let Some(i) = args.iter().position(|a| a == "--memory-child") {
        let loops: usize = args.get(i + 1).and_then(|n| n.parse().ok()).unwrap_or(1);
        let b = Bench {
            dir: Path::new(env!("CARGO_MANIFEST_DIR")).join("target/map-bench"),
            quick,
            detector: ContourDetector::shipped().expect("the shipped model"),
        };
        if let Err(e) = memory_child(&b, loops) {
            eprintln!("memory child: {e}");
            std::process::exit(1);
        }
        return;
    }
    let mut parts: Vec<String> = args
        .iter()
        .filter(|a| !a.starts_with('-'))
        .cloned()
        .collect();
    if let Ok(env) = std::env::var("MAP_BENCH") {
        parts.extend(env.split(',').map(|s| s.trim().to_string()));
    }
    parts.retain(|p| !p.is_empty());
    for p in &parts {
        if !["speed", "accuracy", "memory"].contains(&p.as_str()) {
            eprintln!("unknown part `{p}`: speed, accuracy or memory");
            std::process::exit(2);
        }
    }
    let want = |p: &str| parts.is_empty() || parts.iter().any(|x| x == p);
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/map-bench");
    std::fs::create_dir_all(&dir).expect("bench output folder");
    let detector = ContourDetector::shipped().expect("the shipped model");
    let b = Bench {
        dir,
        quick,
        detector,
    };
    println!(
        "map bench{}: mapping runs on one thread (the calling one; tract single-threaded, no rayon in the map path, checked by CPU time); simulation uses all cores",
        if quick {
            " (smoke run: no --bench)"
        } else {
            ""
        }
    );
    println!("{}", machine_notes());
    let started = Instant::now();
    let mut walls = Vec::new();
    let setup = if want("speed") || want("memory") {
        let t = Instant::now();
        let s = speed_setup(&b, true).expect("the speed drive");
        walls.push(("speed/memory setup", t.elapsed().as_secs_f64()));
        Some(s)
    } else {
        None
    };
    if want("speed") {
        let t = Instant::now();
        if let Err(e) = speed(&b, setup.as_ref().expect("set up")) {
            println!("speed: failed: {e}");
        }
        walls.push(("speed", t.elapsed().as_secs_f64()));
    }
    if want("memory") {
        let t = Instant::now();
        if let Err(e) = memory(&b, setup.as_ref().expect("set up")) {
            println!("memory: failed: {e}");
        }
        walls.push(("memory", t.elapsed().as_secs_f64()));
    }
    drop(setup);
    if want("accuracy") {
        let t = Instant::now();
        if let Err(e) = accuracy(&b) {
            println!("accuracy: failed: {e}");
        }
        walls.push(("accuracy", t.elapsed().as_secs_f64()));
    }
    println!();
    println!(
        "wall time: {} ; total {:.1} s",
        walls
            .iter()
            .map(|(n, s)| format!("{n} {s:.1} s"))
            .collect::<Vec<_>>()
            .join(", "),
        started.elapsed().as_secs_f64()
    );
    println!("outputs: {}", b.dir.display());
}
