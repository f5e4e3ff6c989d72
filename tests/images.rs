//! Images everywhere: a log whose camera frames are JPEG maps like the PNG one; undecodable
//! frames are counted by their reason, not as unpaired; the binary stands alone (its model
//! built in) when copied away from the source tree.

use std::path::{Path, PathBuf};
use std::process::Command;

use image::DynamicImage;
use lidarcam::contour::detect::ContourDetector;
use lidarcam::image_decode::decode_compressed_msg;
use lidarcam::log::mcap_log::LogWriter;
use lidarcam::log::msgs::{CompressedImageMsg, LaserScanMsg, OdometryMsg, RosMessage, TfMessage};
use lidarcam::log::reader::{LogReader, decode};

use crate::common::lidarcam;
use crate::end_to_end::tempdir;
use crate::map::drive;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn jpeg_of(img: &DynamicImage, quality: u8) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .encode_image(img)
        .unwrap();
    out
}

/// Copies the drive's log to `out` up to `until_s` of log time (all of it if `None`), each
/// camera frame (its index, the message) replaced by `frame`; the truth is kept.
fn rewrite_frames(
    log: &Path,
    out: &Path,
    until_s: Option<f64>,
    mut frame: impl FnMut(usize, CompressedImageMsg) -> CompressedImageMsg,
) {
    let mut w = LogWriter::create(out).unwrap();
    let mut r = LogReader::open(log).unwrap();
    let mut frames = 0;
    let mut first_ns = None;
    while let Some(m) = r.next_message() {
        let t = m.log_time_ns;
        let t0 = *first_ns.get_or_insert(t);
        if until_s.is_some_and(|u| (t - t0) as f64 * 1e-9 > u) {
            break;
        }
        match m.type_name.as_str() {
            CompressedImageMsg::ROS2_TYPE => {
                let msg = frame(frames, decode::<CompressedImageMsg>(&m).unwrap());
                frames += 1;
                w.write(&m.topic, t, &msg)
            }
            LaserScanMsg::ROS2_TYPE => w.write_cdr::<LaserScanMsg>(&m.topic, t, &m.data),
            OdometryMsg::ROS2_TYPE => w.write_cdr::<OdometryMsg>(&m.topic, t, &m.data),
            TfMessage::ROS2_TYPE => w.write_cdr::<TfMessage>(&m.topic, t, &m.data),
            _ if m.encoding == "json" => {
                w.write_json(&m.topic, t, &serde_json::from_slice(&m.data).unwrap())
            }
            _ => Ok(()),
        }
        .unwrap();
    }
    w.finish().unwrap();
}

fn map_json(args: &[&str]) -> serde_json::Value {
    let (ok, out, err) = lidarcam(args);
    assert!(ok, "{err}");
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"))
}

#[test]
fn a_jpeg_log_maps_and_its_corrupt_frame_is_counted_by_reason() {
    let _exclusive = crate::common::cpu_exclusive();
    let (log, rig) = drive();
    let dir = tempdir("images-jpeg-log");
    let jpeg_log = dir.join("drive-jpeg.mcap");
    const CORRUPT: usize = 30;
    let mut stamp_of_corrupt = 0.0;
    rewrite_frames(log, &jpeg_log, None, |i, mut m| {
        let img = decode_compressed_msg(&m).unwrap();
        let jpeg = jpeg_of(&DynamicImage::ImageRgb8(img), 90);
        m.format = "rgb8; jpeg compressed bgr8".into();
        m.data = if i == CORRUPT {
            stamp_of_corrupt = m.header.stamp.to_secs_f64();
            // The JPEG cut inside its headers: what a dropped packet can leave.
            jpeg[..60].to_vec()
        } else {
            jpeg
        };
        m
    });
    let v = map_json(&[
        "map",
        "--rig",
        s(rig),
        "--log",
        s(&jpeg_log),
        "--out",
        s(&dir.join("map")),
        "--json",
    ]);
    // What the PNG log gives (tests/map.rs): at least 80 frames, the three objects, found once.
    let frames = v["frames"].as_u64().unwrap();
    assert!(frames >= 80, "{frames} frames");
    assert_eq!(v["objects_true"], 3, "{v}");
    assert_eq!(v["objects_found"], 3, "{v}");
    assert_eq!(v["objects_duplicated"], 0);
    assert_eq!(v["objects_invented"], 0);
    let pos = v["position_error_cm"].as_f64().unwrap();
    assert!(pos < 5.0, "position error {pos} cm");
    // The corrupt frame is undecodable, under its reason, and not unpaired.
    assert_eq!(v["images_undecodable"], 1, "{v}");
    let reasons = v["undecodable_reasons"].as_object().unwrap();
    assert_eq!(reasons.len(), 1, "{reasons:?}");
    let r = &reasons["corrupt_jpeg"];
    assert_eq!(r["count"], 1);
    let first = r["first_error"].as_str().unwrap();
    assert!(
        first.contains("/camera/image_raw/compressed")
            && first.contains(&format!("{stamp_of_corrupt:.3} s"))
            && first.contains("corrupt JPEG"),
        "{first}"
    );
    let p = &v["pairing"];
    let unpaired = p["frames_without_odometry"].as_u64().unwrap()
        + p["frames_without_scans"].as_u64().unwrap();
    assert_eq!(
        v["frames_skipped"].as_u64().unwrap(),
        unpaired + 1,
        "skipped = unpaired + the undecodable frame: {v}"
    );
    assert_eq!(p["images"].as_u64().unwrap(), frames + unpaired + 1);
}

#[test]
fn a_log_of_undecodable_frames_says_so_not_that_they_are_unpaired() {
    let _exclusive = crate::common::cpu_exclusive();
    let (log, rig) = drive();
    let dir = tempdir("images-undecodable");
    let bad = dir.join("bad-frames.mcap");
    // Six seconds: every frame broken, in three ways.
    rewrite_frames(log, &bad, Some(6.0), |i, mut m| {
        match i % 3 {
            0 => m.format = "16UC1; compressedDepth png".into(),
            1 => m.data = b"not an image at all".to_vec(),
            _ => m.data.truncate(20),
        }
        m
    });
    let (ok, out, err) = lidarcam(&[
        "map",
        "--rig",
        s(rig),
        "--log",
        s(&bad),
        "--out",
        s(&dir.join("map")),
    ]);
    assert!(!ok, "{out}");
    assert!(err.contains("no camera frame could be decoded"), "{err}");
    assert!(!err.contains("paired"), "blames the pairing: {err}");
    for reason in ["unsupported_format", "not_an_image", "corrupt_png"] {
        assert!(err.contains(reason), "{reason} missing: {err}");
    }
}

/// The `unshare` that hides a folder from a child process, where the system allows it.
fn can_hide_folders() -> bool {
    Command::new("unshare")
        .args(["--user", "--map-root-user", "--mount", "true"])
        .output()
        .is_ok_and(|o| o.status.success())
}

#[test]
fn a_copied_binary_runs_away_from_the_source_tree() {
    let _exclusive = crate::common::cpu_exclusive();
    let (log, rig) = drive();
    let dir = tempdir("images-standalone");
    let source_tree = Path::new(env!("CARGO_MANIFEST_DIR"));
    assert!(!dir.starts_with(source_tree));
    let bin = dir.join("lidarcam");
    std::fs::copy(env!("CARGO_BIN_EXE_lidarcam"), &bin).unwrap();
    // No path of the build machine's model in the binary (it used to be looked up there).
    let bytes = std::fs::read(&bin).unwrap();
    let model_path = source_tree.join("models/contour.onnx");
    let needle = model_path.to_str().unwrap().as_bytes();
    assert!(
        !bytes.windows(needle.len()).any(|w| w == needle),
        "the binary still names {}",
        model_path.display()
    );
    // A camera frame of the drive, as a JPEG file.
    let mut r = LogReader::open(log).unwrap();
    let frame = std::iter::from_fn(|| r.next_message())
        .filter(|m| m.type_name == CompressedImageMsg::ROS2_TYPE)
        .nth(40)
        .unwrap();
    let img = decode_compressed_msg(&decode::<CompressedImageMsg>(&frame).unwrap()).unwrap();
    let photo = dir.join("frame.jpg");
    std::fs::write(&photo, jpeg_of(&DynamicImage::ImageRgb8(img), 92)).unwrap();
    // What the library finds on the same file: the binary must find the same.
    let expected = ContourDetector::shipped()
        .unwrap()
        .detect(
            &lidarcam::image_decode::read_image_file(&photo)
                .unwrap()
                .into_rgb8(),
        )
        .unwrap()
        .objects
        .len();
    assert!(expected > 0);
    let (rig_copy, log_copy) = (dir.join("rig.toml"), dir.join("drive.mcap"));
    std::fs::copy(rig, &rig_copy).unwrap();
    std::fs::copy(log, &log_copy).unwrap();
    let commands: [Vec<String>; 2] = [
        ["contour", "detect", "--image", "frame.jpg", "--json"]
            .map(String::from)
            .to_vec(),
        [
            "map",
            "--rig",
            "rig.toml",
            "--log",
            "drive.mcap",
            "--out",
            "map",
            "--max-frames",
            "8",
            "--json",
        ]
        .map(String::from)
        .to_vec(),
    ];
    let hide = can_hide_folders();
    if !hide {
        eprintln!(
            "unshare cannot hide the source tree here: only the copy and the cwd are checked"
        );
    }
    for args in commands {
        let mut cmd = if hide {
            // A fresh mount namespace with an empty tmpfs over the source tree.
            let mut c = Command::new("unshare");
            c.args(["--user", "--map-root-user", "--mount", "sh", "-c"])
                .arg(r#"mount -t tmpfs none "$1" && shift && exec "$@""#)
                .arg("sh")
                .arg(source_tree)
                .arg(&bin);
            c
        } else {
            Command::new(&bin)
        };
        let out = cmd
            .args(&args)
            .current_dir(&dir)
            .env_remove("CARGO_MANIFEST_DIR")
            .output()
            .unwrap();
        let (stdout, stderr) = (
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
        );
        assert!(out.status.success(), "{args:?}: {stderr}");
        let v: serde_json::Value =
            serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{e}: {stdout}"));
        if args[0] == "contour" {
            assert_eq!(v["objects"].as_array().unwrap().len(), expected, "{v}");
        } else {
            // (`--max-frames` stops the pairing there; frames pending then are counted too.)
            assert!(v["frames"].as_u64().unwrap() >= 8, "{v}");
            assert!(PathBuf::from(&dir).join("map/map.ply").is_file());
        }
    }
}

#[test]
fn intrinsics_calibrate_from_jpeg_photos() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("images-intrinsics");
    let (ok, _, err) = lidarcam(&[
        "sim",
        "intrinsics",
        "--views",
        "10",
        "--seed",
        "5",
        "--out",
        s(&dir),
    ]);
    assert!(ok, "{err}");
    // The rendered views as a camera would save them: JPEG, quality 92.
    let images: Vec<String> = (0..10)
        .map(|k| {
            let png = dir.join(format!("images/{k:02}.png"));
            let jpg = png.with_extension("jpg");
            let img = image::open(&png).unwrap();
            std::fs::write(&jpg, jpeg_of(&img, 92)).unwrap();
            jpg.display().to_string()
        })
        .collect();
    let mut args = vec![
        "calibrate",
        "intrinsics",
        "--board",
        "9x6",
        "--square",
        "0.05",
        "--json",
        "--images",
    ];
    args.extend(images.iter().map(String::as_str));
    let (ok, out, err) = lidarcam(&args);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["images_used"], 10, "{v}");
    let truth = lidarcam::sim::checkerboard::checkerboard_camera().intrinsics;
    for (key, t) in [("fx", truth.fx), ("fy", truth.fy)] {
        let e = v[key].as_f64().unwrap();
        assert!((e - t).abs() / t < 0.005, "{key} {e:.2} vs {t:.2}");
    }
}

#[test]
fn a_vboard_session_with_jpeg_photos_loads() {
    let _exclusive = crate::common::cpu_exclusive();
    let sim = crate::common::session(3, 11);
    let dir = tempdir("images-session");
    lidarcam::session::Session::write(&dir, &sim.camera, &sim.lidars, &sim.poses, None).unwrap();
    // Each photo as JPEG, under a .jpg name in the manifest.
    let manifest_path = dir.join(lidarcam::session::MANIFEST);
    let mut manifest = std::fs::read_to_string(&manifest_path).unwrap();
    for pose in &sim.poses {
        let png = format!("pose_{:03}/{}.png", pose.index, sim.camera);
        let jpg = png.replace(".png", ".jpg");
        let img = DynamicImage::ImageRgb8(pose.image.clone());
        std::fs::write(dir.join(&jpg), jpeg_of(&img, 92)).unwrap();
        std::fs::remove_file(dir.join(&png)).unwrap();
        assert!(manifest.contains(&png), "{manifest}");
        manifest = manifest.replace(&png, &jpg);
    }
    std::fs::write(&manifest_path, manifest).unwrap();
    let session = lidarcam::session::Session::open(&dir).unwrap();
    for (i, pose) in sim.poses.iter().enumerate() {
        let loaded = session.load_pose(i).unwrap();
        assert_eq!(loaded.image.dimensions(), pose.image.dimensions());
        let mean = loaded
            .image
            .as_raw()
            .iter()
            .zip(pose.image.as_raw())
            .map(|(a, b)| a.abs_diff(*b) as f64)
            .sum::<f64>()
            / pose.image.as_raw().len() as f64;
        assert!(mean < 3.0, "pose {i}: mean difference {mean}");
    }
}
