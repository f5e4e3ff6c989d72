//! Contour data and the paper's label pipeline, against the simulator's exact labels.

use image::GrayImage;
use lidarcam::contour::{LabelOptions, paper_label};
use lidarcam::sim::contours::{SIZE, render_contour_sample, write_contour_dataset};

use crate::common::lidarcam;
use crate::end_to_end::tempdir;

/// Precision and recall of `pred` against `truth` with a tolerance of `r` pixels (each pixel
/// counts as matched when the other map has a pixel within `r`; not one-to-one).
fn tolerant_pr(pred: &GrayImage, truth: &GrayImage, r: i32) -> (f64, f64) {
    let near = |map: &GrayImage, x: i32, y: i32| {
        (-r..=r).any(|dy| {
            (-r..=r).any(|dx| {
                let (u, v) = (x + dx, y + dy);
                u >= 0
                    && v >= 0
                    && (u as u32) < map.width()
                    && (v as u32) < map.height()
                    && map.get_pixel(u as u32, v as u32)[0] > 0
            })
        })
    };
    let score = |a: &GrayImage, b: &GrayImage| {
        let (mut hit, mut total) = (0usize, 0usize);
        for (x, y, p) in a.enumerate_pixels() {
            if p[0] > 0 {
                total += 1;
                if near(b, x as i32, y as i32) {
                    hit += 1;
                }
            }
        }
        hit as f64 / total.max(1) as f64
    };
    (score(pred, truth), score(truth, pred))
}

#[test]
fn labels_are_exact_outlines_of_the_instance_masks() {
    let _exclusive = crate::common::cpu_exclusive();
    for index in 0..6 {
        let s = render_contour_sample(7, index, lidarcam::sim::camera::CameraProfile::Linear);
        assert_eq!(s.image.dimensions(), (SIZE, SIZE));
        assert!(!s.objects.is_empty() && s.objects.len() <= 3);
        let (w, h) = (SIZE as i64, SIZE as i64);
        let id = |x: i64, y: i64| s.mask.get_pixel(x as u32, y as u32)[0];
        for y in 0..h {
            for x in 0..w {
                if s.label.get_pixel(x as u32, y as u32)[0] == 0 {
                    continue;
                }
                // On an object, next to another surface.
                assert!(
                    id(x, y) > 0,
                    "view {index}: outline off every object at ({x}, {y})"
                );
                let differs = [(1, 0), (-1, 0), (0, 1), (0, -1)].iter().any(|(dx, dy)| {
                    let (u, v) = (x + dx, y + dy);
                    u >= 0 && v >= 0 && u < w && v < h && id(u, v) != id(x, y)
                });
                assert!(
                    differs,
                    "view {index}: outline inside a surface at ({x}, {y})"
                );
            }
        }
        // Every object-background boundary is labelled.
        for y in 0..h {
            for x in 0..w - 1 {
                let (a, b) = (id(x, y), id(x + 1, y));
                if a != b && (a == 0 || b == 0) {
                    let on = if a == 0 { (x + 1, y) } else { (x, y) };
                    assert_eq!(s.label.get_pixel(on.0 as u32, on.1 as u32)[0], 255);
                }
            }
        }
    }
    // Any view renders alone, the same every time.
    let a = render_contour_sample(7, 3, lidarcam::sim::camera::CameraProfile::Linear);
    assert_eq!(
        a.image,
        render_contour_sample(7, 3, lidarcam::sim::camera::CameraProfile::Linear).image
    );
    assert_ne!(
        a.image,
        render_contour_sample(8, 3, lidarcam::sim::camera::CameraProfile::Linear).image
    );
}

#[test]
fn the_paper_pipeline_recovers_most_outlines() {
    let _exclusive = crate::common::cpu_exclusive();
    // Median over views: the pipeline is a labelling aid, not the detector.
    let mut f = Vec::new();
    for index in 0..12 {
        let s = render_contour_sample(11, index, lidarcam::sim::camera::CameraProfile::Linear);
        let r = paper_label(&s.image, &LabelOptions::default());
        let (p, rc) = tolerant_pr(&r.label, &s.label, 2);
        f.push(if p + rc > 0.0 {
            2.0 * p * rc / (p + rc)
        } else {
            0.0
        });
    }
    f.sort_by(f64::total_cmp);
    let median = f[f.len() / 2];
    println!("paper label pipeline, 12 views: median F {median:.3} (2 px tolerance), all {f:.2?}");
    assert!(median > 0.6, "median F {median:.3}");
}

#[test]
fn sim_contours_and_contour_label_commands() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("contours-cli");
    let (ok, out, err) = lidarcam(&[
        "sim",
        "contours",
        "--count",
        "3",
        "--seed",
        "5",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("wrote 3 views"));
    for sub in ["images", "labels", "masks"] {
        for i in 0..3 {
            let p = dir.join(sub).join(format!("{i:04}.png"));
            let img = image::open(&p).unwrap();
            assert_eq!((img.width(), img.height()), (SIZE, SIZE), "{}", p.display());
        }
    }
    let written = write_contour_dataset(
        &tempdir("contours-lib"),
        1,
        5,
        lidarcam::sim::camera::CameraProfile::Linear,
    )
    .unwrap();
    assert_eq!(written.len(), 1);
    let label = dir.join("label.png");
    let (ok, out, err) = lidarcam(&[
        "contour",
        "label",
        "--image",
        dir.join("images/0000.png").to_str().unwrap(),
        "--out",
        label.to_str().unwrap(),
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(v["objects"].is_array());
    assert_eq!(image::open(&label).unwrap().width(), SIZE);
    // Bad input: a file that is not an image.
    let bogus = dir.join("bogus.png");
    std::fs::write(&bogus, b"not a png").unwrap();
    let (ok, _, err) = lidarcam(&[
        "contour",
        "label",
        "--image",
        bogus.to_str().unwrap(),
        "--out",
        label.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(err.contains("bogus.png"), "{err}");
}

mod detector {
    use std::path::Path;

    use lidarcam::contour::detect::{ContourDetector, ContourError};
    use lidarcam::contour::eval::evaluate_dataset;
    use lidarcam::sim::contours::{render_contour_sample, write_contour_dataset};

    use crate::common::lidarcam;
    use crate::end_to_end::tempdir;

    #[test]
    fn bad_models_are_refused_clearly() {
        let _exclusive = crate::common::cpu_exclusive();
        let missing = Path::new("/nonexistent/contour.onnx");
        match ContourDetector::load(missing) {
            Err(ContourError::Model { message, .. }) => {
                assert!(message.contains("No such file or directory"), "{message}")
            }
            other => panic!("{:?}", other.err()),
        }
        let dir = tempdir("contour-bad-model");
        let junk = dir.join("junk.onnx");
        std::fs::write(&junk, b"\x08\x07garbage that is not a protobuf model").unwrap();
        assert!(matches!(
            ContourDetector::load(&junk),
            Err(ContourError::Model { .. })
        ));
        let wrong = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/wrong-shape.onnx");
        match ContourDetector::load(&wrong) {
            Err(e @ ContourError::InputShape { .. }) => {
                assert!(e.to_string().contains("[1, 3, 320, 320]"), "{e}")
            }
            other => panic!("expected InputShape, got {:?}", other.err()),
        }
        let (ok, _, err) = lidarcam(&[
            "contour",
            "detect",
            "--image",
            "x.png",
            "--model",
            wrong.to_str().unwrap(),
        ]);
        assert!(!ok && err.contains("expected a [1, 3, 320, 320]"), "{err}");
    }

    #[test]
    fn the_shipped_model_finds_outlines_on_fresh_views() {
        let _exclusive = crate::common::cpu_exclusive();
        use lidarcam::sim::camera::CameraProfile;
        let detector = ContourDetector::shipped().unwrap();
        // A seed training never saw, through either camera: the realistic one (the sRGB
        // curve, auto exposure, JPEG) is what the simulator's logs and real frames show.
        for profile in [CameraProfile::Linear, CameraProfile::Realistic] {
            let dir = tempdir(&format!("contour-fresh-{}", profile.name()));
            write_contour_dataset(&dir, 24, 9001, profile).unwrap();
            let r = evaluate_dataset(&detector, &dir, None).unwrap();
            println!(
                "shipped model on 24 fresh {} views: ODS F {:.3}, OIS F {:.3}, AP {:.3}, MSE {:.4}, Canny ODS F {:.3}",
                profile.name(),
                r.ods_f,
                r.ois_f,
                r.ap,
                r.mse,
                r.canny_ods_f
            );
            assert!(r.ods_f > 0.7, "{}: ODS F {:.3}", profile.name(), r.ods_f);
            assert!(
                r.ods_f > r.canny_ods_f + 0.1,
                "{}: {:.3} vs Canny {:.3}",
                profile.name(),
                r.ods_f,
                r.canny_ods_f
            );
            assert!(r.mse < 0.0469, "{}: MSE {:.4}", profile.name(), r.mse);
        }
    }

    #[test]
    fn any_image_size_maps_back_to_its_pixels() {
        let _exclusive = crate::common::cpu_exclusive();
        let detector = ContourDetector::shipped().unwrap();
        let s = render_contour_sample(9002, 0, lidarcam::sim::camera::CameraProfile::Linear);
        let wide =
            image::imageops::resize(&s.image, 640, 360, image::imageops::FilterType::Triangle);
        let d = detector.detect(&wide).unwrap();
        for o in &d.objects {
            assert!(
                o.bbox[0] >= 0.0 && o.bbox[2] <= 639.0 && o.bbox[1] >= 0.0 && o.bbox[3] <= 359.0,
                "{:?}",
                o.bbox
            );
            assert!(
                o.polygon
                    .iter()
                    .all(|p| p[0] >= -0.5 && p[0] <= 639.5 && p[1] >= -0.5 && p[1] <= 359.5)
            );
        }
        let tiny = image::RgbImage::new(3, 2);
        assert!(detector.detect(&tiny).is_ok());
        assert!(matches!(
            detector.detect(&image::RgbImage::new(0, 0)),
            Err(ContourError::EmptyImage(0, 0))
        ));
    }
}

#[test]
fn contour_detect_and_eval_commands_print_their_fields() {
    let _exclusive = crate::common::cpu_exclusive();
    let dir = tempdir("contour-cli-detect");
    write_contour_dataset(
        &dir,
        3,
        9003,
        lidarcam::sim::camera::CameraProfile::Realistic,
    )
    .unwrap();
    let overlay = dir.join("overlay.png");
    let img = dir.join("images/0000.png");
    let (ok, out, err) = lidarcam(&[
        "contour",
        "detect",
        "--image",
        img.to_str().unwrap(),
        "--out",
        overlay.to_str().unwrap(),
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    for key in ["objects", "timings_ms", "width", "height"] {
        assert!(v.get(key).is_some(), "{key}");
    }
    for o in v["objects"].as_array().unwrap() {
        for key in ["polygon", "area_px", "bbox", "closed"] {
            assert!(o.get(key).is_some(), "{key}");
        }
    }
    assert_eq!(image::open(&overlay).unwrap().width(), SIZE);
    let (ok, out, err) = lidarcam(&["contour", "eval", "--data", dir.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    for key in [
        "ods_f",
        "ois_f",
        "ap",
        "mse",
        "canny_ods_f",
        "images",
        "ms_per_image",
    ] {
        assert!(v[key].is_number(), "{key}: {v}");
    }
    assert_eq!(v["images"], 3);
    let (ok, _, err) = lidarcam(&[
        "contour",
        "eval",
        "--data",
        tempdir("contour-empty").to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("images"), "{err}");
}
