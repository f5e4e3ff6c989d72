//! Where a live run's camera frames come from: a folder of images played at the camera's rate
//! (optionally looped), or the simulator rendering the emulated world from the robot's true
//! pose. V4L2 devices are not built in yet (see the README).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::camera::PinholeCamera;
use crate::geometry::Pose3;
use crate::log::msgs::{CompressedImageMsg, Header, Time};
use crate::sim::Scene;
use crate::sim::camera::{RenderOptions, render};
use crate::sim::live::RobotTrack;

/// The simulator as a camera on the emulated robot.
#[derive(Clone)]
pub struct SimulatedCamera {
    pub scene: Arc<Scene>,
    pub track: RobotTrack,
    /// Host time (seconds since the Unix epoch) at the track's epoch.
    pub unix_at_epoch: f64,
    pub camera: PinholeCamera,
    pub base_from_camera: Pose3,
    pub fps: f64,
    pub options: RenderOptions,
    pub seed: u64,
}

/// A camera's frames.
#[derive(Clone)]
pub enum CameraSource {
    /// Images of a folder in name order (PNG or JPEG, sent as they are), at `fps`, time-stamped
    /// when read less `latency_s`; `looped` plays them again and again.
    Folder {
        dir: PathBuf,
        files: Vec<PathBuf>,
        fps: f64,
        looped: bool,
        latency_s: f64,
    },
    Simulated(Box<SimulatedCamera>),
    /// A V4L2 device delivering Motion-JPEG (built with `--features v4l2`).
    #[cfg(feature = "v4l2")]
    V4l2 {
        device: String,
        width: u32,
        height: u32,
        fps: f64,
        latency_s: f64,
    },
}

/// Images of a folder, in name order.
pub fn folder_images(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|x| x.to_str())
                .is_some_and(|x| matches!(x.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .collect();
    files.sort();
    Ok(files)
}

/// An image file's bytes and its `CompressedImage` format.
fn read_image(f: &Path) -> Result<(String, Vec<u8>), String> {
    let data = std::fs::read(f).map_err(|e| format!("cannot read {}: {e}", f.display()))?;
    let png = f
        .extension()
        .and_then(|x| x.to_str())
        .is_some_and(|x| x.eq_ignore_ascii_case("png"));
    Ok((if png { "png" } else { "jpeg" }.to_string(), data))
}

impl CameraSource {
    /// The rig's `source`: an image folder, or a V4L2 device when built with the `v4l2`
    /// feature (refused with a clear message otherwise). `latency_s`: the rig's, if it says.
    pub fn from_rig_source(
        source: &str,
        fps: f64,
        latency_s: Option<f64>,
    ) -> Result<CameraSource, String> {
        let path = Path::new(source);
        if path.is_dir() {
            let files = folder_images(path).map_err(|e| format!("{source}: {e}"))?;
            if files.is_empty() {
                return Err(format!("{source}: no PNG or JPEG images in the folder"));
            }
            return Ok(CameraSource::Folder {
                dir: path.to_path_buf(),
                files,
                fps,
                looped: false,
                latency_s: latency_s.unwrap_or(0.0),
            });
        }
        if source.starts_with("/dev/video") {
            #[cfg(feature = "v4l2")]
            return Ok(CameraSource::V4l2 {
                device: source.to_string(),
                width: 640,
                height: 480,
                fps,
                // A UVC camera's frame leaves the sensor about a frame period before it is
                // readable.
                latency_s: latency_s.unwrap_or(1.0 / fps.max(1.0)),
            });
            #[cfg(not(feature = "v4l2"))]
            return Err(format!(
                "source `{source}` is a V4L2 device, and V4L2 capture is not built into this binary (build with `--features v4l2`); or record from an image folder"
            ));
        }
        Err(format!(
            "source `{source}` is neither an image folder nor a V4L2 device"
        ))
    }

    pub fn describe(&self) -> String {
        match self {
            CameraSource::Folder { dir, .. } => dir.display().to_string(),
            CameraSource::Simulated(_) => "simulator".into(),
            #[cfg(feature = "v4l2")]
            CameraSource::V4l2 { device, .. } => device.clone(),
        }
    }

    /// Sends frames until `stop` (or the folder's end, unless looped). `send` returns false
    /// when nobody takes frames any more.
    pub fn run(
        &self,
        frame_id: &str,
        stop: &AtomicBool,
        send: &dyn Fn(f64, CompressedImageMsg) -> bool,
        note: &dyn Fn(String),
    ) {
        match self {
            CameraSource::Folder {
                files,
                fps,
                looped,
                latency_s,
                ..
            } => {
                let period = Duration::from_secs_f64(1.0 / fps.max(0.1));
                let mut next = Instant::now();
                // A looped folder is read once and played from memory, so an hour-long run
                // reads the disk once.
                let mut frames: Vec<(String, Vec<u8>)> = Vec::new();
                if *looped {
                    for f in files {
                        match read_image(f) {
                            Ok(frame) => frames.push(frame),
                            Err(e) => note(e),
                        }
                    }
                }
                let mut k = 0usize;
                while !stop.load(Ordering::SeqCst) {
                    let (format, data) = if *looped {
                        if frames.is_empty() {
                            return;
                        }
                        let f = &frames[k % frames.len()];
                        (f.0.clone(), f.1.clone())
                    } else {
                        // Played once, read as it goes.
                        let Some(f) = files.get(k) else { return };
                        match read_image(f) {
                            Ok(frame) => frame,
                            Err(e) => {
                                note(e);
                                k += 1;
                                continue;
                            }
                        }
                    };
                    k += 1;
                    let now = Instant::now();
                    if next > now {
                        std::thread::sleep(next - now);
                    }
                    next += period;
                    let stamp = crate::devices::now_s() - latency_s;
                    let msg = CompressedImageMsg {
                        header: Header {
                            stamp: Time::from_secs_f64(stamp),
                            frame_id: frame_id.to_string(),
                        },
                        format,
                        data,
                    };
                    if !send(stamp, msg) {
                        return;
                    }
                }
            }
            #[cfg(feature = "v4l2")]
            CameraSource::V4l2 {
                device,
                width,
                height,
                fps: _,
                latency_s,
            } => {
                if let Err(e) =
                    v4l2_capture(device, *width, *height, *latency_s, frame_id, stop, send)
                {
                    note(format!("{device}: {e}"));
                }
            }
            CameraSource::Simulated(sim) => {
                let mut rng = ChaCha8Rng::seed_from_u64(sim.seed);
                let period = 1.0 / sim.fps.max(0.1);
                let mut next = sim.track.now_s();
                while !stop.load(Ordering::SeqCst) {
                    let now = sim.track.now_s();
                    if now < next {
                        std::thread::sleep(Duration::from_secs_f64((next - now).min(0.05)));
                        continue;
                    }
                    // Skip frames a slow renderer missed, keeping the rate's grid.
                    while next + period <= now {
                        next += period;
                    }
                    let t = next;
                    next += period;
                    let world_from_camera = sim.track.world_from_base(t) * sim.base_from_camera;
                    let image = render(
                        &sim.scene,
                        &sim.camera,
                        &world_from_camera,
                        &sim.options,
                        &mut rng,
                    );
                    let stamp = sim.unix_at_epoch + t;
                    // As the camera's driver sends it: JPEG from the realistic camera.
                    let msg = match sim.options.profile.frame_msg(&image, stamp, frame_id) {
                        Ok(msg) => msg,
                        Err(e) => {
                            note(format!("encoding a frame: {e}"));
                            continue;
                        }
                    };
                    if !send(stamp, msg) {
                        return;
                    }
                }
            }
        }
    }
}

/// Motion-JPEG frames of a V4L2 device, sent as they are (no decoding), stamped when dequeued
/// less the latency.
#[cfg(feature = "v4l2")]
fn v4l2_capture(
    device: &str,
    width: u32,
    height: u32,
    latency_s: f64,
    frame_id: &str,
    stop: &AtomicBool,
    send: &dyn Fn(f64, CompressedImageMsg) -> bool,
) -> std::io::Result<()> {
    use v4l::buffer::Type;
    use v4l::io::traits::CaptureStream;
    use v4l::video::Capture;
    let dev = v4l::Device::with_path(device)?;
    let mut fmt = dev.format()?;
    fmt.width = width;
    fmt.height = height;
    fmt.fourcc = v4l::FourCC::new(b"MJPG");
    let fmt = dev.set_format(&fmt)?;
    if fmt.fourcc != v4l::FourCC::new(b"MJPG") {
        return Err(std::io::Error::other(format!(
            "the device offers no Motion-JPEG at {width}x{height} (it chose {})",
            fmt.fourcc
        )));
    }
    let mut stream = v4l::io::mmap::Stream::with_buffers(&dev, Type::VideoCapture, 4)?;
    while !stop.load(Ordering::SeqCst) {
        let (buf, meta) = stream.next()?;
        let data = buf[..(meta.bytesused as usize).min(buf.len())].to_vec();
        let stamp = crate::devices::now_s() - latency_s;
        let msg = CompressedImageMsg {
            header: Header {
                stamp: Time::from_secs_f64(stamp),
                frame_id: frame_id.to_string(),
            },
            format: "jpeg".into(),
            data,
        };
        if !send(stamp, msg) {
            break;
        }
    }
    Ok(())
}
