//! Topics as real drivers name them: a rig that names its sensors' topics maps a log written
//! with them; `rig draft` turns a log back into the rig that wrote it.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use lidarcam::geometry::{Pose3, PoseRecord};
use lidarcam::log::convert::{pose_from_msg, transform_of};
use lidarcam::log::mcap_log::LogWriter;
use lidarcam::log::msgs::{
    CameraInfoMsg, CompressedImageMsg, LaserScanMsg, OdometryMsg, PoseMsg, RosMessage, TfMessage,
};
use lidarcam::log::reader::{LogReader, decode};
use lidarcam::rig::{Rig, default_rig};
use lidarcam::sim::drive::exactly_calibrated_rig;

use crate::common::lidarcam;
use crate::end_to_end::tempdir;
use crate::map::{drive, map_json};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Old topic, new topic, new frame id (`None`: keep it).
const RENAMED: [(&str, &str, Option<&str>); 4] = [
    ("/lidar_low/scan", "/scan_front", Some("laser_front")),
    ("/lidar_high/scan", "/scan", Some("laser")),
    (
        "/camera/image_raw/compressed",
        "/usb_cam/image_raw/compressed",
        Some("usb_cam"),
    ),
    ("/odom", "/kobuki/odom", None),
];

/// The frame each sensor frame of the simulated log gets in the renamed one.
fn new_frame(old: &str) -> String {
    match old {
        "lidar_low" => "laser_front".into(),
        "lidar_high" => "laser".into(),
        "camera_optical_frame" => "usb_cam".into(),
        other => other.into(),
    }
}

/// How high the renamed log's `base_link` is above `base_footprint` (on the floor).
const BASE_LINK_Z: f64 = 0.05;

/// The map test's drive with its topics and frames renamed as real drivers name them, `/tf`
/// dropped (so odometry must come from the renamed topic), `/tf_static` as a chain
/// base_footprint -> base_link -> sensor, and a CameraInfo beside the images: the log, and
/// the calibrated rig with the new topics.
fn renamed_drive() -> &'static (PathBuf, PathBuf) {
    static RENAMED_DRIVE: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    RENAMED_DRIVE.get_or_init(|| {
        let (log, _) = drive();
        let dir = tempdir("rig-renamed");
        let out = dir.join("renamed.mcap");
        let k = default_rig().cameras[0].intrinsics.unwrap();
        let mut w = LogWriter::create(&out).unwrap();
        let mut r = LogReader::open(log).unwrap();
        while let Some(m) = r.next_message() {
            let t = m.log_time_ns;
            let renamed = RENAMED.iter().find(|(old, _, _)| *old == m.topic);
            let topic = renamed.map_or(m.topic.as_str(), |(_, new, _)| *new);
            let frame = renamed.and_then(|(_, _, f)| *f);
            match (m.topic.as_str(), m.type_name.as_str()) {
                ("/tf", _) => {}
                ("/tf_static", _) => {
                    let mut tf = decode::<TfMessage>(&m).unwrap();
                    let footprint = tf.transforms[0].clone();
                    for tr in &mut tf.transforms {
                        tr.child_frame_id = new_frame(&tr.child_frame_id);
                        tr.transform.translation[2] -= BASE_LINK_Z;
                    }
                    let mut link = footprint;
                    link.header.frame_id = "base_footprint".into();
                    link.child_frame_id = "base_link".into();
                    link.transform = transform_of(&Pose3::translation(0.0, 0.0, BASE_LINK_Z));
                    tf.transforms.push(link);
                    w.write(topic, t, &tf).unwrap();
                }
                (_, LaserScanMsg::ROS2_TYPE) => {
                    let mut msg = decode::<LaserScanMsg>(&m).unwrap();
                    msg.header.frame_id = frame.unwrap().into();
                    w.write(topic, t, &msg).unwrap();
                }
                (_, CompressedImageMsg::ROS2_TYPE) => {
                    let mut msg = decode::<CompressedImageMsg>(&m).unwrap();
                    msg.header.frame_id = frame.unwrap().into();
                    let info = CameraInfoMsg {
                        header: msg.header.clone(),
                        width: 640,
                        height: 480,
                        distortion_model: "plumb_bob".into(),
                        d: k.distortion.to_vec(),
                        k: [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
                        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                        p: [
                            k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
                        ],
                        ..Default::default()
                    };
                    w.write(topic, t, &msg).unwrap();
                    w.write("/usb_cam/camera_info", t, &info).unwrap();
                }
                (_, OdometryMsg::ROS2_TYPE) => {
                    w.write(topic, t, &decode::<OdometryMsg>(&m).unwrap())
                        .unwrap();
                }
                ("/sim/truth", _) => {
                    let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
                    w.write_json(topic, t, &v).unwrap();
                }
                (other, ty) => panic!("the drive has an unexpected topic {other} ({ty})"),
            }
        }
        w.finish().unwrap();
        let mut rig = exactly_calibrated_rig(&default_rig());
        rig.lidars[0].topic = Some("/scan_front".into());
        rig.lidars[1].topic = Some("/scan".into());
        // The raw topic's name, though the log has the compressed one: either names both.
        rig.cameras[0].topic = Some("/usb_cam/image_raw".into());
        rig.base.as_mut().unwrap().odom_topic = Some("/kobuki/odom".into());
        let rig_path = dir.join("renamed-rig.toml");
        rig.save(&rig_path, "calibrated, with the drivers' topics (test)")
            .unwrap();
        (out, rig_path)
    })
}

#[test]
fn a_rig_naming_the_drivers_topics_maps_a_log_recorded_with_them() {
    let _exclusive = crate::common::cpu_exclusive();
    let (log, rig) = drive();
    let (renamed_log, renamed_rig) = renamed_drive();
    let dir = tempdir("rig-topics-map");
    let original = map_json(&[
        "map",
        "--rig",
        s(rig),
        "--log",
        s(log),
        "--out",
        s(&dir.join("a")),
        "--json",
    ]);
    let renamed = map_json(&[
        "map",
        "--rig",
        s(renamed_rig),
        "--log",
        s(renamed_log),
        "--out",
        s(&dir.join("b")),
        "--json",
    ]);
    assert_eq!(renamed["frames"], original["frames"]);
    assert!(renamed["missing_topics"].as_array().unwrap().is_empty());
    assert_eq!(renamed["objects_found"], original["objects_found"]);
    let (a, b) = (
        original["objects"].as_array().unwrap(),
        renamed["objects"].as_array().unwrap(),
    );
    assert!(!a.is_empty());
    assert_eq!(a.len(), b.len());
    for (a, b) in a.iter().zip(b) {
        for k in 0..2 {
            let (pa, pb) = (
                a["position_m"][k].as_f64().unwrap(),
                b["position_m"][k].as_f64().unwrap(),
            );
            assert!((pa - pb).abs() < 1e-6, "{a} vs {b}");
        }
    }

    // The default topics are not in the renamed log, and the map says so.
    let (ok, _, err) = lidarcam(&[
        "map",
        "--rig",
        s(rig),
        "--log",
        s(renamed_log),
        "--out",
        s(&dir.join("c")),
    ]);
    assert!(!ok);
    assert!(
        err.contains("/lidar_low/scan") && err.contains("/scan_front (sensor_msgs/msg/LaserScan"),
        "{err}"
    );
    // --odom-topic overrides the rig's odom_topic (here with one the log lacks; no /tf
    // stands in).
    let (ok, _, err) = lidarcam(&[
        "map",
        "--rig",
        s(renamed_rig),
        "--log",
        s(renamed_log),
        "--out",
        s(&dir.join("d")),
        "--odom-topic",
        "/odom",
    ]);
    assert!(!ok);
    assert!(err.contains("it lacks /odom (or /tf)"), "{err}");
}

/// The comment lines right above `key = ` in the table of the sensor named `name`.
fn comments_above(text: &str, name: &str, key: &str) -> Vec<String> {
    let lines: Vec<&str> = text.lines().collect();
    let start = lines
        .iter()
        .position(|l| *l == format!("name = \"{name}\""))
        .unwrap_or_else(|| panic!("no sensor {name} in\n{text}"));
    let at = start
        + lines[start..]
            .iter()
            .position(|l| l.starts_with(&format!("{key} = ")) || l.starts_with("[["))
            .unwrap();
    let mut out = Vec::new();
    let mut i = at;
    while i > 0 && lines[i - 1].starts_with('#') {
        i -= 1;
        out.push(lines[i].to_string());
    }
    out
}

fn draft(log: &Path, out: &Path) -> (Rig, String, serde_json::Value) {
    let (ok, stdout, err) = lidarcam(&[
        "rig",
        "draft",
        "--log",
        s(log),
        "--out",
        s(out),
        "--force",
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    (
        Rig::load(out).unwrap(),
        std::fs::read_to_string(out).unwrap(),
        v,
    )
}

fn assert_pose_eq(a: &PoseRecord, b: &PoseRecord, what: &str) {
    let (pa, pb) = (a.to_pose().unwrap(), b.to_pose().unwrap());
    let dt = (pa.translation.vector - pb.translation.vector).norm();
    let dr = pa.rotation.angle_to(&pb.rotation);
    assert!(dt < 1e-9 && dr < 1e-9, "{what}: {a:?} vs {b:?}");
}

#[test]
fn rig_draft_of_a_simulated_drive_gives_the_rig_that_wrote_it() {
    let _exclusive = crate::common::cpu_exclusive();
    let (log, _) = drive();
    let wrote = default_rig();
    let out = tempdir("rig-draft").join("drafted.toml");
    let (rig, text, v) = draft(log, &out);
    assert_eq!(rig.lidars.len(), wrote.lidars.len());
    for l in &wrote.lidars {
        let d = rig.lidar(&l.name, &out).unwrap();
        assert_eq!(d.topic(), l.topic());
        assert_eq!(d.model, l.model, "{}", l.name);
        assert!((d.height_m - l.height_m).abs() < 1e-12, "{}", l.name);
        assert_pose_eq(&d.base_from_lidar, &l.base_from_lidar, &l.name);
        // The model is guessed and says so; the mounting is read and says where from.
        let model_notes = comments_above(&text, &l.name, "model");
        assert!(
            model_notes.iter().any(|c| c.starts_with("# guessed:")),
            "{model_notes:?}"
        );
        let pose_notes = comments_above(&text, &l.name, "base_from_lidar");
        assert!(
            pose_notes.iter().all(|c| !c.contains("guessed"))
                && pose_notes.iter().any(|c| c.contains("/tf_static")),
            "{pose_notes:?}"
        );
    }
    assert_eq!(rig.cameras.len(), 1);
    let (c, w) = (&rig.cameras[0], &wrote.cameras[0]);
    assert_eq!(c.topics(), w.topics());
    assert_eq!((c.width, c.height), (w.width, w.height));
    assert_eq!(c.frame_id(), w.frame_id());
    assert_pose_eq(&c.base_from_camera, &w.base_from_camera, "camera");
    // The simulator writes no CameraInfo: no intrinsics, and the file says why.
    assert!(c.intrinsics.is_none());
    assert!(text.contains("no CameraInfo"), "{text}");
    assert_eq!(rig.odom_topic(), wrote.odom_topic());
    assert!(rig.lidar3d.is_none());
    // Every value the JSON calls guessed is marked in the file.
    let guessed = v["guessed"].as_array().unwrap();
    assert!(guessed.iter().any(|g| g == "base.wheel_base_m"), "{v}");
    for g in guessed {
        let g = g.as_str().unwrap();
        let (table, key) = g.rsplit_once('.').unwrap();
        let notes = match table.split_once('.') {
            Some((_, name)) => comments_above(&text, name, key),
            None => {
                let at = text
                    .lines()
                    .position(|l| l.starts_with(&format!("{key} = ")))
                    .unwrap();
                let lines: Vec<&str> = text.lines().collect();
                vec![lines[at - 1].to_string()]
            }
        };
        assert!(
            notes.iter().any(|c| c.starts_with("# guessed:")),
            "{g}: {notes:?}"
        );
    }
}

#[test]
fn rig_draft_reads_camera_info_and_tf_static_chains() {
    let _exclusive = crate::common::cpu_exclusive();
    let (log, rig_path) = renamed_drive();
    let wrote = Rig::load(rig_path).unwrap();
    let out = tempdir("rig-draft-info").join("drafted.toml");
    let (rig, text, _) = draft(log, &out);
    // The LiDARs are named after their frames, on the drivers' topics, mounted as the chain
    // base_footprint -> base_link -> laser puts them.
    for (frame, orig) in [
        ("laser_front", &wrote.lidars[0]),
        ("laser", &wrote.lidars[1]),
    ] {
        let d = rig.lidar(frame, &out).unwrap();
        assert_eq!(d.topic(), orig.topic());
        assert!((d.height_m - orig.height_m).abs() < 1e-9, "{frame}");
        assert_pose_eq(&d.base_from_lidar, &orig.base_from_lidar, frame);
        let notes = comments_above(&text, frame, "base_from_lidar").join(" ");
        assert!(
            notes.contains("base_footprint -> base_link -> ") && notes.contains(frame),
            "{notes}"
        );
    }
    let c = rig.camera("usb_cam", &out).unwrap();
    assert_eq!(c.topics(), wrote.cameras[0].topics());
    assert_eq!(c.topic.as_deref(), Some("/usb_cam/image_raw/compressed"));
    assert_eq!(c.frame_id.as_deref(), Some("usb_cam"));
    assert_pose_eq(
        &c.base_from_camera,
        &wrote.cameras[0].base_from_camera,
        "camera",
    );
    // Intrinsics from the CameraInfo, exactly; read, not guessed.
    assert_eq!(c.intrinsics, default_rig().cameras[0].intrinsics);
    let notes = comments_above(&text, "usb_cam", "intrinsics").join(" ");
    assert!(
        notes.contains("/usb_cam/camera_info") && !notes.contains("guessed"),
        "{notes}"
    );
    assert_eq!(rig.odom_topic(), "/kobuki/odom");
    // And the renamed log's pose chain, checked independently: base_footprint to base_link.
    let mut r = LogReader::open(log).unwrap();
    let tf = r.find(|m| m.topic == "/tf_static").unwrap();
    let tf = decode::<TfMessage>(&tf).unwrap();
    let link = tf
        .transforms
        .iter()
        .find(|t| t.child_frame_id == "base_link")
        .unwrap();
    let p = pose_from_msg(&PoseMsg {
        position: link.transform.translation,
        orientation: link.transform.rotation,
    });
    assert!((p.translation.vector.z - BASE_LINK_Z).abs() < 1e-12);
}

#[test]
fn rig_draft_says_what_a_log_lacks_and_keeps_an_existing_file() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("rig-draft-errors");
    // Odometry only.
    let odom_only = dir.join("odom-only.mcap");
    let mut w = LogWriter::create(&odom_only).unwrap();
    for k in 0..20u64 {
        let t = 1.0 + k as f64 * 0.02;
        w.write(
            "/odom",
            (t * 1e9) as u64,
            &lidarcam::log::convert::odometry_msg(
                t,
                &Pose3::identity(),
                0.0,
                0.0,
                [0.0; 6],
                [0.0; 6],
            ),
        )
        .unwrap();
    }
    w.finish().unwrap();
    let out = dir.join("rig.toml");
    let (ok, _, err) = lidarcam(&["rig", "draft", "--log", s(&odom_only), "--out", s(&out)]);
    assert!(!ok);
    assert!(
        err.contains("no sensor_msgs/LaserScan topic")
            && err.contains("no image topic")
            && err.contains("The log has: /odom (nav_msgs/msg/Odometry, 20)"),
        "{err}"
    );
    assert!(!out.exists());
    // Scans but no images: the scans are named.
    let scans_only = dir.join("scans-only.mcap");
    let mut w = LogWriter::create(&scans_only).unwrap();
    let mut r = LogReader::open(&drive().0).unwrap();
    let mut n = 0;
    while let Some(m) = r.next_message() {
        if m.type_name == LaserScanMsg::ROS2_TYPE && n < 10 {
            w.write(
                &m.topic,
                m.log_time_ns,
                &decode::<LaserScanMsg>(&m).unwrap(),
            )
            .unwrap();
            n += 1;
        }
    }
    w.finish().unwrap();
    let (ok, _, err) = lidarcam(&["rig", "draft", "--log", s(&scans_only), "--out", s(&out)]);
    assert!(!ok);
    assert!(
        err.contains("no image topic") && !err.contains("no sensor_msgs/LaserScan"),
        "{err}"
    );
    assert!(err.contains("(sensor_msgs/msg/LaserScan, "), "{err}");
    // Not a log at all.
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"not a log").unwrap();
    let (ok, _, err) = lidarcam(&["rig", "draft", "--log", s(&junk), "--out", s(&out)]);
    assert!(!ok && err.contains("not an MCAP file, ROS 1 bag"), "{err}");
    // An existing rig file is not replaced without --force.
    std::fs::write(&out, "# mine\n").unwrap();
    let (ok, _, err) = lidarcam(&["rig", "draft", "--log", s(&drive().0), "--out", s(&out)]);
    assert!(!ok && err.contains("--force"), "{err}");
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "# mine\n");
}

/// A log as a robot with a RealSense-style camera (raw, with a depth stream and a
/// rational_polynomial CameraInfo), a USB camera (JPEG, no CameraInfo, not in /tf_static), an
/// S1 on `/scan` and a Livox cloud, without odometry.
#[test]
fn rig_draft_of_a_mixed_real_robot_log() {
    use lidarcam::log::msgs::{
        Header, ImageMsg, PointCloud2Msg, PointFieldMsg, Time, TransformStampedMsg,
    };
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("rig-draft-mixed");
    let log = dir.join("robot.mcap");
    let mut w = LogWriter::create(&log).unwrap();
    let header = |t: f64, frame: &str| Header {
        stamp: Time::from_secs_f64(t),
        frame_id: frame.into(),
    };
    let ns = |t: f64| (t * 1e9) as u64;
    let s1 = lidarcam::lidar2d::LidarModel::S1.spec();
    let mut jpeg = Vec::new();
    image::RgbImage::from_pixel(64, 48, image::Rgb([200, 30, 30]))
        .write_to(
            &mut std::io::Cursor::new(&mut jpeg),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
    let mount = |frame: &str, z: f64| TransformStampedMsg {
        header: header(1.0, "base_link"),
        child_frame_id: frame.into(),
        transform: transform_of(&Pose3::translation(0.1, 0.0, z)),
    };
    w.write(
        "/tf_static",
        ns(1.0),
        &TfMessage {
            transforms: vec![
                mount("laser", 0.3),
                mount("camera_color_optical_frame", 0.5),
            ],
        },
    )
    .unwrap();
    for i in 0..11 {
        let t = 1.0 + i as f64 / s1.scan_rate_hz;
        let n = (360.0 / s1.angular_step_deg) as usize;
        let scan = LaserScanMsg {
            header: header(t, "laser"),
            angle_increment: s1.angular_step_deg.to_radians() as f32,
            ranges: vec![2.0; n],
            ..Default::default()
        };
        w.write("/scan", ns(t), &scan).unwrap();
        let rgb = ImageMsg {
            header: header(t, "camera_color_optical_frame"),
            width: 4,
            height: 3,
            encoding: "rgb8".into(),
            step: 12,
            data: vec![0; 36],
            ..Default::default()
        };
        w.write("/camera/color/image_raw", ns(t), &rgb).unwrap();
        let depth = ImageMsg {
            header: header(t, "camera_depth_optical_frame"),
            width: 2,
            height: 2,
            encoding: "16UC1".into(),
            step: 4,
            data: vec![0; 8],
            ..Default::default()
        };
        w.write("/camera/depth/image_rect_raw", ns(t), &depth)
            .unwrap();
        let info = CameraInfoMsg {
            header: header(t, "camera_color_optical_frame"),
            width: 4,
            height: 3,
            distortion_model: "rational_polynomial".into(),
            d: vec![0.1, -0.2, 0.001, 0.002, 0.03, 0.4, 0.5, 0.6],
            k: [3.1, 0.0, 1.6, 0.0, 3.2, 1.1, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        w.write("/camera/color/camera_info", ns(t), &info).unwrap();
        let usb = CompressedImageMsg {
            header: header(t, "usb_cam"),
            format: "jpeg".into(),
            data: jpeg.clone(),
        };
        w.write("/usb_cam/image_raw/compressed", ns(t), &usb)
            .unwrap();
        let cloud = PointCloud2Msg {
            header: header(t, "livox_frame"),
            height: 1,
            width: 1,
            fields: ["x", "y", "z"]
                .iter()
                .enumerate()
                .map(|(k, n)| PointFieldMsg {
                    name: (*n).into(),
                    offset: 4 * k as u32,
                    datatype: PointFieldMsg::FLOAT32,
                    count: 1,
                })
                .collect(),
            point_step: 12,
            row_step: 12,
            data: vec![0; 12],
            is_dense: true,
            ..Default::default()
        };
        w.write("/livox/lidar", ns(t), &cloud).unwrap();
    }
    w.finish().unwrap();

    let draft = lidarcam::rig_draft::draft_rig(&log).unwrap();
    let out = dir.join("drafted.toml");
    draft.write(&out, false).unwrap();
    let rig = Rig::load(&out).unwrap();
    assert_eq!(rig, draft.rig);
    let text = std::fs::read_to_string(&out).unwrap();

    let l = rig.lidar("laser", &out).unwrap();
    assert_eq!(l.model, lidarcam::lidar2d::LidarModel::S1);
    assert_eq!(l.topic(), "/scan");
    assert!((l.height_m - 0.3).abs() < 1e-12);
    // Two cameras (the depth stream left out and said so).
    assert_eq!(rig.cameras.len(), 2, "{text}");
    assert!(
        text.contains("/camera/depth/image_rect_raw (depth, 16UC1)"),
        "{text}"
    );
    let c = rig.camera("camera_color", &out).unwrap();
    assert_eq!((c.width, c.height), (4, 3));
    assert_eq!(c.topic.as_deref(), Some("/camera/color/image_raw"));
    let k = c.intrinsics.unwrap();
    assert_eq!((k.fx, k.fy, k.cx, k.cy), (3.1, 3.2, 1.6, 1.1));
    // A rational_polynomial CameraInfo is kept whole (it was once cut to plumb_bob's five).
    assert_eq!(k.model, lidarcam::camera::LensModel::RationalPolynomial);
    assert_eq!(
        k.coefficients(),
        &[0.1, -0.2, 0.001, 0.002, 0.03, 0.4, 0.5, 0.6]
    );
    assert!(
        comments_above(&text, "camera_color", "intrinsics")
            .join(" ")
            .contains("(K, D, rational_polynomial)"),
        "{text}"
    );
    assert!((c.base_from_camera().translation.vector.z - 0.5).abs() < 1e-12);
    // The USB camera: size from the JPEG's header; no CameraInfo of its own; not in /tf_static.
    let u = rig.camera("usb_cam", &out).unwrap();
    assert_eq!((u.width, u.height), (64, 48));
    assert!(u.intrinsics.is_none());
    assert!(
        comments_above(&text, "usb_cam", "base_from_camera")
            .iter()
            .any(|c| c.starts_with("# guessed:")),
        "{text}"
    );
    // The Livox cloud: a 3D LiDAR, on its topic, its mounting unknown.
    let l3 = rig.lidar3d.as_ref().unwrap();
    assert_eq!(l3.model, lidarcam::lidar3d::Lidar3dModel::Avia);
    assert_eq!(l3.topic(), "/livox/lidar");
    assert!(l3.base_from_lidar.is_none());
    // No odometry: no base, and the header says what stands in.
    assert!(rig.base.is_none());
    assert!(text.contains("No nav_msgs/Odometry topic"), "{text}");
    // Written once; a second write without force keeps it.
    assert!(matches!(
        draft.write(&out, false),
        Err(lidarcam::rig_draft::DraftError::Exists { .. })
    ));
}

/// The default rig with its camera's `[camera.intrinsics]` table replaced by `replacement`
/// (lines placed where the table was, inside `[[camera]]`).
fn rig_with_camera_lines(replacement: &str) -> String {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/kobuki-two-rplidar.toml"),
    )
    .unwrap();
    let start = text.find("[camera.intrinsics]").unwrap();
    let end = text[start..]
        .find("distortion = ")
        .map(|i| start + i + text[start + i..].find('\n').unwrap() + 1)
        .unwrap();
    format!("{}{replacement}\n{}", &text[..start], &text[end..])
}

/// `intrinsics_file`: a ROS camera_info YAML (as `calibrate intrinsics` writes it) or a
/// Kalibr camchain, relative to the rig's folder, read into the camera's intrinsics; a rig
/// saved from it stands alone; a file for another image size, a missing file, or both ways
/// at once are errors naming the rig, the camera and the file.
#[test]
fn a_rig_takes_its_intrinsics_from_a_camera_info_or_kalibr_file() {
    use lidarcam::camera::{Intrinsics, LensModel, PinholeCamera};
    let dir = tempdir("rig-intrinsics-file");
    let fisheye = Intrinsics::with_model(
        300.0,
        301.0,
        319.5,
        239.5,
        LensModel::Equidistant,
        &[0.01, -0.002, 0.0005, -0.0001],
    )
    .unwrap();
    std::fs::create_dir_all(dir.join("calib")).unwrap();
    std::fs::write(
        dir.join("calib/camera.yaml"),
        PinholeCamera::new(640, 480, fisheye).camera_info_yaml("camera"),
    )
    .unwrap();
    let rig_path = dir.join("rig.toml");
    std::fs::write(
        &rig_path,
        rig_with_camera_lines("intrinsics_file = \"calib/camera.yaml\""),
    )
    .unwrap();
    let rig = Rig::load(&rig_path).unwrap();
    assert_eq!(rig.cameras[0].intrinsics, Some(fisheye));
    assert_eq!(rig.cameras[0].intrinsics_file, None);
    // Saved, it holds the intrinsics themselves and reads back the same.
    let saved = dir.join("saved.toml");
    rig.save(&saved, "saved").unwrap();
    let text = std::fs::read_to_string(&saved).unwrap();
    assert!(
        text.contains("model = \"equidistant\"") && !text.contains("intrinsics_file"),
        "{text}"
    );
    assert_eq!(
        Rig::load(&saved).unwrap().cameras[0].intrinsics,
        Some(fisheye)
    );

    // Kalibr: the camera whose rostopic is the rig camera's.
    std::fs::write(
        dir.join("camchain.yaml"),
        "cam0:\n  camera_model: pinhole\n  distortion_model: radtan\n  \
         distortion_coeffs: [-0.28, 0.07, 0.0002, 1.8e-05]\n  intrinsics: [458.6, 457.3, 320.1, \
         240.2]\n  resolution: [640, 480]\n  rostopic: /camera/image_raw\n\
         cam1:\n  camera_model: pinhole\n  distortion_model: equidistant\n  \
         distortion_coeffs: [0.1, 0.0, 0.0, 0.0]\n  intrinsics: [300, 300, 320, 240]\n  \
         resolution: [640, 480]\n  rostopic: /other/image_raw\n",
    )
    .unwrap();
    std::fs::write(
        &rig_path,
        rig_with_camera_lines("intrinsics_file = \"camchain.yaml\""),
    )
    .unwrap();
    let k = Rig::load(&rig_path).unwrap().cameras[0].intrinsics.unwrap();
    assert_eq!((k.fx, k.cy, k.model), (458.6, 240.2, LensModel::PlumbBob));
    assert_eq!(k.coefficients(), &[-0.28, 0.07, 0.0002, 1.8e-05, 0.0]);

    let refused = |lines: &str| {
        std::fs::write(&rig_path, rig_with_camera_lines(lines)).unwrap();
        Rig::load(&rig_path).unwrap_err().to_string()
    };
    let e = refused("intrinsics_file = \"missing.yaml\"");
    assert!(
        e.contains("rig.toml") && e.contains("camera `camera`") && e.contains("missing.yaml"),
        "{e}"
    );
    std::fs::write(
        dir.join("small.yaml"),
        PinholeCamera::new(320, 240, fisheye).camera_info_yaml("camera"),
    )
    .unwrap();
    let e = refused("intrinsics_file = \"small.yaml\"");
    assert!(
        e.contains("small.yaml") && e.contains("320 x 240") && e.contains("640 x 480"),
        "{e}"
    );
    let e = refused(
        "intrinsics_file = \"calib/camera.yaml\"\nintrinsics = { fx = 1, fy = 1, cx = 1, cy = 1 }",
    );
    assert!(e.contains("both `intrinsics` and `intrinsics_file`"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
