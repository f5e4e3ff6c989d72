//! A world of emulators for `lidarcam run --emulate`: the base and every LiDAR of the rig on
//! pseudo-terminals, the camera rendered by the simulator, all seeing one simulated world (the
//! drive scene of `sim drive`) from the robot's true path, which the base emulator drives as
//! the run commands it.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::devices::kobuki_emulator::{
    self, KobukiEmulatorConfig, KobukiEmulatorHandle, KobukiEmulatorStats,
};
use crate::devices::pty::Faults;
use crate::devices::rplidar_emulator::{
    self, EmulatorConfig, EmulatorHandle, EmulatorStats, Mount,
};
use crate::live::camera::{CameraSource, SimulatedCamera};
use crate::rig::{BaseSpec, Rig};
use crate::sim::camera::RenderOptions;
use crate::sim::drive::{DRIVE_START, SimObject, Trajectory, drive_scene, exactly_calibrated_rig};
use crate::sim::live::RobotTrack;

/// How to emulate.
#[derive(Debug, Clone)]
pub struct EmulateOptions {
    pub seed: u64,
    /// The planned drive's length in seconds: objects stand along this much of the path.
    pub seconds: f64,
    pub speed_m_s: f64,
    pub camera_fps: f64,
    /// Anti-aliasing of the rendered camera (samples per pixel side).
    pub samples_per_side: usize,
    /// Faults of one LiDAR (by name), and of the base.
    pub lidar_faults: Vec<(String, Faults)>,
    pub base_faults: Faults,
    /// Where the pseudo-terminal links go (a fresh temporary folder by default).
    pub link_dir: Option<PathBuf>,
}

impl EmulateOptions {
    pub fn new(seed: u64, seconds: f64) -> Self {
        EmulateOptions {
            seed,
            seconds,
            speed_m_s: 0.25,
            camera_fps: 2.0,
            samples_per_side: 1,
            lidar_faults: Vec::new(),
            base_faults: Faults::default(),
            link_dir: None,
        }
    }
}

/// The running emulators and what they know.
pub struct EmulatedWorld {
    /// The rig as the run should use it: ports pointing at the emulators, calibrated exactly
    /// (the emulated sensors stand where the rig says).
    pub rig: Rig,
    pub track: RobotTrack,
    /// Host time at the track's epoch.
    pub unix_at_epoch: f64,
    pub objects: Vec<SimObject>,
    trajectory: Arc<Trajectory>,
    seconds: f64,
    camera: Option<SimulatedCamera>,
    base: KobukiEmulatorHandle,
    lidars: Vec<(String, EmulatorHandle)>,
    link_dir: PathBuf,
    own_dir: bool,
}

/// What the emulators did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EmulatedStats {
    pub base: KobukiEmulatorStats,
    pub lidars: Vec<(String, EmulatorStats)>,
}

impl EmulatedWorld {
    pub fn start(rig: &Rig, options: &EmulateOptions) -> std::io::Result<EmulatedWorld> {
        let (link_dir, own_dir) = match &options.link_dir {
            Some(d) => (d.clone(), false),
            None => (
                std::env::temp_dir().join(format!("lidarcam-emulate-{}", std::process::id())),
                true,
            ),
        };
        std::fs::create_dir_all(&link_dir)?;
        let trajectory = Arc::new(Trajectory::new(
            options.seconds + 2.0,
            options.speed_m_s,
            DRIVE_START,
        ));
        let (scene, objects) = drive_scene(options.seed, &trajectory, options.seconds);
        let scene = Arc::new(scene);
        let track = RobotTrack::new(DRIVE_START);
        let unix_at_epoch = crate::devices::now_s() - track.now_s();
        let mut out = exactly_calibrated_rig(rig);
        let base_spec = out.base.clone().unwrap_or(BaseSpec {
            wheel_base_m: 0.230,
            ticks_per_metre: 11724.41658,
            port: None,
            heading: None,
            latency_s: None,
            odom_topic: None,
            max_linear_m_s: None,
            max_angular_rad_s: None,
        });
        let base_link = link_dir.join("base");
        let mut kc = KobukiEmulatorConfig::new(&base_link);
        kc.wheels.wheel_base_m = base_spec.wheel_base_m;
        kc.wheels.ticks_per_metre = base_spec.ticks_per_metre;
        kc.limits = crate::kobuki::VelocityLimits::from_base(&base_spec);
        kc.seed = options.seed;
        kc.faults = options.base_faults.clone();
        kc.track = Some(track.clone());
        let base = kobuki_emulator::spawn(kc)?;
        out.base = Some(BaseSpec {
            port: Some(base_link.display().to_string()),
            ..base_spec
        });
        let mut lidars = Vec::new();
        for (i, l) in out.lidars.iter_mut().enumerate() {
            let link = link_dir.join(&l.name);
            let mut c = EmulatorConfig::new(&link, l.model);
            c.serial[5] = i as u8;
            c.scene = (*scene).clone();
            c.seed = options.seed * 100 + i as u64;
            c.mount = Some(Mount {
                track: track.clone(),
                base_from_lidar: l.base_from_lidar(),
            });
            if let Some((_, f)) = options.lidar_faults.iter().find(|(n, _)| *n == l.name) {
                c.faults = f.clone();
            }
            lidars.push((l.name.clone(), rplidar_emulator::spawn(c)?));
            l.port = Some(link.display().to_string());
            // Whatever serial the rig names, the emulator is the device now.
            l.serial = None;
        }
        let camera = out.cameras.first().and_then(|c| {
            Some(SimulatedCamera {
                scene: scene.clone(),
                track: track.clone(),
                unix_at_epoch,
                camera: c.model()?,
                base_from_camera: c.base_from_camera(),
                fps: options.camera_fps,
                options: RenderOptions {
                    samples_per_side: options.samples_per_side,
                    // A real camera's frames: the sRGB curve, auto exposure, JPEG.
                    profile: crate::sim::camera::CameraProfile::Realistic,
                    ..RenderOptions::default()
                },
                seed: options.seed,
            })
        });
        Ok(EmulatedWorld {
            rig: out,
            track,
            unix_at_epoch,
            objects,
            trajectory,
            seconds: options.seconds,
            camera,
            base,
            lidars,
            link_dir,
            own_dir,
        })
    }

    /// The first camera, rendered by the simulator.
    pub fn camera_source(&self) -> Option<CameraSource> {
        self.camera
            .clone()
            .map(|c| CameraSource::Simulated(Box::new(c)))
    }

    /// The planned drive: the weave that the objects line, then a stop.
    pub fn drive_plan(&self) -> Box<dyn Fn(f64) -> (f64, f64) + Send> {
        let trajectory = self.trajectory.clone();
        let seconds = self.seconds;
        Box::new(move |t| {
            if t < seconds {
                trajectory.velocity(t)
            } else {
                (0.0, 0.0)
            }
        })
    }

    /// The `/sim/truth` record of the world, as `sim drive` writes it.
    pub fn truth_json(&self) -> serde_json::Value {
        serde_json::json!({
            "seed": 0,
            "objects": self.objects,
            "start_pose": {"x": DRIVE_START.0, "y": DRIVE_START.1, "yaw": DRIVE_START.2},
            "frame": "odom (the world: the robot starts at start_pose)",
        })
    }

    pub fn link_dir(&self) -> &Path {
        &self.link_dir
    }

    /// What the emulators have done so far, while they go on running.
    pub fn stats(&self) -> EmulatedStats {
        EmulatedStats {
            base: self.base.stats(),
            lidars: self
                .lidars
                .iter()
                .map(|(n, h)| (n.clone(), h.stats()))
                .collect(),
        }
    }

    /// Stops every emulator and removes the links.
    pub fn stop(self) -> EmulatedStats {
        let lidars = self
            .lidars
            .into_iter()
            .map(|(n, h)| (n, h.stop()))
            .collect();
        let base = self.base.stop();
        if self.own_dir {
            let _ = std::fs::remove_dir_all(&self.link_dir);
        }
        EmulatedStats { base, lidars }
    }
}
