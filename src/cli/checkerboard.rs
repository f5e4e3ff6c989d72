//! `sim checkerboard`, `sim intrinsics`, `calibrate checkerboard`, `calibrate intrinsics` and
//! `compare`: the 3D LiDAR side of the stack.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, anyhow};
use lidarcam::calib::checkerboard::{
    CheckerboardOptions, GrayF32, LidarCorners, analyse_shot, colour_cloud, solve,
};
use lidarcam::calib::intrinsics::{IntrinsicsOptions, IntrinsicsView, calibrate_intrinsics_with};
use lidarcam::camera::{LensModel, PinholeCamera};
use lidarcam::checkerboard::{BoardSpec, DetectOptions, detect_checkerboard, gray_f32};
use lidarcam::geometry::{PoseRecord, rotation_error_deg};
use lidarcam::pointcloud::{PointCloud, read_cloud, write_cloud};
use lidarcam::rig::{Lidar3dCalibration, Rig};
use lidarcam::sim::checkerboard::{
    CheckerboardSimConfig, CheckerboardTruth, heldout_errors, simulate_checkerboard, write_shot,
};

/// `lidarcam sim checkerboard`: the shot `config` describes, written to `out`.
pub fn run_sim_checkerboard(config: &CheckerboardSimConfig, out: PathBuf) -> Result<()> {
    let start = Instant::now();
    let shot = simulate_checkerboard(config);
    write_shot(&shot, &out).map_err(|e| anyhow!(e))?;
    let cam_visible = shot
        .truth
        .corners
        .iter()
        .filter(|c| c.camera_visible)
        .count();
    let lidar_visible = shot
        .truth
        .corners
        .iter()
        .filter(|c| c.lidar_visible)
        .count();
    println!(
        "wrote cloud.pcd ({} points), image.png, rig.toml, truth.toml and intensity.png to {} in {:.1} s; corners visible: camera {cam_visible}, LiDAR {lidar_visible} of {}",
        shot.cloud.len(),
        out.display(),
        start.elapsed().as_secs_f64(),
        shot.truth.corners.len()
    );
    Ok(())
}

/// `lidarcam sim intrinsics`.
pub fn run_sim_intrinsics(
    views: usize,
    seed: u64,
    out: PathBuf,
    photo: lidarcam::sim::checkerboard::PhotoOptions,
    lens: LensModel,
) -> Result<()> {
    let start = Instant::now();
    let (images, truth) =
        lidarcam::sim::checkerboard::simulate_intrinsics_views_with(views, seed, &photo, lens)
            .map_err(|e| anyhow!(e))?;
    lidarcam::sim::checkerboard::write_intrinsics_views(&images, &truth, &out)
        .map_err(|e| anyhow!(e))?;
    println!(
        "wrote {views} views to {}/images and the truth to {}/truth.toml in {:.1} s",
        out.display(),
        out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

fn load_gray(path: &std::path::Path) -> Result<(image::RgbImage, GrayF32)> {
    let img = lidarcam::image_decode::read_image_file(path)?;
    let gray = gray_f32(&img);
    Ok((img.to_rgb8(), gray))
}

/// Grey only, for a command that needs no colour: a JPEG is decoded to its luma alone, about
/// 70 % of the work of a colour decode for a baseline file (README "JPEG decoding").
fn load_gray_only(path: &std::path::Path) -> Result<GrayF32> {
    let grey = lidarcam::image_decode::read_grey_image_file(path)?;
    Ok(gray_f32(&image::DynamicImage::ImageLuma8(grey)))
}

/// `lidarcam calibrate intrinsics`.
pub fn run_calibrate_intrinsics(
    images: Vec<PathBuf>,
    board: (usize, usize),
    square: f64,
    model: LensModel,
    out: Option<PathBuf>,
    json: bool,
) -> Result<()> {
    let start = Instant::now();
    if !(square.is_finite() && square > 0.0) {
        return Err(anyhow!(
            "--square must be a positive length in metres, got {square}"
        ));
    }
    let spec = BoardSpec {
        inner_cols: board.0,
        inner_rows: board.1,
        square_m: square,
    };
    // Before any work: the YAMLs to write may not be images.
    if let Some(out) = &out {
        let inputs: Vec<&std::path::Path> = images.iter().map(PathBuf::as_path).collect();
        let camchain = camchain_beside(out);
        lidarcam::output_file::refuse_overlap(
            &inputs,
            &[
                lidarcam::output_file::Output::File(out),
                lidarcam::output_file::Output::File(&camchain),
            ],
        )?;
    }
    let mut size = None;
    let mut views = Vec::new();
    let mut used = Vec::new();
    let mut skipped = Vec::new();
    // One bad view costs one view: an image that cannot be read, or is not the size of the
    // first one read (one camera, one size), is skipped and named.
    for path in &images {
        let gray = match load_gray_only(path) {
            Ok(g) => g,
            Err(e) => {
                skipped.push((path.display().to_string(), format!("{e:#}")));
                continue;
            }
        };
        match size {
            None => size = Some(gray.dimensions()),
            Some(s) if s != gray.dimensions() => {
                skipped.push((
                    path.display().to_string(),
                    format!(
                        "the image is {}x{}, the first image read was {}x{}: one camera, one size",
                        gray.width(),
                        gray.height(),
                        s.0,
                        s.1
                    ),
                ));
                continue;
            }
            _ => {}
        }
        let det = match detect_checkerboard(&gray, &spec, &DetectOptions::camera()) {
            Ok(d) => d,
            Err(e) => {
                skipped.push((path.display().to_string(), e.to_string()));
                continue;
            }
        };
        // Intrinsics need each view's corners on a consistent board plane, not which corner
        // of the physical board they are: every placement is a rotation (handedness is kept)
        // plus a shift of the board frame, which the view's own pose absorbs. So a board that
        // is symmetric under a half turn (even x even squares, e.g. 7x5 inner corners) or a
        // partial grid is as good as a unique placement here.
        let Some(&p) = det.placements(&spec).first() else {
            skipped.push((
                path.display().to_string(),
                format!(
                    "the grid found ({} corners) does not fit a {}x{} board",
                    det.corners.len(),
                    spec.inner_cols,
                    spec.inner_rows
                ),
            ));
            continue;
        };
        let (object, pixels) = det
            .corners
            .iter()
            .map(|c| {
                let (i, j) = p.map(c.grid);
                (
                    nalgebra::Point2::new(i as f64 * square, j as f64 * square),
                    c.pixel,
                )
            })
            .unzip();
        views.push(IntrinsicsView { object, pixels });
        used.push(path.clone());
    }
    for (path, why) in &skipped {
        eprintln!("skipped {path}: {why}");
    }
    let skipped_list = || {
        skipped
            .iter()
            .map(|(p, why)| format!("\n  skipped {p}: {why}"))
            .collect::<String>()
    };
    let (w, h) = size.ok_or_else(|| {
        anyhow!(
            "none of the {} images could be read{}",
            images.len(),
            skipped_list()
        )
    })?;
    // Zhang's method needs three views (see `calibrate_intrinsics`).
    let options = IntrinsicsOptions {
        model,
        ..IntrinsicsOptions::default()
    };
    let fit = calibrate_intrinsics_with(w, h, &views, &options).map_err(|e| {
        anyhow!(
            "{e} ({} of {} images had a usable board; at least 3 are needed){}",
            views.len(),
            images.len(),
            skipped_list()
        )
    })?;
    let k = fit.intrinsics;
    let camera_info = out.unwrap_or_else(|| {
        used[0]
            .parent()
            .unwrap_or(std::path::Path::new("."))
            .join("camera_info.yaml")
    });
    let fitted = PinholeCamera::new(w, h, k);
    lidarcam::output_file::write_atomic(&camera_info, fitted.camera_info_yaml("camera"))
        .with_context(|| format!("writing {}", camera_info.display()))?;
    // Kalibr's form beside it; the topic is a placeholder (intrinsics come from images).
    let p = camchain_beside(&camera_info);
    let (camchain, camchain_skipped) =
        lidarcam::camera_info::write_kalibr_camchain(&p, &fitted, "/camera/image_raw", &[])
            .with_context(|| format!("writing {}", p.display()))?;
    // With a simulated set (truth.toml beside the images folder), report the errors.
    let truth = images
        .first()
        .and_then(|p| p.parent())
        .and_then(|d| d.parent())
        .map(|d| d.join("truth.toml"))
        .filter(|p| p.exists())
        .and_then(|p| std::fs::read_to_string(p).ok())
        .and_then(|t| toml::from_str::<lidarcam::sim::checkerboard::IntrinsicsTruth>(&t).ok());
    let seconds = start.elapsed().as_secs_f64();
    if json {
        let mut v = serde_json::json!({
            "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
            "model": k.model.ros_name(),
            "distortion": k.coefficients(),
            "camera_info": camera_info,
            "camchain": camchain,
            "camchain_skipped": camchain_skipped,
            "rms_px": fit.rms_px,
            "images_used": fit.views_used,
            "images_skipped": skipped.iter().map(|(p, why)| serde_json::json!({"image": p, "why": why})).collect::<Vec<_>>(),
            "skipped": skipped.iter().map(|(p, why)| serde_json::json!({"image": p, "reason": why})).collect::<Vec<_>>(),
            "per_image_rms_px": fit.per_view_rms_px,
            "seconds": seconds,
        });
        if let Some(t) = &truth {
            v["focal_error_pct"] = (100.0 * (k.fx - t.intrinsics.fx).abs() / t.intrinsics.fx)
                .max(100.0 * (k.fy - t.intrinsics.fy).abs() / t.intrinsics.fy)
                .into();
            v["principal_point_error_px"] = (k.cx - t.intrinsics.cx)
                .hypot(k.cy - t.intrinsics.cy)
                .into();
            // Coefficients compare only within one model.
            if k.model == t.intrinsics.model {
                let d: Vec<f64> = k
                    .coefficients()
                    .iter()
                    .zip(t.intrinsics.coefficients())
                    .map(|(e, t)| e - t)
                    .collect();
                v["distortion_error"] = d.into();
            }
            if let Some((rms, max)) = corner_errors(t, w, h, &used, &views) {
                v["corner_error_rms_px"] = rms.into();
                v["corner_error_max_px"] = max.into();
            }
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "intrinsics from {} of {} images ({}x{}):",
            fit.views_used,
            images.len(),
            w,
            h
        );
        println!(
            "  fx {:.3}  fy {:.3}  cx {:.3}  cy {:.3}",
            k.fx, k.fy, k.cx, k.cy
        );
        let coefficients: Vec<String> = k
            .model
            .coefficient_names()
            .iter()
            .zip(k.coefficients())
            .map(|(n, c)| format!("{n} {c:.6}"))
            .collect();
        println!(
            "  {} distortion {}",
            k.model.ros_name(),
            coefficients.join(" ")
        );
        println!("  reprojection RMS {:.3} px; {seconds:.2} s", fit.rms_px);
        println!("  camera_info: {}", camera_info.display());
        match (&camchain, &camchain_skipped) {
            (Some(p), _) => println!("  Kalibr camchain: {}", p.display()),
            (None, Some(why)) => println!("  no Kalibr camchain: {why}"),
            (None, None) => {}
        }
        if let Some(t) = &truth {
            println!(
                "  against the truth: fx {:+.3}%  fy {:+.3}%  principal point {:.2} px",
                100.0 * (k.fx - t.intrinsics.fx) / t.intrinsics.fx,
                100.0 * (k.fy - t.intrinsics.fy) / t.intrinsics.fy,
                (k.cx - t.intrinsics.cx).hypot(k.cy - t.intrinsics.cy),
            );
            if let Some((rms, max)) = corner_errors(t, w, h, &used, &views) {
                println!("  corners against the truth: RMS {rms:.3} px, max {max:.3} px");
            }
        }
    }
    Ok(())
}

/// Where Kalibr's camchain goes beside a camera_info YAML: `camchain.yaml` beside
/// `camera_info.yaml`, else `<stem>_camchain.yaml`.
fn camchain_beside(camera_info: &std::path::Path) -> PathBuf {
    let stem = camera_info
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = if stem == "camera_info" {
        "camchain.yaml".to_string()
    } else {
        format!("{stem}_camchain.yaml")
    };
    camera_info.with_file_name(name)
}

/// RMS and largest distance of the used views' corners from the true projection of the
/// nearest board corner (squares are tens of pixels, so the nearest is the right one for any
/// corner the detector may report). None when no used image is named in the truth.
fn corner_errors(
    truth: &lidarcam::sim::checkerboard::IntrinsicsTruth,
    w: u32,
    h: u32,
    used: &[PathBuf],
    views: &[IntrinsicsView],
) -> Option<(f64, f64)> {
    let cam = PinholeCamera::new(w, h, truth.intrinsics);
    let b = &truth.board;
    let mut errors = Vec::new();
    for (path, view) in used.iter().zip(views) {
        let name = path.file_name()?;
        let Some(vt) = truth
            .views
            .iter()
            .find(|v| std::path::Path::new(&v.image).file_name() == Some(name))
        else {
            continue;
        };
        let pose = vt.camera_from_board.to_pose().ok()?;
        let projected: Vec<nalgebra::Point2<f64>> = (0..b.inner_rows)
            .flat_map(|j| (0..b.inner_cols).map(move |i| (i, j)))
            .filter_map(|(i, j)| {
                cam.project(
                    &(pose
                        * nalgebra::Point3::new(i as f64 * b.square_m, j as f64 * b.square_m, 0.0)),
                )
            })
            .collect();
        for p in &view.pixels {
            let e = projected
                .iter()
                .map(|q| (q - p).norm())
                .fold(f64::INFINITY, f64::min);
            errors.push(e);
        }
    }
    if errors.is_empty() {
        return None;
    }
    let max = errors.iter().copied().fold(0.0, f64::max);
    Some((lidarcam::geometry::rms(errors.iter().copied()), max))
}

/// One shot's files: frames merged into one cloud, and the image.
struct ShotFiles {
    clouds: Vec<PathBuf>,
    image: PathBuf,
}

/// Where `calibrate checkerboard` takes its shots from.
pub enum ShotInput {
    /// `--cloud` and `--image`, one of each per shot.
    Files {
        clouds: Vec<String>,
        images: Vec<PathBuf>,
    },
    /// `--log LOG --at T1,T2,...`.
    Log { log: PathBuf, at: Vec<f64> },
}

/// `lidarcam calibrate checkerboard`.
pub fn run_calibrate_checkerboard(
    rig_path: PathBuf,
    input: ShotInput,
    window: Option<f64>,
    lidar_corners: Option<LidarCorners>,
    out: Option<PathBuf>,
    json: bool,
) -> Result<()> {
    let start = Instant::now();
    let rig = Rig::load(&rig_path)?;
    let (clouds, images, log) = match input {
        ShotInput::Files { clouds, images } => (clouds, images, None),
        ShotInput::Log { log, at } => (Vec::new(), Vec::new(), Some((log, at))),
    };
    if clouds.len() != images.len() {
        return Err(anyhow!(
            "{} --cloud and {} --image given: one of each per shot (merge a shot's frames with commas: --cloud a.pcd,b.pcd)",
            clouds.len(),
            images.len()
        ));
    }
    if clouds.is_empty() && log.is_none() {
        return Err(anyhow!(
            "no shots: give --cloud PCD and --image IMG, or --log LOG --at T1,T2,..."
        ));
    }
    let lidar = rig.lidar3d.as_ref().ok_or_else(|| {
        anyhow!(
            "{} has no [lidar3d] section: the 3D LiDAR to calibrate",
            rig_path.display()
        )
    })?;
    let cam_spec = rig
        .cameras
        .first()
        .ok_or_else(|| anyhow!("{} has no camera", rig_path.display()))?;
    let cam = cam_spec.model().ok_or_else(|| {
        anyhow!(
            "camera `{}` in {} has no intrinsics; run `lidarcam calibrate intrinsics` first",
            cam_spec.name,
            rig_path.display()
        )
    })?;
    let board = rig.checkerboard.unwrap_or_default();
    let nominal = match (&lidar.base_from_lidar, Some(&cam_spec.base_from_camera)) {
        (Some(l), Some(c)) => Some(c.to_pose()?.inverse() * l.to_pose()?),
        _ => None,
    };
    let shots: Vec<ShotFiles> = clouds
        .iter()
        .zip(&images)
        .map(|(c, i)| ShotFiles {
            clouds: c.split(',').map(PathBuf::from).collect(),
            image: i.clone(),
        })
        .collect();
    // The first input's folder: the default output's and the truth's place.
    let first_input: &std::path::Path = match &log {
        Some((log, _)) => log,
        None => &shots[0].clouds[0],
    };
    let input_dir = first_input
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."))
        .to_path_buf();
    // Before any work: no output (the rig, the coloured clouds beside it) may be an input.
    let out = out.unwrap_or_else(|| input_dir.join("calibrated-rig.toml"));
    let shot_count = match &log {
        Some((_, at)) => at.len(),
        None => shots.len(),
    };
    {
        use lidarcam::output_file::{Output, refuse_overlap};
        let mut inputs: Vec<&std::path::Path> = vec![&rig_path];
        for s in &shots {
            inputs.extend(s.clouds.iter().map(PathBuf::as_path));
            inputs.push(&s.image);
        }
        if let Some((log, _)) = &log {
            inputs.push(log);
        }
        let out_dir = out.parent().unwrap_or(std::path::Path::new("."));
        let mut files = vec![
            out.clone(),
            out_dir.join("coloured-cloud.ply"),
            out_dir.join(format!("{}_camchain.yaml", cam_spec.name)),
        ];
        files.extend((0..shot_count).map(|k| out_dir.join(format!("coloured-cloud-{k}.ply"))));
        let outputs: Vec<Output<'_>> = files.iter().map(|f| Output::File(f)).collect();
        refuse_overlap(&inputs, &outputs)?;
    }
    let mut options = CheckerboardOptions::for_model(lidar.model);
    if let Some(method) = lidar_corners {
        options.lidar_corners = method;
    }
    // With several shots, a shot that cannot be read is left out (and said so); one shot
    // alone must be read.
    let mut analyses = Vec::new();
    let mut analysed_shots: Vec<usize> = Vec::new();
    let mut unreadable: Vec<lidarcam::calib::checkerboard::DroppedShot> = Vec::new();
    let mut loaded = Vec::new();
    let from_log = match &log {
        Some((path, at)) => Some(
            lidarcam::calib::checkerboard_log::shots_from_log(path, &rig, at, window)
                .map_err(|e| anyhow!("{e}"))?,
        ),
        None => None,
    };
    let log_shots = from_log.as_ref().map_or(&[][..], |l| &l.shots[..]);
    // `k` indexes the log's shots or the files' shots, whichever there are.
    #[allow(clippy::needless_range_loop)]
    for k in 0..shot_count {
        let (cloud, rgb, gray, source) = if let Some(s) = log_shots.get(k) {
            let (log_path, _) = log.as_ref().expect("log shots come from a log");
            let source = format!("log {}, --at {}", log_path.display(), s.at_s);
            match &s.data {
                Ok((cloud, rgb)) => {
                    let gray = gray_f32(&image::DynamicImage::ImageRgb8(rgb.clone()));
                    (cloud.clone(), rgb.clone(), gray, source)
                }
                Err(e) if shot_count > 1 => {
                    unreadable.push(lidarcam::calib::checkerboard::DroppedShot {
                        shot: k,
                        reason: format!("{e} ({source})"),
                    });
                    continue;
                }
                Err(e) => return Err(anyhow!("shot {k}: {e} ({source})")),
            }
        } else {
            let shot = &shots[k];
            let needs_intensity = options.lidar_corners != LidarCorners::Panel;
            let (cloud, rgb, gray) = load_shot_files(k, shot, window, needs_intensity)?;
            let source = format!(
                "cloud {}, image {}",
                shot.clouds[0].display(),
                shot.image.display()
            );
            (cloud, rgb, gray, source)
        };
        if (rgb.width(), rgb.height()) != (cam.width, cam.height) {
            return Err(anyhow!(
                "shot {k} ({source}): the image is {}x{} but camera `{}` is {}x{}",
                rgb.width(),
                rgb.height(),
                cam_spec.name,
                cam.width,
                cam.height
            ));
        }
        // The LiDAR's corners are found in an intensity image: a cloud without intensities
        // has nothing to find them in (said here, not as an "unusable image" later).
        if cloud.intensity.is_none() && options.lidar_corners != LidarCorners::Panel {
            return Err(anyhow!(
                "shot {k} ({source}): the cloud has no intensity field; the LiDAR's corners are found in its intensity image"
            ));
        }
        match analyse_shot(k, &cam, &board, &gray, &cloud, nominal.as_ref(), &options) {
            Ok(analysis) => {
                analyses.push(analysis);
                analysed_shots.push(k);
                loaded.push((cloud, rgb));
            }
            Err(e) if shot_count > 1 => {
                unreadable.push(lidarcam::calib::checkerboard::DroppedShot {
                    shot: k,
                    reason: format!("{e} ({source})"),
                })
            }
            Err(e) => {
                return Err(anyhow!("{e} ({source})"));
            }
        }
    }
    if analyses.is_empty() {
        return Err(anyhow!(
            "no shot could be used:\n{}",
            unreadable
                .iter()
                .map(|d| format!("  {}", d.reason))
                .collect::<Vec<_>>()
                .join("\n")
        ));
    }
    let mut calib = solve(&cam, &analyses)?;
    // Shot numbers as given, not as analysed.
    calib.shots_used = calib
        .shots_used
        .iter()
        .map(|&i| analysed_shots[i])
        .collect();
    for d in &mut calib.dropped {
        d.shot = analysed_shots[d.shot];
    }
    let mut dropped = unreadable;
    dropped.extend(calib.dropped.iter().cloned());
    dropped.sort_by_key(|d| d.shot);
    let seconds = start.elapsed().as_secs_f64();
    let pose = calib.camera_from_lidar;

    // Outputs: the calibrated rig and the coloured clouds beside it.
    let mut calibrated = rig.clone();
    if let Some(l) = calibrated.lidar3d.as_mut() {
        l.calibration = Some(Lidar3dCalibration {
            camera: cam_spec.name.clone(),
            camera_from_lidar: PoseRecord::from(&pose),
            shots_used: calib.shots_used.len(),
            corners_used: calib.corners_used,
            reprojection_rms_px: calib.rms_px,
        });
    }
    calibrated.save(
        &out,
        &format!(
            "Calibrated by `lidarcam calibrate checkerboard` from {} shot(s); camera_from_lidar is in [lidar3d.calibration].",
            calib.shots_used.len()
        ),
    )?;
    let out_dir = out.parent().unwrap_or(std::path::Path::new("."));
    // Kalibr's camchain beside the rig, with the 3D LiDAR's T_cam_lidar.
    let p = out_dir.join(format!("{}_camchain.yaml", cam_spec.name));
    let (camchain, camchain_skipped) = lidarcam::camera_info::write_kalibr_camchain(
        &p,
        &cam,
        &cam_spec.topics().raw,
        &[(lidar.name.clone(), pose)],
    )
    .with_context(|| format!("writing {}", p.display()))?;
    let mut coloured_files = Vec::new();
    for (k, (cloud, rgb)) in loaded.iter().enumerate() {
        let coloured = colour_cloud(cloud, rgb, &cam, &pose);
        let name = if loaded.len() == 1 {
            "coloured-cloud.ply".to_string()
        } else {
            format!("coloured-cloud-{k}.ply")
        };
        let path = out_dir.join(name);
        write_cloud(&path, &coloured)?;
        coloured_files.push(path);
    }

    // Truth, when the first shot comes from the simulator.
    let truth = Some(input_dir.join("truth.toml"))
        .filter(|p| p.exists())
        .map(|p| CheckerboardTruth::load(&p))
        .transpose()
        .map_err(|e| anyhow!(e))?;
    let truth_errors = truth.as_ref().map(|t| {
        let tp = t.camera_from_lidar();
        let rot = rotation_error_deg(&pose.rotation, &tp.rotation);
        let trans = (pose.translation.vector - tp.translation.vector).norm() * 100.0;
        let heldout = heldout_errors(
            t,
            &PinholeCamera::new(cam.width, cam.height, t.intrinsics),
            &loaded[0].0,
            &pose,
        );
        (rot, trans, heldout)
    });

    if json {
        let shots_json: Vec<serde_json::Value> = analyses
            .iter()
            .zip(&calib.per_shot_px)
            .zip(&analysed_shots)
            .map(|((a, (mean, rms)), k)| {
                let used = calib.shots_used.contains(k);
                let mut shot = serde_json::json!({
                    "shot": k,
                    "used": used,
                    "panel": a.panel.map(|p| serde_json::json!({
                        "rings": p.rings,
                        "edge_points": p.edge_points,
                        "edge_rms_mm": p.edge_rms_m * 1e3,
                        "plane_rms_mm": p.plane_rms_m * 1e3,
                        "plane_points": p.plane_points,
                        "ends_per_side": p.ends_per_side,
                    })),
                    "camera_corners": a.camera_corners,
                    "lidar_corners": a.lidar_corners,
                    "matched": a.matched,
                    "corners_used": a.correspondences.len(),
                    "missing": a.missing.len(),
                    "reprojection_mean_px": mean,
                    "reprojection_rms_px": rms,
                    "board_points": a.board_points,
                    "measured_square_mm": a.measured_square_m * 1e3,
                    "lidar_corner_method": a.lidar_method,
                    "camera_placement": a.camera_cue,
                    "lidar_placement": a.lidar_cue,
                });
                if let Some(s) = log_shots.get(*k) {
                    shot["at"] = s.at_s.into();
                    shot["time_s"] = s.time_s.into();
                    shot["cloud_stamps"] = s.cloud_stamps_s.clone().into();
                    shot["image_stamp"] = s.image_stamp_s.into();
                }
                shot
            })
            .collect();
        let record = PoseRecord::from(&pose);
        let mut v = serde_json::json!({
            "shots": shots_json,
            "extrinsic": {
                "translation_m": record.translation_m,
                "quaternion_xyzw": record.quaternion_xyzw,
            },
            "reprojection_mean_px": calib.mean_px,
            "reprojection_rms_px": calib.rms_px,
            "corners_used": calib.corners_used,
            "shots_used": calib.shots_used,
            "dropped": dropped,
            "sigma_rotation_deg": calib.sigma_rotation_deg,
            "sigma_translation_m": calib.sigma_translation_m,
            "seconds": seconds,
            "rig": out,
            "coloured_clouds": coloured_files,
            "camchain": camchain,
            "camchain_skipped": camchain_skipped,
        });
        if let (Some(l), Some((path, _))) = (&from_log, &log) {
            v["log"] = serde_json::json!({
                "path": path,
                "format": l.format,
                "cloud_topic": l.cloud_topic,
                "image_topics": l.image_topics,
                "start": l.start_s,
                "warnings": l.warnings,
            });
        }
        if let Some((rot, trans, heldout)) = truth_errors {
            v["rotation_error_deg"] = rot.into();
            v["translation_error_cm"] = trans.into();
            if let Some((mean, rms, n)) = heldout {
                v["heldout_mean_px"] = mean.into();
                v["heldout_rms_px"] = rms.into();
                v["heldout_points"] = n.into();
            }
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "shot  camera corners  LiDAR corners  matched  missing  used  mean px  RMS px  panel edge RMS"
        );
        for ((a, (mean, rms)), k) in analyses.iter().zip(&calib.per_shot_px).zip(&analysed_shots) {
            let flag = if calib.shots_used.contains(k) {
                ""
            } else {
                "  (dropped)"
            };
            let panel = a
                .panel
                .map_or("-".to_string(), |p| format!("{:.1} mm", p.edge_rms_m * 1e3));
            println!(
                "{k:>4}  {:>14}  {:>13}  {:>7}  {:>7}  {:>4}  {mean:>7.3}  {rms:>6.3}  {panel:>14}{flag}",
                a.camera_corners,
                a.lidar_corners,
                a.matched,
                a.missing.len(),
                a.correspondences.len()
            );
        }
        for d in &dropped {
            println!("shot {} left out: {}", d.shot, d.reason);
        }
        if let Some(l) = &from_log {
            for w in &l.warnings {
                println!("warning: {w}");
            }
        }
        let r = PoseRecord::from(&pose);
        println!(
            "\ncamera_from_lidar: translation_m [{:.4}, {:.4}, {:.4}], quaternion_xyzw [{:.5}, {:.5}, {:.5}, {:.5}]",
            r.translation_m[0],
            r.translation_m[1],
            r.translation_m[2],
            r.quaternion_xyzw[0],
            r.quaternion_xyzw[1],
            r.quaternion_xyzw[2],
            r.quaternion_xyzw[3]
        );
        println!(
            "{} corners, reprojection mean {:.3} px, RMS {:.3} px; {seconds:.2} s",
            calib.corners_used, calib.mean_px, calib.rms_px
        );
        if let (Some(r), Some(t)) = (calib.sigma_rotation_deg, calib.sigma_translation_m) {
            println!(
                "one sigma (jackknife over {} shots): rotation [{:.3}, {:.3}, {:.3}] deg, translation [{:.2}, {:.2}, {:.2}] cm about/along the camera's x, y, z",
                calib.shots_used.len(),
                r[0],
                r[1],
                r[2],
                t[0] * 100.0,
                t[1] * 100.0,
                t[2] * 100.0
            );
        }
        if let Some((rot, trans, heldout)) = truth_errors {
            print!("against the truth: rotation {rot:.3} deg, translation {trans:.2} cm");
            if let Some((mean, rms, n)) = heldout {
                print!("; held-out points ({n}): mean {mean:.3} px, RMS {rms:.3} px");
            }
            println!();
        }
        println!(
            "wrote {} and {}",
            out.display(),
            coloured_files
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(())
}

/// One shot from its files: the clouds merged and cut to `window`, the image in colour and
/// grey. Any failure is the user's to fix, so it stops the command.
fn load_shot_files(
    k: usize,
    shot: &ShotFiles,
    window: Option<f64>,
    needs_intensity: bool,
) -> Result<(PointCloud, image::RgbImage, GrayF32)> {
    let mut cloud = PointCloud::default();
    for path in &shot.clouds {
        let frame = read_cloud(path)?;
        append(&mut cloud, frame, path)?;
    }
    let names = || {
        shot.clouds
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(",")
    };
    // The LiDAR's corners are found in an intensity image: a cloud without intensities
    // has nothing to find them in (said here, not as an "unusable image" later).
    if needs_intensity && cloud.intensity.is_none() {
        return Err(anyhow!(
            "shot {k} ({}): the cloud has no intensity field; the LiDAR's corners are found in its intensity image",
            names()
        ));
    }
    if let Some(w) = window {
        // Counted from the first point's time, whatever the clock's base (Unix-epoch
        // stamps, or seconds since the sensor started).
        let first = cloud
            .time
            .as_ref()
            .and_then(|t| t.iter().copied().filter(|t| t.is_finite()).reduce(f64::min));
        let points = cloud.points.len();
        cloud = cloud.time_window(first.unwrap_or(0.0), w);
        if cloud.points.is_empty() {
            return Err(anyhow!(
                "shot {k} ({}): time window empty: --window {w} s from the first point's time ({}) keeps none of its {points} points",
                names(),
                first.map_or("none: every point's time is NaN".into(), |t| format!(
                    "{t} s"
                ))
            ));
        }
    }
    let (rgb, gray) = load_gray(&shot.image)?;
    Ok((cloud, rgb, gray))
}

/// Appends a frame to a shot's cloud, with the file named in the error.
fn append(cloud: &mut PointCloud, frame: PointCloud, path: &std::path::Path) -> Result<()> {
    if cloud.is_empty() {
        *cloud = frame;
        return Ok(());
    }
    cloud
        .append(&frame)
        .map_err(|e| anyhow!("merging {}: {e}", path.display()))
}

/// `lidarcam compare`.
pub fn run_compare(
    seed: u64,
    options: &lidarcam::compare::CompareOptions,
    out: Option<PathBuf>,
    json: bool,
) -> Result<()> {
    let start = Instant::now();
    let (dir, _temp) = match out {
        Some(d) => (d, None),
        None => {
            let d = std::env::temp_dir()
                .join(format!("lidarcam-compare-{}-{seed}", std::process::id()));
            (d.clone(), Some(TempDir(d)))
        }
    };
    std::fs::create_dir_all(&dir).map_err(|e| anyhow!("cannot create {}: {e}", dir.display()))?;
    let c = lidarcam::compare::compare_with(seed, &dir, options).map_err(|e| anyhow!(e))?;
    if json {
        let mut v = serde_json::to_value(&c)?;
        v["total_seconds"] = start.elapsed().as_secs_f64().into();
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!("lidarcam compare: seed {seed}, camera {}\n", c.camera);
        print!("{}", lidarcam::compare::table(&c));
        println!(
            "\nheld-out: RMS pixel distance between the estimate's and the truth's projections of points no fit used; whole run {:.1} s",
            start.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

/// Removes a temporary folder when dropped.
struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
