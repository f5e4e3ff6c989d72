//! The hostile-input sweep (issue 14, item 9): every command that reads a file, run with each
//! hostile input in that file's place, all else valid. Generic inputs for every slot (a
//! missing path, an empty file, junk bytes, a folder, `/dev/zero`, a FIFO nobody writes to)
//! and, where the slot takes a file, that file cut in half and with a run of bytes flipped.
//!
//! Each run must end within 30 s on its own, peak under 1 GiB of memory, and never panic or
//! die by a signal. A generic input must fail and name the input's path (which file); a cut
//! or flipped file may still succeed (a damaged log keeps what it can), and if it fails its
//! path is named too. The FIFO runs wait on purpose (the 10 s a FIFO gets for a writer), so
//! they run side by side.

use std::path::{Path, PathBuf};

use crate::common::{Measured, MeasuredOutcome, lidarcam};
use crate::end_to_end::tempdir;

/// The target: every command ends within 30 s on inputs under 100 MB.
const DEADLINE_S: f64 = 30.0;
const GIB_KB: i64 = 1 << 20;

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

fn manifest(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// Valid inputs for every slot, written once.
struct Valid {
    dir: PathBuf,
    rig: PathBuf,
    log: PathBuf,
    session: PathBuf,
    shot_rig: PathBuf,
    cloud: PathBuf,
    image: PathBuf,
    /// The shot as a log: its cloud as a `PointCloud2` and its image as a frame, at 0 s.
    shot_log: PathBuf,
    views: Vec<PathBuf>,
    capture: PathBuf,
    model: PathBuf,
}

fn valid() -> Valid {
    let dir = tempdir("hostile-sweep");
    let rig = manifest("calib/kobuki-two-rplidar.toml");
    let run = |args: &[&str]| {
        let (ok, _, err) = lidarcam(args);
        assert!(ok, "{args:?}: {err}");
    };
    let session = dir.join("session");
    run(&[
        "sim",
        "vboard",
        "--rig",
        &s(&rig),
        "--poses",
        "4",
        "--out",
        &s(&session),
    ]);
    let shot = dir.join("shot");
    run(&["sim", "checkerboard", "--out", &s(&shot)]);
    let shot_log = dir.join("shot.mcap");
    {
        use lidarcam::log::convert::{cloud_msg, png_frame_msg};
        use lidarcam::sim::checkerboard::{CheckerboardSimConfig, simulate_checkerboard};
        // The shot `sim checkerboard` wrote (its defaults), on the topics its rig names.
        let shot = simulate_checkerboard(&CheckerboardSimConfig::new(
            lidarcam::lidar3d::Lidar3dModel::Avia,
            1,
        ));
        let t = 1_700_000_000.0;
        let mut w = lidarcam::log::mcap_log::LogWriter::create(&shot_log).unwrap();
        let cloud_topic = shot.rig.lidar3d.as_ref().unwrap().topic();
        w.write(
            &cloud_topic,
            1_700_000_000_000_000_000,
            &cloud_msg(&shot.cloud, t, "lidar"),
        )
        .unwrap();
        let frame = png_frame_msg(&shot.image, t, "camera").unwrap();
        w.write(
            &shot.rig.cameras[0].topics().compressed,
            1_700_000_000_000_000_000,
            &frame,
        )
        .unwrap();
        w.finish().unwrap();
    }
    // The valid log calibrates, so the slot's failures are the hostile input's.
    run(&[
        "calibrate",
        "checkerboard",
        "--rig",
        &s(&shot.join("rig.toml")),
        "--log",
        &s(&shot_log),
        "--at",
        "0",
        "--out",
        &s(&dir.join("shot-log-rig.toml")),
    ]);
    let views_dir = dir.join("views");
    run(&["sim", "intrinsics", "--views", "3", "--out", &s(&views_dir)]);
    let mut views: Vec<PathBuf> = std::fs::read_dir(views_dir.join("images"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    views.sort();
    Valid {
        rig,
        log: manifest("tests/fixtures/bags/drive.mcap"),
        session,
        shot_rig: shot.join("rig.toml"),
        cloud: shot.join("cloud.pcd"),
        image: shot.join("image.png"),
        shot_log,
        views,
        capture: manifest("fuzz/seeds/rplidar_stream/a1-express-capture"),
        model: manifest("models/contour.onnx"),
        dir,
    }
}

/// One slot of one command: the command line with `{}` where the hostile input goes, and the
/// valid file of that slot (`None` for a folder slot).
struct Slot {
    name: &'static str,
    args: Vec<String>,
    valid: Option<PathBuf>,
}

fn slots(v: &Valid, out: &Path) -> Vec<Slot> {
    let o = |name: &str| s(&out.join(name));
    let slot = |name: &'static str, args: &[&str], valid: Option<&PathBuf>| Slot {
        name,
        args: args.iter().map(|a| a.to_string()).collect(),
        valid: valid.cloned(),
    };
    let (rig, log, session) = (s(&v.rig), s(&v.log), s(&v.session));
    let (shot_rig, cloud, image) = (s(&v.shot_rig), s(&v.cloud), s(&v.image));
    let (view1, view2) = (s(&v.views[1]), s(&v.views[2]));
    vec![
        // Logs.
        slot("log info", &["log", "info", "{}", "--json"], Some(&v.log)),
        slot(
            "log export-scans",
            &[
                "log",
                "export-scans",
                "{}",
                "--topic",
                "/lidar_low/scan",
                "--csv",
                &o("scans.csv"),
            ],
            Some(&v.log),
        ),
        slot(
            "log repair",
            &["log", "repair", "{}", &o("repaired.mcap"), "--json"],
            Some(&v.log),
        ),
        slot(
            "map --log",
            &[
                "map",
                "--rig",
                &rig,
                "--log",
                "{}",
                "--out",
                &o("map"),
                "--json",
            ],
            Some(&v.log),
        ),
        slot(
            "calibrate vboard --log",
            &[
                "calibrate",
                "vboard",
                "--rig",
                &rig,
                "--log",
                "{}",
                "--out",
                &o("vboard-log.toml"),
                "--json",
            ],
            Some(&v.log),
        ),
        slot(
            "rig draft --log",
            &[
                "rig",
                "draft",
                "--log",
                "{}",
                "--out",
                &o("draft.toml"),
                "--force",
            ],
            Some(&v.log),
        ),
        // Rigs.
        slot(
            "map --rig",
            &["map", "--rig", "{}", "--log", &log, "--out", &o("map-rig")],
            Some(&v.rig),
        ),
        slot(
            "calibrate vboard --rig",
            &[
                "calibrate",
                "vboard",
                "--rig",
                "{}",
                "--data",
                &session,
                "--out",
                &o("vboard.toml"),
            ],
            Some(&v.rig),
        ),
        slot(
            "sim drive --rig",
            &[
                "sim",
                "drive",
                "--rig",
                "{}",
                "--seconds",
                "1",
                "--fps",
                "1",
                "--out",
                &o("drive.mcap"),
            ],
            Some(&v.rig),
        ),
        slot(
            "sim vboard --rig",
            &[
                "sim",
                "vboard",
                "--rig",
                "{}",
                "--poses",
                "3",
                "--out",
                &o("sim-session"),
            ],
            Some(&v.rig),
        ),
        slot(
            "calibrate checkerboard --rig",
            &[
                "calibrate",
                "checkerboard",
                "--rig",
                "{}",
                "--cloud",
                &cloud,
                "--image",
                &image,
                "--json",
            ],
            Some(&v.shot_rig),
        ),
        // Sessions (a folder).
        slot(
            "calibrate vboard --data",
            &[
                "calibrate",
                "vboard",
                "--rig",
                &rig,
                "--data",
                "{}",
                "--out",
                &o("vboard-data.toml"),
            ],
            None,
        ),
        // Images.
        slot(
            "contour detect --image",
            &[
                "contour",
                "detect",
                "--image",
                "{}",
                "--out",
                &o("edges.png"),
            ],
            Some(&v.image),
        ),
        slot(
            "contour label --image",
            &[
                "contour",
                "label",
                "--image",
                "{}",
                "--out",
                &o("label.png"),
            ],
            Some(&v.image),
        ),
        slot(
            "calibrate intrinsics --images",
            &[
                "calibrate",
                "intrinsics",
                "--images",
                "{}",
                &view1,
                &view2,
                "--json",
            ],
            Some(&v.views[0]),
        ),
        slot(
            "calibrate checkerboard --image",
            &[
                "calibrate",
                "checkerboard",
                "--rig",
                &shot_rig,
                "--cloud",
                &cloud,
                "--image",
                "{}",
                "--json",
            ],
            Some(&v.image),
        ),
        slot(
            "calibrate checkerboard --log",
            &[
                "calibrate",
                "checkerboard",
                "--rig",
                &shot_rig,
                "--log",
                "{}",
                "--at",
                "0",
                "--out",
                &o("checkerboard-log.toml"),
                "--json",
            ],
            Some(&v.shot_log),
        ),
        // Clouds, captures, models.
        slot(
            "calibrate checkerboard --cloud",
            &[
                "calibrate",
                "checkerboard",
                "--rig",
                &shot_rig,
                "--cloud",
                "{}",
                "--image",
                &image,
                "--json",
            ],
            Some(&v.cloud),
        ),
        slot(
            "lidar decode --input",
            &["lidar", "decode", "--input", "{}", "--json"],
            Some(&v.capture),
        ),
        slot(
            "contour detect --model",
            &[
                "contour",
                "detect",
                "--image",
                &image,
                "--model",
                "{}",
                "--out",
                &o("edges-model.png"),
            ],
            Some(&v.model),
        ),
    ]
}

/// A hostile input: its name, its path, and whether the command must fail on it.
struct Hostile {
    name: String,
    path: PathBuf,
    must_fail: bool,
}

fn hostile_inputs(dir: &Path, slot: &Slot, k: usize) -> Vec<Hostile> {
    let d = dir.join(format!("inputs-{k}"));
    std::fs::create_dir_all(&d).unwrap();
    let ext = slot
        .valid
        .as_ref()
        .and_then(|p| p.extension())
        .map(|e| format!(".{}", e.to_string_lossy()))
        .unwrap_or_default();
    let file = |name: &str, bytes: &[u8]| {
        let p = d.join(format!("{name}{ext}"));
        std::fs::write(&p, bytes).unwrap();
        p
    };
    // Pseudo-random junk (xorshift), the same every run.
    let mut x = 0x9e37_79b9_7f4a_7c15u64;
    let junk: Vec<u8> = (0..4096)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect();
    let folder = d.join(format!("folder{ext}"));
    std::fs::create_dir_all(&folder).unwrap();
    let generic = |name: &str, path: PathBuf| Hostile {
        name: name.into(),
        path,
        must_fail: true,
    };
    let mut out = vec![
        generic("missing", d.join(format!("missing{ext}"))),
        generic("empty", file("empty", b"")),
        generic("junk", file("junk", &junk)),
        generic("folder", folder),
        generic("/dev/zero", PathBuf::from("/dev/zero")),
    ];
    if let Some(valid) = &slot.valid {
        let bytes = std::fs::read(valid).unwrap();
        out.push(Hostile {
            name: "cut in half".into(),
            path: file("half", &bytes[..bytes.len() / 2]),
            must_fail: false,
        });
        let mut flipped = bytes.clone();
        let mid = flipped.len() / 2;
        for b in &mut flipped[mid..(mid + 64).min(bytes.len())] {
            *b ^= 0xff;
        }
        out.push(Hostile {
            name: "64 bytes flipped".into(),
            path: file("flipped", &flipped),
            must_fail: false,
        });
    }
    out
}

fn args_with(slot: &Slot, input: &Path) -> Vec<String> {
    slot.args
        .iter()
        .map(|a| if a == "{}" { s(input) } else { a.clone() })
        .collect()
}

fn check(
    what: &str,
    input: &Path,
    must_fail: bool,
    o: &MeasuredOutcome,
    failures: &mut Vec<String>,
) {
    let mut bad = Vec::new();
    if o.timed_out || o.seconds > DEADLINE_S {
        bad.push(format!("took {:.1} s", o.seconds));
    }
    if o.signalled && !o.timed_out {
        bad.push("died by a signal".into());
    }
    if o.stderr.contains("panicked") {
        bad.push("panicked".into());
    }
    if o.peak_kb >= GIB_KB {
        bad.push(format!("peak memory {} MiB", o.peak_kb >> 10));
    }
    if must_fail && o.ok {
        bad.push("exit 0".into());
    }
    if !o.ok && !o.timed_out && !o.stderr.contains(&s(input)) {
        bad.push("the error does not name the input".into());
    }
    if !bad.is_empty() {
        let last = o
            .stderr
            .lines()
            .rev()
            .take(3)
            .collect::<Vec<_>>()
            .join(" | ");
        failures.push(format!("{what}: {} [{last}]", bad.join(", ")));
    }
}

#[test]
fn every_command_meets_every_hostile_input_with_a_named_cause_in_bounded_time_and_memory() {
    let _exclusive = crate::common::cpu_exclusive();
    let v = valid();
    let mut failures = Vec::new();
    let mut runs = 0;
    let mut fifos = Vec::new();
    let count = slots(&v, &v.dir).len();
    for k in 0..count {
        // A fresh output folder per slot: no run sees another's outputs.
        let out = v.dir.join(format!("out-{k}"));
        let _ = std::fs::remove_dir_all(&out);
        std::fs::create_dir_all(&out).unwrap();
        let slot = slots(&v, &out).swap_remove(k);
        for h in hostile_inputs(&v.dir, &slot, k) {
            let args = args_with(&slot, &h.path);
            let a: Vec<&str> = args.iter().map(String::as_str).collect();
            let o =
                Measured::spawn(&a).finish(std::time::Duration::from_secs_f64(DEADLINE_S + 10.0));
            runs += 1;
            check(
                &format!("{} <- {}", slot.name, h.name),
                &h.path,
                h.must_fail,
                &o,
                &mut failures,
            );
        }
        // A FIFO no program writes to: started now, collected together below.
        let fifo = v.dir.join(format!("fifo-{k}"));
        let _ = std::fs::remove_file(&fifo);
        let c = std::ffi::CString::new(s(&fifo)).unwrap();
        // SAFETY: a NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let args = args_with(&slot, &fifo);
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let m = Measured::spawn(&a);
        // Reaped on its own thread, so that its time is its own, not the sweep's.
        let reaper = std::thread::spawn(move || {
            m.finish(std::time::Duration::from_secs_f64(DEADLINE_S + 10.0))
        });
        fifos.push((slot.name, fifo.clone(), reaper));
    }
    for (name, fifo, reaper) in fifos {
        let o = reaper.join().unwrap();
        runs += 1;
        check(
            &format!("{name} <- a FIFO without a writer"),
            &fifo,
            true,
            &o,
            &mut failures,
        );
    }
    eprintln!("{runs} hostile runs, {} failed", failures.len());
    assert!(
        failures.is_empty(),
        "{} of {runs} runs:\n{}",
        failures.len(),
        failures.join("\n")
    );
}
