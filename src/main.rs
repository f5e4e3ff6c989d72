//! The `lidarcam` command: a thin shell over the library.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};

mod cli;

use cli::values::{
    MAX_FPS, MAX_RUN_SECONDS, MAX_SIM_SECONDS, board_size, camera_profile, count_in, lens_model,
    number_in, positive_up_to,
};

/// Most board poses of a simulated or demo session.
const MAX_POSES: usize = 200;
/// Most scans per LiDAR per pose.
const MAX_SCANS: usize = 1000;
/// Most scans per LiDAR of a whole simulated session (poses x scans): 10000 keeps a session
/// of two LiDARs well under a gigabyte.
const MAX_SESSION_SCANS: usize = 10_000;

use lidarcam::demo::{calibrate_and_write, notes, summary_table};
use lidarcam::lidar2d::LidarModel;
use lidarcam::rig::{Rig, default_rig};
use lidarcam::session::Session;
use lidarcam::sim::{NoiseLevel, VBoardSessionConfig, simulate_vboard_session};

#[derive(Parser)]
#[command(
    name = "lidarcam",
    version,
    about = "2D LiDAR and camera calibration, simulation and mapping for low-cost robots"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate a V-board session, calibrate it and report the errors against the truth.
    Demo {
        /// Where to write the session, the results and the overlays.
        #[arg(long, default_value = "demo-out")]
        out: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Board poses (1 to 200).
        #[arg(long, default_value_t = 15, value_parser = count_in(1usize, MAX_POSES))]
        poses: usize,
        /// Then drive the calibrated robot past objects for this long and map the log (0: stop
        /// after the calibration; at most 3600).
        #[arg(long, default_value_t = 32.0, value_parser = number_in(0.0, MAX_SIM_SECONDS))]
        drive_seconds: f64,
        /// Print one JSON object instead of the table.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        camera: SimCamera,
    },
    /// Simulate sensor data.
    Sim {
        #[command(subcommand)]
        what: SimCommand,
    },
    /// Calibrate sensors.
    Calibrate {
        #[command(subcommand)]
        what: CalibrateCommand,
    },
    /// Build a 3D map of the objects in a log: heights, postures, virtual points.
    Map(cli::map::MapArgs),
    /// RPLiDAR devices: information, scans, an emulator, offline decoding of captures.
    Lidar {
        #[command(subcommand)]
        what: cli::lidar::LidarCommand,
    },
    /// The live robot: open every device of the rig, record, map as it drives (or emulate it
    /// all with --emulate).
    Run(cli::run::RunArgs),
    /// The Kobuki base: information, odometry, an emulator.
    Kobuki {
        #[command(subcommand)]
        what: cli::kobuki::KobukiCommand,
    },
    /// Record every LiDAR of a rig (and its camera, from an image folder) into an MCAP log.
    Record {
        #[arg(long)]
        rig: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Seconds to record (default: until Ctrl-C; at most 30 days).
        #[arg(long, value_parser = positive_up_to(MAX_RUN_SECONDS))]
        duration: Option<f64>,
        /// Override a LiDAR's port: NAME=PORT (repeatable).
        #[arg(long, value_parser = cli::log::parse_lidar_port)]
        lidar: Vec<(String, String)>,
        /// Scan mode for every LiDAR (id or name).
        #[arg(long)]
        mode: Option<String>,
        /// Also save each LiDAR's raw bytes as DIR/<lidar>.bin (for `lidar decode`).
        #[arg(long)]
        capture_dir: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Rig files: draft one from a log.
    Rig {
        #[command(subcommand)]
        what: cli::rig::RigCommand,
    },
    /// Inspect logs (MCAP or ROS 1 bags).
    Log {
        #[command(subcommand)]
        what: cli::log::LogCommand,
    },
    /// Object contours in images.
    Contour {
        #[command(subcommand)]
        what: cli::contour::ContourCommand,
    },
    /// Simulate one robot with a 2D LiDAR pair and a 3D LiDAR seeing the same camera,
    /// calibrate both ways (V-board and checkerboard) and compare them against the truth.
    Compare {
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Another 3D LiDAR beside the Avia: a vlp-16 gets 20 shots of a board on a panel
        /// solved jointly, and one shot alone; other models one shot of the default board.
        #[arg(long, value_enum)]
        lidar3d: Option<lidarcam::lidar3d::Lidar3dModel>,
        /// The robot camera's lens: plumb_bob (the default rig's), equidistant (f = 320 px)
        /// or rational_polynomial.
        #[arg(long, value_parser = lens_model, default_value = "plumb_bob")]
        camera_model: lidarcam::camera::LensModel,
        /// Where to write both simulated data sets and results (default: a temporary folder).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        camera: SimCamera,
    },
}

/// The simulated camera of every command that renders one.
#[derive(clap::Args, Clone, Copy)]
struct SimCamera {
    /// The camera: `realistic` (the default: auto exposure, vignetting, the sRGB tone curve,
    /// noise after it, frames in logs as JPEG at quality 85; calibrate with a rig whose camera
    /// says `tone_curve = "srgb"`, as the shipped rig does) or `linear` (values linear in
    /// light, frames in logs as PNG).
    #[arg(long = "camera", value_parser = camera_profile, default_value = "realistic")]
    profile: lidarcam::sim::camera::CameraProfile,
}

#[derive(Subcommand)]
enum SimCommand {
    /// Views of the default checkerboard for camera intrinsics: DIR/images/NN.png and
    /// DIR/truth.toml.
    Intrinsics {
        /// Views (1 to 200).
        #[arg(long, default_value_t = 10, value_parser = count_in(1usize, 200))]
        views: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// A specular highlight (a ceiling light on glossy print) over part of the board.
        #[arg(long)]
        glare: bool,
        /// Compress each view as JPEG at this quality (1-100) and decode it back.
        #[arg(long, value_parser = clap::value_parser!(u8).range(1..=100))]
        jpeg_quality: Option<u8>,
        /// Two hands holding the board by its edges.
        #[arg(long)]
        hands: bool,
        /// The camera's lens: plumb_bob (default), rational_polynomial or equidistant (a
        /// fisheye about 150 degrees across).
        #[arg(long, value_parser = lens_model, default_value = "plumb_bob")]
        camera_model: lidarcam::camera::LensModel,
        #[command(flatten)]
        camera: SimCamera,
    },
    /// A single checkerboard shot for 3D LiDAR to camera calibration: DIR/cloud.pcd,
    /// DIR/image.png, DIR/rig.toml (extrinsic unknown), DIR/truth.toml, DIR/intensity.png.
    Checkerboard {
        #[arg(long, value_enum, default_value_t = lidarcam::lidar3d::Lidar3dModel::Avia)]
        lidar: lidarcam::lidar3d::Lidar3dModel,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// Put a pole in front of the board, hiding about 30% of it.
        #[arg(long)]
        occluded: bool,
        /// Slide the board to the edge of the view, about 30% of its corners outside the image.
        #[arg(long)]
        at_border: bool,
        /// LiDAR integration time (frames merged), seconds (at most 10).
        #[arg(long, default_value_t = 1.0, value_parser = positive_up_to(10.0))]
        duration: f64,
        /// Shot number: shots of one seed share the rig (the truth extrinsic) with the board
        /// placed anew, for joint calibration from several shots.
        #[arg(long, default_value_t = 0)]
        shot: u64,
        /// The camera's lens: plumb_bob (default), rational_polynomial or equidistant (a
        /// 1920x1200 fisheye about 150 degrees across).
        #[arg(long, value_parser = lens_model, default_value = "plumb_bob")]
        camera_model: lidarcam::camera::LensModel,
        /// The board as shot for a sparse LiDAR: 6 x 8 inner corners of 100 mm on a
        /// 1000 x 800 mm panel (print 10 mm off centre), 2.5-6 m away, turned 20-45 degrees
        /// about its normal.
        #[arg(long)]
        panel: bool,
        #[command(flatten)]
        camera: SimCamera,
    },
    /// Training or evaluation data for the contour detector: DIR/images, DIR/labels (object
    /// outlines, 255 on 0) and DIR/masks (instance ids), 320x320 PNGs.
    Contours {
        /// Views (1 to 100000).
        #[arg(long, value_parser = count_in(1usize, 100_000))]
        count: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        camera: SimCamera,
    },
    /// The robot driving past known objects: scans of every LiDAR, camera frames, odometry
    /// and the truth, as an MCAP log like `record` writes.
    Drive {
        #[arg(long)]
        rig: PathBuf,
        /// Seconds to drive (at most 3600).
        #[arg(long, default_value_t = 20.0, value_parser = positive_up_to(MAX_SIM_SECONDS))]
        seconds: f64,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Camera frames per second (at most 60).
        #[arg(long, default_value_t = 5.0, value_parser = positive_up_to(MAX_FPS))]
        fps: f64,
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        camera: SimCamera,
    },
    /// A V-board calibration session: per pose, scans of each LiDAR and one image, plus the
    /// truth (--out DIR); or a log of the board carried from pose to pose (--log OUT.mcap).
    #[command(group = clap::ArgGroup::new("sim_vboard_output").args(["out", "log"]).required(true).multiple(true))]
    Vboard {
        #[arg(long)]
        rig: PathBuf,
        /// Board poses (1 to 200).
        #[arg(long, default_value_t = 15, value_parser = count_in(1usize, MAX_POSES))]
        poses: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// The session directory to write.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write an MCAP log instead (or as well): a person carries the board between the same
        /// poses, it stands still 2-4 s at each (truth on /sim/truth).
        #[arg(long)]
        log: Option<PathBuf>,
        /// Camera frames per second of the log (at most 60).
        #[arg(long, default_value_t = 5.0, requires = "log", value_parser = positive_up_to(MAX_FPS))]
        fps: f64,
        /// Scans per LiDAR per pose (1 to 1000; poses x scans at most 10000).
        #[arg(long, default_value_t = 30, value_parser = count_in(1usize, MAX_SCANS))]
        scans: usize,
        /// Simulate every LiDAR as this model instead of the rig's.
        #[arg(long, value_parser = parse_model)]
        lidar_model: Option<LidarModel>,
        /// Range noise: what real units typically show, or the datasheet's bound.
        #[arg(long, value_enum, default_value_t = NoiseLevel::Typical)]
        noise: NoiseLevel,
        /// Build the robot exactly as the rig says (by default the camera and LiDARs are
        /// mounted a little off, as on a real robot, and the truth says by how much).
        #[arg(long)]
        exact_mounting: bool,
        /// Also write the robot as built (the rig with the true mounting), to simulate a drive
        /// of the same robot with `sim drive --rig`.
        #[arg(long)]
        as_built_rig: Option<PathBuf>,
        #[command(flatten)]
        camera: SimCamera,
        /// With --log: print one JSON object about the log.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum CalibrateCommand {
    /// The 3D LiDAR to the camera from single shots of a checkerboard (one cloud and one
    /// image each; several shots are solved jointly), from files or from a log.
    #[command(group = clap::ArgGroup::new("checkerboard_input").args(["cloud", "log"]).required(true))]
    Checkerboard {
        #[arg(long)]
        rig: PathBuf,
        /// A shot's point cloud (PCD or PLY); frames of one shot separated by commas are merged.
        #[arg(long, num_args = 1.., requires = "image")]
        cloud: Vec<String>,
        /// A shot's camera image, in the order of the clouds.
        #[arg(long, num_args = 1.., requires = "cloud")]
        image: Vec<PathBuf>,
        /// A log (MCAP, rosbag2 directory or .db3, ROS 1 bag) holding the 3D LiDAR's
        /// PointCloud2 and the camera's frames on the rig's topics; the shots are taken at --at.
        #[arg(long, requires = "at", conflicts_with_all = ["cloud", "image"])]
        log: Option<PathBuf>,
        /// With --log: the shots' times, seconds, comma-separated: header stamps on the log's
        /// clock, or, below the log's start, seconds from its start. Each shot takes the cloud
        /// and the frame nearest its time (within 1 s).
        #[arg(long, value_delimiter = ',', num_args = 1.., requires = "log")]
        at: Vec<f64>,
        /// Use only the first S seconds of each shot's cloud (per-point time needed; at most
        /// 3600). With --log: merge every cloud stamped from the shot's time to S seconds
        /// after it (an Avia's one message holds too few points).
        #[arg(long, value_parser = positive_up_to(MAX_SIM_SECONDS))]
        window: Option<f64>,
        /// Where the LiDAR's 3D corners come from: the pattern fitted to all board points
        /// (`fitted`, the default), the detected corners lifted one by one (`lifted`, the
        /// paper's way), or the board's pose from its panel's outline in the rings (`panel`,
        /// the default for a vlp-16, whose rings cannot resolve the squares).
        #[arg(long, value_enum)]
        lidar_corners: Option<lidarcam::calib::checkerboard::LidarCorners>,
        /// The calibrated rig to write (default: calibrated-rig.toml beside the first cloud);
        /// the coloured cloud goes beside it.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Camera intrinsics (Zhang's method with distortion) from several checkerboard images.
    Intrinsics {
        #[arg(long, num_args = 1.., required = true)]
        images: Vec<PathBuf>,
        /// Inner corners, COLSxROWS as OpenCV counts them (a board of 10x7 squares is 9x6).
        /// Each count from 2 to 64.
        #[arg(long, value_parser = board_size, default_value = "9x6")]
        board: (usize, usize),
        /// Square size, metres (at most 10).
        #[arg(long, default_value_t = 0.05, value_parser = positive_up_to(10.0))]
        square: f64,
        /// The lens model to fit: plumb_bob (k1 k2 p1 p2, as OpenCV's default),
        /// rational_polynomial (8 coefficients) or equidistant (fisheye k1-k4).
        #[arg(long, value_parser = lens_model, default_value = "plumb_bob")]
        model: lidarcam::camera::LensModel,
        /// The ROS camera_info YAML to write (default: camera_info.yaml beside the first
        /// image used).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Each 2D LiDAR to the camera with a V-shaped board, from a session directory or a log.
    #[command(group = clap::ArgGroup::new("vboard_input").args(["data", "log"]).required(true))]
    Vboard {
        #[arg(long)]
        rig: PathBuf,
        /// The session directory (see `sim vboard --out`).
        #[arg(long)]
        data: Option<PathBuf>,
        /// A log recorded while moving the board (MCAP or ROS 1 bag; see `sim vboard --log`):
        /// one pose per interval where every LiDAR sees the board still for a second or more.
        #[arg(long)]
        log: Option<PathBuf>,
        /// With --log: also write the poses taken, in the session layout.
        #[arg(long, requires = "log")]
        save_session: Option<PathBuf>,
        /// With --log: scans per LiDAR taken from each still interval (at most; 1 to 1000).
        #[arg(long, default_value_t = 30, requires = "log", value_parser = count_in(1usize, MAX_SCANS))]
        scans: usize,
        /// The calibrated rig to write; camera_info, static transforms and overlays go beside it.
        /// Default: DATA/calibrated-rig.toml; with --log, SAVE_SESSION/calibrated-rig.toml, else
        /// calibrated-rig.toml beside the log.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

fn parse_model(s: &str) -> Result<LidarModel, String> {
    match s.to_ascii_lowercase().as_str() {
        "a1" => Ok(LidarModel::A1),
        "a2" => Ok(LidarModel::A2),
        "a3" => Ok(LidarModel::A3),
        "s1" => Ok(LidarModel::S1),
        other => Err(format!(
            "unknown model `{other}`: expected a1, a2, a3 or s1"
        )),
    }
}

fn print_json(value: &serde_json::Value) -> Result<()> {
    let mut out = std::io::stdout().lock();
    writeln!(out, "{}", serde_json::to_string_pretty(value)?)?;
    Ok(())
}

fn run() -> Result<()> {
    // A file-size limit (`ulimit -f`) should fail a write, as a full disk does, not kill the
    // process with SIGXFSZ: the recorder then stops cleanly and keeps what it wrote.
    // SAFETY: setting a signal's disposition to ignore has no preconditions.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
    let cli = Cli::parse();
    match cli.command {
        Command::Lidar { what } => cli::lidar::run(what)?,
        Command::Kobuki { what } => cli::kobuki::run(what)?,
        Command::Run(args) => cli::run::run_cmd(args)?,
        Command::Map(args) => cli::map::run(args)?,
        Command::Record {
            rig,
            out,
            duration,
            lidar,
            mode,
            capture_dir,
            json,
        } => cli::log::run_record(rig, out, duration, lidar, mode, capture_dir, json)?,
        Command::Log { what } => cli::log::run(what)?,
        Command::Rig { what } => cli::rig::run(what)?,
        Command::Contour { what } => cli::contour::run(what)?,
        Command::Compare {
            seed,
            lidar3d,
            camera_model,
            out,
            json,
            camera,
        } => cli::checkerboard::run_compare(
            seed,
            &lidarcam::compare::CompareOptions {
                lidar3d,
                lens: camera_model,
                camera: camera.profile,
            },
            out,
            json,
        )?,
        Command::Sim {
            what:
                SimCommand::Intrinsics {
                    views,
                    seed,
                    out,
                    glare,
                    jpeg_quality,
                    hands,
                    camera_model,
                    camera,
                },
        } => cli::checkerboard::run_sim_intrinsics(
            views,
            seed,
            out,
            lidarcam::sim::checkerboard::PhotoOptions {
                glare,
                jpeg_quality,
                hands,
                camera: camera.profile,
            },
            camera_model,
        )?,
        Command::Calibrate {
            what:
                CalibrateCommand::Checkerboard {
                    rig,
                    cloud,
                    image,
                    log,
                    at,
                    window,
                    lidar_corners,
                    out,
                    json,
                },
        } => cli::checkerboard::run_calibrate_checkerboard(
            rig,
            match log {
                Some(log) => cli::checkerboard::ShotInput::Log { log, at },
                None => cli::checkerboard::ShotInput::Files {
                    clouds: cloud,
                    images: image,
                },
            },
            window,
            lidar_corners,
            out,
            json,
        )?,
        Command::Calibrate {
            what:
                CalibrateCommand::Intrinsics {
                    images,
                    board,
                    square,
                    model,
                    out,
                    json,
                },
        } => cli::checkerboard::run_calibrate_intrinsics(images, board, square, model, out, json)?,
        Command::Demo {
            out,
            seed,
            poses,
            drive_seconds,
            json,
            camera,
        } => {
            let start = Instant::now();
            let mut rig = default_rig();
            rig.set_tone_curve(camera.profile.tone_curve());
            let mut cfg = VBoardSessionConfig::new(poses, seed);
            cfg.seed = seed;
            cfg.camera_profile = camera.profile;
            let sim = simulate_vboard_session(&rig, &cfg).context("simulating the session")?;
            let session_dir = out.join("session");
            let session = Session::write(
                &session_dir,
                &sim.camera,
                &sim.lidars,
                &sim.poses,
                Some(&sim.truth),
            )
            .context("writing the simulated session")?;
            let calib_start = Instant::now();
            let (report, files) = calibrate_and_write(
                &session,
                &rig,
                std::path::Path::new("calib/kobuki-two-rplidar.toml"),
                &out.join("calibrated-rig.toml"),
            )
            .map_err(|e| anyhow::anyhow!(e))
            .context("calibrating")?;
            let calib_s = calib_start.elapsed().as_secs_f64();
            // Then the main job: drive the robot as built past objects, map the log.
            let map = if drive_seconds > 0.0 {
                let as_built = lidarcam::demo::as_built_rig(&rig, &sim.truth);
                let log = out.join("drive.mcap");
                let mut dcfg = lidarcam::sim::drive::DriveConfig::new(drive_seconds, seed);
                // One sample per pixel: the demo renders in seconds, the detector copes.
                dcfg.samples_per_side = 1;
                dcfg.camera_profile = camera.profile;
                lidarcam::sim::drive::simulate_drive(&as_built, &dcfg, &log)
                    .context("simulating the drive")?;
                let result = cli::map::map_log(
                    &files.rig,
                    &log,
                    None,
                    &lidarcam::map::build::MapConfig::default(),
                    !json,
                )?;
                let map_files = lidarcam::map::write::write_map_outputs(&out.join("map"), &result)
                    .context("writing the map")?;
                Some((result, map_files, log))
            } else {
                None
            };
            if json {
                let mut v = serde_json::to_value(&report)?;
                v["files"] = serde_json::to_value(&files)?;
                v["session_dir"] = serde_json::to_value(&session_dir)?;
                v["seed"] = seed.into();
                v["calibration_seconds"] = calib_s.into();
                if let Some((result, map_files, log)) = &map {
                    v["map"] = cli::map::report_json(result, map_files);
                    v["drive_log"] = serde_json::to_value(log)?;
                }
                v["total_seconds"] = start.elapsed().as_secs_f64().into();
                print_json(&v)?;
            } else {
                println!("lidarcam demo: {poses} simulated V-board poses, seed {seed}\n");
                print!("{}", summary_table(&report));
                println!();
                print!("{}", notes(&report));
                println!(
                    "\nwrote {} and {} overlays under {}; calibration took {:.2} s (detection included)",
                    files.rig.display(),
                    files.overlays.len(),
                    out.display(),
                    calib_s,
                );
                if let Some((result, map_files, log)) = &map {
                    let r = &result.report;
                    println!(
                        "\nthen drove {drive_seconds} s past {} objects ({}) and mapped {} frames ({} skipped) in {:.1} s:\n",
                        result.truth_objects.len(),
                        log.display(),
                        r.frames,
                        r.frames_skipped,
                        r.seconds
                    );
                    print!("{}", cli::map::object_table(r));
                    println!(
                        "\nwrote {} (the camera and LiDAR mounting is off by up to a degree, as on a real robot: the calibration finds the LiDARs relative to the camera, the camera's own mounting stays nominal)",
                        map_files
                            .iter()
                            .map(|f| f.display().to_string())
                            .collect::<Vec<_>>()
                            .join(", ")
                    );
                }
                println!("the whole demo took {:.1} s", start.elapsed().as_secs_f64());
            }
        }
        Command::Sim {
            what:
                SimCommand::Checkerboard {
                    lidar,
                    seed,
                    out,
                    occluded,
                    at_border,
                    duration,
                    shot,
                    camera_model,
                    panel,
                    camera,
                },
        } => {
            let mut config = if panel {
                lidarcam::sim::checkerboard::CheckerboardSimConfig::panel_session(lidar, seed)
            } else {
                lidarcam::sim::checkerboard::CheckerboardSimConfig::new(lidar, seed)
            };
            config.lens = camera_model;
            config.shot = shot;
            config.occluded = occluded;
            config.at_border = at_border;
            config.duration_s = duration;
            config.camera_profile = camera.profile;
            cli::checkerboard::run_sim_checkerboard(&config, out)?
        }
        Command::Sim {
            what:
                SimCommand::Contours {
                    count,
                    seed,
                    out,
                    camera,
                },
        } => {
            let start = Instant::now();
            let objects =
                lidarcam::sim::contours::write_contour_dataset(&out, count, seed, camera.profile)
                    .with_context(|| format!("writing {}", out.display()))?;
            let total: usize = objects.iter().map(|o| o.len()).sum();
            println!(
                "wrote {count} views with {total} objects to {} in {:.1} s",
                out.display(),
                start.elapsed().as_secs_f64()
            );
        }
        Command::Sim {
            what:
                SimCommand::Drive {
                    rig,
                    seconds,
                    out,
                    seed,
                    fps,
                    json,
                    camera,
                },
        } => {
            lidarcam::output_file::refuse_overlap(
                &[&rig],
                &[lidarcam::output_file::Output::File(&out)],
            )?;
            let rig_file = Rig::load(&rig)?;
            let mut cfg = lidarcam::sim::drive::DriveConfig::new(seconds, seed);
            cfg.camera_fps = fps;
            cfg.camera_profile = camera.profile;
            let start = Instant::now();
            let report = lidarcam::sim::drive::simulate_drive(&rig_file, &cfg, &out)?;
            if json {
                let mut v = serde_json::to_value(&report)?;
                v["out"] = serde_json::to_value(&out)?;
                v["elapsed_seconds"] = start.elapsed().as_secs_f64().into();
                print_json(&v)?;
            } else {
                println!(
                    "wrote {} ({:.1} s, {:.1} m driven, {} objects): {} images, {} odometry messages, scans {}",
                    out.display(),
                    report.seconds,
                    report.path_length_m,
                    report.objects.len(),
                    report.images,
                    report.odometry,
                    report
                        .scans
                        .iter()
                        .map(|(n, c)| format!("{n} {c}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
        }
        Command::Sim {
            what:
                SimCommand::Vboard {
                    rig,
                    poses,
                    seed,
                    out,
                    scans,
                    lidar_model,
                    noise,
                    exact_mounting,
                    as_built_rig,
                    log,
                    fps,
                    camera,
                    json,
                },
        } => {
            {
                use lidarcam::output_file::Output;
                let mut outputs = Vec::new();
                outputs.extend(out.as_deref().map(Output::Dir));
                outputs.extend(log.as_deref().map(Output::File));
                outputs.extend(as_built_rig.as_deref().map(Output::File));
                lidarcam::output_file::refuse_overlap(&[&rig], &outputs)?;
            }
            if poses * scans > MAX_SESSION_SCANS {
                bail!(
                    "--poses {poses} x --scans {scans} is {} scans per LiDAR; at most {MAX_SESSION_SCANS}",
                    poses * scans
                );
            }
            let rig_file = Rig::load(&rig)?;
            let mut cfg = VBoardSessionConfig::new(poses, seed);
            cfg.scans_per_pose = scans;
            cfg.lidar_model = lidar_model;
            cfg.lidar_noise = noise;
            cfg.perturb_mounting = !exact_mounting;
            cfg.camera_profile = camera.profile;
            if poses == 0 {
                bail!("--poses must be at least 1");
            }
            if let Some(log) = &log {
                let mut log_cfg = lidarcam::sim::vboard_log::VBoardLogConfig::new(poses, seed);
                log_cfg.session = cfg.clone();
                cli::vboard_log::run_sim(&rig_file, log_cfg, fps, log, json)?;
            }
            let Some(out) = out else {
                return Ok(());
            };
            let sim = simulate_vboard_session(&rig_file, &cfg).context("simulating the session")?;
            Session::write(&out, &sim.camera, &sim.lidars, &sim.poses, Some(&sim.truth))
                .context("writing the session")?;
            if let Some(path) = &as_built_rig {
                lidarcam::demo::as_built_rig(&rig_file, &sim.truth)
                    .save(
                        path,
                        &format!(
                            "The robot as simulated in {} (seed {seed}): the true mounting.",
                            out.display()
                        ),
                    )
                    .context("writing the as-built rig")?;
            }
            println!(
                "wrote {} poses to {} (truth in {})",
                poses,
                out.display(),
                out.join(lidarcam::session::TRUTH).display()
            );
        }
        Command::Calibrate {
            what:
                CalibrateCommand::Vboard {
                    rig,
                    data,
                    log,
                    save_session,
                    scans,
                    out,
                    json,
                },
        } => {
            let Some(data) = data else {
                let log = log.expect("clap requires --data or --log");
                return cli::vboard_log::run_calibrate(
                    &rig,
                    &log,
                    save_session.as_deref(),
                    out,
                    scans,
                    json,
                );
            };
            let rig_file = Rig::load(&rig)?;
            let out = out.unwrap_or_else(|| data.join("calibrated-rig.toml"));
            // Before any work: no output may be (or hold) the rig or a file the session
            // reads (a previous run's outputs in the folder are replaced).
            let session = Session::open(&data)?;
            let session_files = session.input_files();
            let mut inputs: Vec<&std::path::Path> = vec![&rig];
            inputs.extend(session_files.iter().map(PathBuf::as_path));
            lidarcam::demo::refuse_calibration_overlap(&inputs, &rig_file, &out)?;
            let (report, files) = calibrate_and_write(&session, &rig_file, &rig, &out)
                .map_err(|e| anyhow::anyhow!(e))?;
            if json {
                let mut v = serde_json::to_value(&report)?;
                v["files"] = serde_json::to_value(&files)?;
                print_json(&v)?;
            } else {
                print!("{}", summary_table(&report));
                println!();
                print!("{}", notes(&report));
                println!("\nwrote {}", files.rig.display());
                if let Some(c) = &files.camera_info {
                    println!("wrote {}", c.display());
                }
                match (&files.camchain, &files.camchain_skipped) {
                    (Some(c), _) => println!("wrote {}", c.display()),
                    (None, Some(why)) => println!("no Kalibr camchain: {why}"),
                    (None, None) => {}
                }
                println!("wrote {}", files.static_transforms.display());
                println!(
                    "wrote {} overlays in {}",
                    files.overlays.len(),
                    out.parent().unwrap_or(&out).join("overlays").display()
                );
            }
            if !report.failed.is_empty() {
                bail!("{} LiDAR(s) could not be calibrated", report.failed.len());
            }
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    // Die quietly on a closed pipe (`lidarcam ... | head`) as Unix tools do; Rust's default
    // of ignoring SIGPIPE turns every later `println!` into a panic.
    // SAFETY: setting a signal's disposition to the default before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            if e.chain().any(|c| {
                c.downcast_ref::<std::io::Error>()
                    .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            }) {
                return ExitCode::SUCCESS;
            }
            // Each cause once, though many errors embed their source's text and return it too.
            eprintln!("error: {}", lidarcam::error_chain::render_chain(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}
