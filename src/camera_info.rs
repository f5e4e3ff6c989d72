//! Intrinsics files as other tools write them: the ROS `camera_info` YAML
//! (`camera_calibration`, `camera_calibration_parsers`, and `lidarcam calibrate intrinsics`)
//! and Kalibr's camchain YAML (`camera_model: pinhole` with `radtan` or `equidistant`
//! distortion). A rig names one with `intrinsics_file` (see [`crate::rig`]).
//!
//! [`kalibr_camchain_yaml`] writes the camchain a calibration gives, with each LiDAR's
//! `T_cam_lidar`.
//!
//! Not for: camera models other than a pinhole with the lens models of
//! [`crate::camera::LensModel`] (Kalibr's `omni`, `ds` and `eucm` are refused by name).

use serde_norway::Value;

use crate::camera::{Intrinsics, LensModel, PinholeCamera};
use crate::geometry::Pose3;

/// Intrinsics read from a file, with the image size it was calibrated for.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationFile {
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
    /// `ros camera_info` or `kalibr camchain (cam0)`: what was read, for messages.
    pub format: String,
}

/// Reads a ROS camera_info or Kalibr camchain YAML. With a camchain of several cameras, the
/// one whose `rostopic` is one of `topics` is taken (or the only one). Errors say which key
/// is missing or wrong.
pub fn parse_calibration_yaml(text: &str, topics: &[&str]) -> Result<CalibrationFile, String> {
    let doc: Value = serde_norway::from_str(text).map_err(|e| format!("not YAML: {e}"))?;
    let map = doc
        .as_mapping()
        .ok_or("not a YAML mapping: neither a ROS camera_info nor a Kalibr camchain file")?;
    if map.contains_key("camera_matrix") || map.contains_key("image_width") {
        return ros_camera_info(&doc);
    }
    let cams: Vec<(String, &Value)> = map
        .iter()
        .filter_map(|(k, v)| {
            let name = k.as_str()?;
            (name.starts_with("cam") && v.get("intrinsics").is_some())
                .then(|| (name.to_string(), v))
        })
        .collect();
    let chosen = match cams.as_slice() {
        [] => {
            return Err(
                "neither a ROS camera_info (no `camera_matrix`) nor a Kalibr camchain (no \
                 `cam0` with `intrinsics`)"
                    .into(),
            );
        }
        [one] => one,
        many => many
            .iter()
            .find(|(_, v)| {
                v.get("rostopic")
                    .and_then(Value::as_str)
                    .is_some_and(|t| topics.contains(&t))
            })
            .ok_or_else(|| {
                format!(
                    "the camchain has {} cameras ({}) and none has the camera's topic ({}) as its \
                     `rostopic`",
                    many.len(),
                    many.iter()
                        .map(|(n, v)| format!(
                            "{n}: {}",
                            v.get("rostopic")
                                .and_then(Value::as_str)
                                .unwrap_or("no rostopic")
                        ))
                        .collect::<Vec<_>>()
                        .join(", "),
                    topics.join(" or ")
                )
            })?,
    };
    kalibr_camera(&chosen.0, chosen.1)
}

fn numbers(v: &Value, key: &str) -> Result<Vec<f64>, String> {
    let list = v
        .as_sequence()
        .ok_or_else(|| format!("`{key}` must be a list of numbers"))?;
    list.iter()
        .enumerate()
        .map(|(i, x)| {
            x.as_f64()
                .filter(|x| x.is_finite())
                .ok_or_else(|| format!("`{key}` element {} is not a finite number", i + 1))
        })
        .collect()
}

fn size(v: Option<&Value>, key: &str) -> Result<u32, String> {
    v.and_then(Value::as_u64)
        .filter(|&n| (1..=65_535).contains(&n))
        .map(|n| n as u32)
        .ok_or_else(|| format!("`{key}` must be an image size in pixels (1 to 65535)"))
}

fn ros_camera_info(doc: &Value) -> Result<CalibrationFile, String> {
    let width = size(doc.get("image_width"), "image_width")?;
    let height = size(doc.get("image_height"), "image_height")?;
    let k = numbers(
        doc.get("camera_matrix")
            .and_then(|m| m.get("data"))
            .ok_or("no `camera_matrix.data`")?,
        "camera_matrix.data",
    )?;
    if k.len() != 9 {
        return Err(format!(
            "`camera_matrix.data` must hold the 9 elements of K, got {}",
            k.len()
        ));
    }
    let name = doc
        .get("distortion_model")
        .and_then(Value::as_str)
        .unwrap_or("plumb_bob");
    let model = LensModel::from_ros_name(name).ok_or_else(|| {
        format!(
            "distortion_model `{name}` is not one lidarcam models (plumb_bob, rational_polynomial, \
             equidistant or fisheye)"
        )
    })?;
    let d = match doc
        .get("distortion_coefficients")
        .and_then(|m| m.get("data"))
    {
        Some(v) => numbers(v, "distortion_coefficients.data")?,
        None => Vec::new(),
    };
    // Too many coefficients are left for `with_model` to refuse with the model's count.
    let d = ros_coefficients(model, &d).unwrap_or(&d);
    let intrinsics = Intrinsics::with_model(k[0], k[4], k[2], k[5], model, d)
        .map_err(|e| format!("camera_matrix / distortion_coefficients: {e}"))?;
    Ok(CalibrationFile {
        width,
        height,
        intrinsics,
        format: "ROS camera_info".into(),
    })
}

/// Writes [`kalibr_camchain_yaml`] to `path`: `(Some(path), None)` when written, `(None,
/// Some(why))` when the lens has no Kalibr form (nothing is written then).
pub fn write_kalibr_camchain(
    path: &std::path::Path,
    cam: &PinholeCamera,
    rostopic: &str,
    camera_from_lidars: &[(String, Pose3)],
) -> std::io::Result<(Option<std::path::PathBuf>, Option<String>)> {
    match kalibr_camchain_yaml(cam, rostopic, camera_from_lidars) {
        Ok(text) => {
            crate::output_file::write_atomic(path, text)?;
            Ok((Some(path.to_path_buf()), None))
        }
        Err(why) => Ok((None, Some(why))),
    }
}

/// A ROS `D` as `model` holds it: all of it when it fits the model's count, or for plumb_bob
/// its first five when the rest are zeros (camera_calibration writes five; some drivers pad to
/// eight, as rational_polynomial's). `None` when it does not fit.
pub fn ros_coefficients(model: LensModel, d: &[f64]) -> Option<&[f64]> {
    if d.len() <= model.coefficient_count() {
        Some(d)
    } else if model == LensModel::PlumbBob && d[5..].iter().all(|c| *c == 0.0) {
        Some(&d[..5])
    } else {
        None
    }
}

fn kalibr_camera(name: &str, cam: &Value) -> Result<CalibrationFile, String> {
    let key = |k: &str| format!("{name}.{k}");
    let camera_model = cam
        .get("camera_model")
        .and_then(Value::as_str)
        .unwrap_or("pinhole");
    if camera_model != "pinhole" {
        return Err(format!(
            "`{}` is `{camera_model}`: lidarcam reads Kalibr's pinhole cameras only (radtan or \
             equidistant distortion)",
            key("camera_model")
        ));
    }
    let k = numbers(
        cam.get("intrinsics")
            .ok_or_else(|| format!("no `{}`", key("intrinsics")))?,
        &key("intrinsics"),
    )?;
    let [fx, fy, cx, cy] = k[..] else {
        return Err(format!(
            "`{}` must be [fu, fv, pu, pv], got {} numbers",
            key("intrinsics"),
            k.len()
        ));
    };
    let resolution = numbers(
        cam.get("resolution")
            .ok_or_else(|| format!("no `{}`", key("resolution")))?,
        &key("resolution"),
    )?;
    let [w, h] = resolution[..] else {
        return Err(format!("`{}` must be [width, height]", key("resolution")));
    };
    let side = |x: f64| {
        ((1.0..=65_535.0).contains(&x) && x.fract() == 0.0)
            .then_some(x as u32)
            .ok_or_else(|| format!("`{}` must be whole pixels", key("resolution")))
    };
    let distortion = cam
        .get("distortion_model")
        .and_then(Value::as_str)
        .unwrap_or("radtan");
    let d = match cam.get("distortion_coeffs") {
        Some(v) => numbers(v, &key("distortion_coeffs"))?,
        None => Vec::new(),
    };
    let model = match distortion {
        // Kalibr's radtan is k1 k2 r1 r2: plumb_bob's order without k3.
        "radtan" => LensModel::PlumbBob,
        "equidistant" => LensModel::Equidistant,
        other => {
            return Err(format!(
                "`{}` is `{other}`: lidarcam reads radtan and equidistant",
                key("distortion_model")
            ));
        }
    };
    let intrinsics = Intrinsics::with_model(fx, fy, cx, cy, model, &d)
        .map_err(|e| format!("{}: {e}", key("distortion_coeffs")))?;
    Ok(CalibrationFile {
        width: side(w)?,
        height: side(h)?,
        intrinsics,
        format: format!("Kalibr camchain ({name})"),
    })
}

/// Kalibr's camchain YAML for one camera: `cam0` with `camera_model`, `intrinsics`,
/// `distortion_model`, `distortion_coeffs`, `resolution`, `rostopic`, and `T_cam_lidar`: per
/// LiDAR name, the 4x4 camera_from_lidar (Kalibr's `T_a_b` maps b's coordinates into a's).
/// `Err` says why the lens has no Kalibr form: Kalibr's radtan has no k3, and it has no
/// rational polynomial.
pub fn kalibr_camchain_yaml(
    cam: &PinholeCamera,
    rostopic: &str,
    camera_from_lidars: &[(String, Pose3)],
) -> Result<String, String> {
    let k = &cam.intrinsics;
    let (model, coefficients) = match k.model {
        LensModel::PlumbBob if k.distortion[4] != 0.0 => {
            return Err(format!(
                "plumb_bob with k3 = {} has no Kalibr form (radtan is k1 k2 p1 p2)",
                k.distortion[4]
            ));
        }
        LensModel::PlumbBob => ("radtan", &k.distortion[..4]),
        LensModel::Equidistant => ("equidistant", k.coefficients()),
        LensModel::RationalPolynomial => {
            return Err("Kalibr has no rational_polynomial model".into());
        }
    };
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.12}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mut out = format!(
        "cam0:\n  camera_model: pinhole\n  intrinsics: [{}]\n  distortion_model: {model}\n  \
         distortion_coeffs: [{}]\n  resolution: [{}, {}]\n  rostopic: {rostopic}\n",
        list(&[k.fx, k.fy, k.cx, k.cy]),
        list(coefficients),
        cam.width,
        cam.height
    );
    if !camera_from_lidars.is_empty() {
        out.push_str("  T_cam_lidar:\n");
        for (name, pose) in camera_from_lidars {
            let m = pose.to_homogeneous();
            out.push_str(&format!("    {name}:\n"));
            for r in 0..4 {
                let row: Vec<f64> = (0..4).map(|c| m[(r, c)]).collect();
                out.push_str(&format!("    - [{}]\n", list(&row)));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::PinholeCamera;

    /// As ROS's camera_calibration writes it (the layout of its `ost.yaml`).
    const ROS: &str = "image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [628.1, 0.0, 319.2, 0.0, 627.5, 241.7, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.31, 0.09, 0.001, -0.0004, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [600.0, 0.0, 320.0, 0.0, 0.0, 600.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0]
";

    /// As Kalibr writes `camchain-*.yaml` (two cameras, one fisheye).
    const KALIBR: &str = "cam0:
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [-0.28, 0.07, 0.0002, 1.8e-05]
  distortion_model: radtan
  intrinsics: [458.654, 457.296, 367.215, 248.375]
  resolution: [752, 480]
  rostopic: /cam0/image_raw
cam1:
  T_cn_cnm1:
  - [0.99, 0.0, 0.0, -0.11]
  - [0.0, 1.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [0]
  camera_model: pinhole
  distortion_coeffs: [-0.013, 0.0031, -0.0012, 0.0002]
  distortion_model: equidistant
  intrinsics: [640.0, 641.0, 962.3, 597.8]
  resolution: [1920, 1200]
  rostopic: /fisheye/image_raw
";

    #[test]
    fn ros_camera_info_reads_k_and_d() {
        let f = parse_calibration_yaml(ROS, &[]).unwrap();
        assert_eq!((f.width, f.height), (640, 480));
        let k = f.intrinsics;
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (628.1, 627.5, 319.2, 241.7));
        assert_eq!(k.model, LensModel::PlumbBob);
        assert_eq!(k.coefficients(), &[-0.31, 0.09, 0.001, -0.0004, 0.0]);
        // What `calibrate intrinsics` writes reads back as it was, for every model.
        for (model, d) in [
            (LensModel::Equidistant, &[0.05, -0.01, 0.002, -0.0003][..]),
            (
                LensModel::RationalPolynomial,
                &[-0.3, 0.1, 0.001, -0.002, 0.01, 0.05, -0.02, 0.003][..],
            ),
        ] {
            let k = Intrinsics::with_model(400.0, 410.0, 640.0, 480.0, model, d).unwrap();
            let yaml = PinholeCamera::new(1280, 960, k).camera_info_yaml("cam");
            let back = parse_calibration_yaml(&yaml, &[]).unwrap();
            assert_eq!(back.intrinsics, k, "{yaml}");
            assert_eq!((back.width, back.height), (1280, 960));
        }
        // `fisheye`, as some ROS 1 drivers name it.
        let fish = ROS.replace("plumb_bob", "fisheye").replace(
            "cols: 5\n  data: [-0.31, 0.09, 0.001, -0.0004, 0.0]",
            "cols: 4\n  data: [0.1, 0.01, 0.0, 0.0]",
        );
        let f = parse_calibration_yaml(&fish, &[]).unwrap();
        assert_eq!(f.intrinsics.model, LensModel::Equidistant);
        assert_eq!(f.intrinsics.coefficients(), &[0.1, 0.01, 0.0, 0.0]);
    }

    #[test]
    fn kalibr_camchain_picks_the_camera_by_topic() {
        let f = parse_calibration_yaml(KALIBR, &["/fisheye/image_raw"]).unwrap();
        assert_eq!((f.width, f.height), (1920, 1200));
        assert_eq!(f.intrinsics.model, LensModel::Equidistant);
        assert_eq!(
            (
                f.intrinsics.fx,
                f.intrinsics.fy,
                f.intrinsics.cx,
                f.intrinsics.cy
            ),
            (640.0, 641.0, 962.3, 597.8)
        );
        assert_eq!(
            f.intrinsics.coefficients(),
            &[-0.013, 0.0031, -0.0012, 0.0002]
        );
        assert_eq!(f.format, "Kalibr camchain (cam1)");
        let f = parse_calibration_yaml(KALIBR, &["/cam0/image_raw"]).unwrap();
        assert_eq!(f.intrinsics.model, LensModel::PlumbBob);
        assert_eq!(
            f.intrinsics.coefficients(),
            &[-0.28, 0.07, 0.0002, 1.8e-05, 0.0]
        );
        let e = parse_calibration_yaml(KALIBR, &["/other/image_raw"]).unwrap_err();
        assert!(
            e.contains("cam0: /cam0/image_raw") && e.contains("/other/image_raw"),
            "{e}"
        );
        // One camera needs no topic.
        let one = KALIBR.split("cam1:").next().unwrap();
        assert_eq!(parse_calibration_yaml(one, &[]).unwrap().width, 752);
    }

    #[test]
    fn the_camchain_written_reads_back_with_its_transforms() {
        let k = Intrinsics::with_model(
            640.0,
            641.0,
            962.3,
            597.8,
            LensModel::Equidistant,
            &[-0.013, 0.0031, -0.0012, 0.0002],
        )
        .unwrap();
        let cam = PinholeCamera::new(1920, 1200, k);
        let pose = Pose3::from_parts(
            nalgebra::Translation3::new(0.1, -0.2, 0.05),
            nalgebra::UnitQuaternion::from_euler_angles(0.1, -0.3, 1.2),
        );
        let yaml =
            kalibr_camchain_yaml(&cam, "/fisheye/image_raw", &[("lidar".into(), pose)]).unwrap();
        let back = parse_calibration_yaml(&yaml, &["/fisheye/image_raw"]).unwrap();
        assert!((back.intrinsics.fx - k.fx).abs() < 1e-9);
        assert_eq!(back.intrinsics.model, LensModel::Equidistant);
        assert_eq!((back.width, back.height), (1920, 1200));
        // T_cam_lidar maps a LiDAR point into the camera as the pose does.
        let doc: Value = serde_norway::from_str(&yaml).unwrap();
        let rows = doc["cam0"]["T_cam_lidar"]["lidar"].as_sequence().unwrap();
        let m = nalgebra::Matrix4::from_fn(|r, c| rows[r][c].as_f64().unwrap());
        let p = nalgebra::Point3::new(1.0, 2.0, 3.0);
        let q = m * p.to_homogeneous();
        assert!((q.xyz() - (pose * p).coords).norm() < 1e-9);
        // No Kalibr form: plumb_bob with k3, rational_polynomial.
        let k3 = PinholeCamera::new(
            640,
            480,
            Intrinsics::plumb_bob(1.0, 1.0, 1.0, 1.0, [0.1, 0.0, 0.0, 0.0, 0.2]),
        );
        assert!(
            kalibr_camchain_yaml(&k3, "/c", &[])
                .unwrap_err()
                .contains("k3")
        );
        let plain = PinholeCamera::new(
            640,
            480,
            Intrinsics::plumb_bob(1.0, 1.0, 1.0, 1.0, [0.1, 0.0, 0.0, 0.0, 0.0]),
        );
        assert!(
            kalibr_camchain_yaml(&plain, "/c", &[])
                .unwrap()
                .contains("distortion_model: radtan")
        );
    }

    #[test]
    fn wrong_files_say_what_is_wrong() {
        let e = |t: &str| parse_calibration_yaml(t, &[]).unwrap_err();
        assert!(e("- 1\n- 2\n").contains("not a YAML mapping"));
        assert!(e("foo: 1\n").contains("neither a ROS camera_info"));
        assert!(e(&ROS.replace("628.1, 0.0, ", "")).contains("9 elements of K, got 7"));
        assert!(e(&ROS.replace("image_width: 640", "image_width: -3")).contains("image_width"));
        assert!(e(&ROS.replace("plumb_bob", "kannala")).contains("`kannala`"));
        assert!(e(&ROS.replace("628.1", "-628.1")).contains("focal lengths must be positive"));
        assert!(e(&ROS.replace("0.09", ".nan")).contains("element 2 is not a finite number"));
        let omni = KALIBR
            .split("cam1:")
            .next()
            .unwrap()
            .replace("pinhole", "omni");
        assert!(e(&omni).contains("`cam0.camera_model` is `omni`"));
        let wide = KALIBR
            .split("cam1:")
            .next()
            .unwrap()
            .replace("radtan", "fov");
        assert!(e(&wide).contains("`cam0.distortion_model` is `fov`"));
        assert!(
            e("cam0:\n  intrinsics: [1, 2, 3]\n  resolution: [4, 5]\n")
                .contains("[fu, fv, pu, pv]")
        );
    }
}
