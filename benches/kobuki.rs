//! Odometry accuracy against the Kobuki emulator's true path: a 20 m path (straights, arcs
//! both ways, spins, a reverse) driven through the driver over a pseudo-terminal, for several
//! seeds, with the gyro heading (kobuki_node's default) and with the encoders' heading, without
//! slip and with 2% slip. Position error as a share of the distance travelled, heading error
//! in degrees, at the end of the path. Also the frame decoder's throughput.
//!
//! `cargo bench --bench kobuki` runs 5 seeds; without `--bench` (a smoke run), one.

use std::time::{Duration, Instant};

use lidarcam::devices::kobuki::{Kobuki, KobukiConfig};
use lidarcam::devices::kobuki_emulator::{self, KobukiEmulatorConfig};
use lidarcam::kobuki::HeadingSource;
use lidarcam::kobuki::protocol::{
    BasicSensorData, Feedback, FrameDecoder, InertialData, encode_feedback,
};

const PATH: [(f64, f64, f64); 8] = [
    (0.5, 0.0, 8.0),
    (0.4, 0.5, 6.0),
    (0.0, 1.0, 3.0),
    (0.5, -0.3, 8.0),
    (-0.3, 0.0, 5.0),
    (0.45, 0.2, 10.0),
    (0.0, -1.2, 2.0),
    (0.5, 0.0, 9.0),
];

fn wrap_pi(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// (position error / distance, heading error in degrees, distance).
fn drive_once(seed: u64, heading: HeadingSource, slip: f64) -> (f64, f64, f64) {
    let link = std::env::temp_dir().join(format!(
        "lidarcam-bench-kobuki-{}-{seed}",
        std::process::id()
    ));
    let mut c = KobukiEmulatorConfig::new(&link);
    c.seed = seed;
    c.time_scale = 8.0;
    c.wheels.slip = slip;
    let emu = kobuki_emulator::spawn(c).unwrap();
    let start = emu.track().latest();
    let mut config = KobukiConfig::new(link.to_str().unwrap());
    config.odometry.heading = heading;
    config.reconnect_timeout = Duration::from_secs(5);
    let mut base = Kobuki::connect(config).unwrap();
    for (v, w, seconds) in PATH {
        base.set_velocity(v, w).unwrap();
        let t0 = base.odometry().firmware_time_s;
        loop {
            let r = base.next_odometry().unwrap();
            if r.odom.firmware_time_s - t0 >= seconds {
                break;
            }
            if r.basic.timestamp_ms % 100 < 20 {
                base.set_velocity(v, w).unwrap();
            }
        }
    }
    base.set_velocity(0.0, 0.0).unwrap();
    for _ in 0..50 {
        base.next_odometry().unwrap();
    }
    let odom = base.odometry();
    let truth = emu.track().latest();
    let distance = emu.stats().true_distance_m;
    let (dx, dy) = (truth.x_m - start.x_m, truth.y_m - start.y_m);
    let (c, s) = (start.yaw_rad.cos(), start.yaw_rad.sin());
    let (tx, ty) = (c * dx + s * dy, -s * dx + c * dy);
    let position = ((odom.x_m - tx).powi(2) + (odom.y_m - ty).powi(2)).sqrt();
    let heading_error = wrap_pi(odom.yaw_rad - (truth.yaw_rad - start.yaw_rad)).to_degrees();
    (position / distance, heading_error.abs(), distance)
}

fn decoder_throughput() -> f64 {
    let frame = encode_feedback(&[
        Feedback::BasicSensor(BasicSensorData::default()),
        Feedback::Inertial(InertialData::default()),
        Feedback::Cliff([1, 2, 3]),
        Feedback::Current([1, 2]),
    ]);
    let stream: Vec<u8> = frame
        .iter()
        .copied()
        .cycle()
        .take(frame.len() * 20_000)
        .collect();
    let start = Instant::now();
    let mut payloads = Vec::new();
    let mut dec = FrameDecoder::new();
    for _ in 0..5 {
        payloads.clear();
        dec.push(&stream, &mut payloads);
    }
    let secs = start.elapsed().as_secs_f64();
    (5 * stream.len()) as f64 / secs / 1e6
}

fn main() {
    let full = std::env::args().any(|a| a == "--bench");
    let seeds: Vec<u64> = if full { (1..=5).collect() } else { vec![1] };
    println!(
        "| heading | slip | seeds | path (m) | position error, % of distance (median, max) | heading error, deg (median, max) |"
    );
    println!("|---|---|---|---|---|---|");
    for (heading, name) in [
        (HeadingSource::Gyro, "gyro"),
        (HeadingSource::Encoders, "encoders"),
    ] {
        for slip in [0.0, 0.02] {
            let mut pos = Vec::new();
            let mut head = Vec::new();
            let mut dist = 0.0;
            for &seed in &seeds {
                let (p, h, d) = drive_once(seed, heading, slip);
                pos.push(100.0 * p);
                head.push(h);
                dist = d;
            }
            pos.sort_by(f64::total_cmp);
            head.sort_by(f64::total_cmp);
            println!(
                "| {name} | {:.0}% | {} | {dist:.1} | {:.2}, {:.2} | {:.3}, {:.3} |",
                100.0 * slip,
                seeds.len(),
                pos[pos.len() / 2],
                pos[pos.len() - 1],
                head[head.len() / 2],
                head[head.len() - 1]
            );
        }
    }
    println!();
    println!(
        "frame decoder: {:.0} MB/s (the base sends 3.5 KB/s)",
        decoder_throughput()
    );
}
