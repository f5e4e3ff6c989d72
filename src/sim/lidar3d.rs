//! 3D LiDAR simulation: a Livox-Avia-like rosette and spinning multi-beam patterns, with
//! intensity from the surface reflectivity, range and angle noise, a beam footprint that blurs
//! reflectivity edges, and dropouts on dark surfaces.
//!
//! Figures (public datasheets): Avia 240 000 points/s over 70.4 x 77.2 degrees, six lasers,
//! range precision 2 cm (1 sigma), blind zone 1 m, beam divergence 0.28 x 0.03 degrees;
//! spinning LiDARs as [`crate::lidar3d::FiringPattern`] gives them (the VLP-16, VLP-32C and
//! OS1-64 beam tables and firing times; the generic 32 and 128 beams spread evenly over
//! -25..+15 degrees at 0.2 degrees), range precision 1.5 cm. Intensity is a 0-255 reflectivity as Livox reports it (diffuse
//! targets 0-150).
//!
//! Not for: 2D LiDARs (see [`crate::sim::lidar`]).

use nalgebra::{Point3, Rotation3, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use crate::geometry::Pose3;
use crate::lidar3d::{FiringPattern, Lidar3dModel};
use crate::pointcloud::PointCloud;
use crate::sim::Scene;

/// Angles of one shot in the LiDAR frame, and its time.
#[derive(Debug, Clone, Copy)]
struct Shot {
    azimuth: f64,
    elevation: f64,
    time: f64,
    ring: u16,
}

/// Rosette of one Avia laser: two counter-rotating prisms, each deflecting by half the
/// field's radius, so the track covers the whole disc and never repeats (incommensurate
/// rates). Half-fields 35.2 (azimuth) and 38.6 (elevation) degrees.
fn avia_shots(duration_s: f64, rng: &mut impl Rng) -> Vec<Shot> {
    const LASERS: usize = 6;
    const RATE_PER_LASER: f64 = 40_000.0;
    let (f1, f2) = (97.0 * std::f64::consts::SQRT_2, -61.0 * 1.618_033_988_75);
    let (rx, ry) = (35.2f64.to_radians(), 38.6f64.to_radians());
    let start: f64 = rng.random_range(0.0..1.0);
    let n = (duration_s * RATE_PER_LASER) as usize;
    let mut shots = Vec::with_capacity(n * LASERS);
    for k in 0..n {
        let t = k as f64 / RATE_PER_LASER;
        for laser in 0..LASERS {
            let phase = std::f64::consts::TAU * laser as f64 / LASERS as f64;
            let a1 = std::f64::consts::TAU * f1 * (t + start) + phase;
            let a2 = std::f64::consts::TAU * f2 * (t + start) - 0.5 * phase;
            let x = 0.5 * (a1.cos() + a2.cos());
            let y = 0.5 * (a1.sin() + a2.sin());
            shots.push(Shot {
                azimuth: rx * x,
                elevation: ry * y,
                time: t + laser as f64 * 1e-6,
                ring: laser as u16,
            });
        }
    }
    shots
}

/// A spinning LiDAR as it fires ([`FiringPattern`]): each column's lasers at their own times,
/// so at their own azimuths as the head turns (clockwise seen from above, as Velodyne and
/// Ouster heads turn); every revolution starts at a random sub-column phase, as real firings
/// drift against the encoder, so merged revolutions fill in azimuth but never in elevation.
fn spinning_shots(firing: &FiringPattern, duration_s: f64, rng: &mut impl Rng) -> Vec<Shot> {
    let columns = firing.columns();
    let step = firing.azimuth_step();
    let omega = std::f64::consts::TAU * firing.rate_hz;
    let rings = firing.rings();
    let elevations: Vec<f64> = firing
        .elevations_deg
        .iter()
        .map(|e| e.to_radians())
        .collect();
    let offsets: Vec<f64> = (0..elevations.len())
        .map(|l| firing.firing_offset_s(l))
        .collect();
    let revolutions = (duration_s * firing.rate_hz).round().max(1.0) as usize;
    let mut shots = Vec::with_capacity(revolutions * columns * elevations.len());
    for rev in 0..revolutions {
        let phase: f64 = rng.random_range(0.0..step);
        let rev_start = rev as f64 / firing.rate_hz;
        for c in 0..columns {
            let column_time = c as f64 * firing.cycle_s;
            for (laser, (&elevation, &offset)) in elevations.iter().zip(&offsets).enumerate() {
                let t = column_time + offset;
                shots.push(Shot {
                    azimuth: std::f64::consts::PI - phase - omega * t,
                    elevation,
                    time: rev_start + t,
                    ring: rings[laser],
                });
            }
        }
    }
    shots
}

/// One return: point, intensity, time, ring.
type Return = (Point3<f64>, f32, f64, u16);

fn direction(azimuth: f64, elevation: f64) -> Vector3<f64> {
    Vector3::new(
        elevation.cos() * azimuth.cos(),
        elevation.cos() * azimuth.sin(),
        elevation.sin(),
    )
}

/// Simulates `duration_s` of a LiDAR at `world_from_lidar` in the scene. Points are in the
/// LiDAR frame, with intensity (0-255), time from the start (seconds) and ring (laser
/// index for the Avia).
pub fn simulate_cloud(
    scene: &Scene,
    world_from_lidar: &Pose3,
    model: Lidar3dModel,
    duration_s: f64,
    rng: &mut impl Rng,
) -> PointCloud {
    let (shots, range_sigma, min_range, footprint) = match model.firing() {
        None => (
            avia_shots(duration_s, rng),
            0.02,
            1.0,
            [0.14f64.to_radians(), 0.015f64.to_radians()],
        ),
        Some(firing) => (
            spinning_shots(&firing, duration_s, rng),
            firing.range_sigma_m,
            firing.min_range_m,
            [0.09f64.to_radians(), 0.09f64.to_radians()],
        ),
    };
    let angle_sigma = 0.01f64.to_radians();
    let origin: Point3<f64> = world_from_lidar.translation.vector.into();
    let rotation = world_from_lidar.rotation;
    // Deterministic in parallel: one seed per block of shots.
    const BLOCK: usize = 4096;
    let seeds: Vec<u64> = (0..shots.len().div_ceil(BLOCK))
        .map(|_| rng.random())
        .collect();
    let results: Vec<Vec<Return>> = shots
        .par_chunks(BLOCK)
        .zip(seeds.par_iter())
        .map(|(block, &seed)| {
            use rand::SeedableRng;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let unit = Normal::new(0.0, 1.0).expect("unit normal");
            let mut out = Vec::with_capacity(block.len());
            for shot in block {
                let az = shot.azimuth + angle_sigma * unit.sample(&mut rng);
                let el = shot.elevation + angle_sigma * unit.sample(&mut rng);
                let dir = direction(shot.azimuth, shot.elevation);
                let Some(hit) = scene.cast(&origin, &(rotation * dir)) else {
                    continue;
                };
                if hit.distance < min_range {
                    continue;
                }
                // The footprint: reflectivity averaged over the beam's ellipse (centre and
                // four points on its rim), which blurs a black-white edge over ~the beam width.
                let mut refl = 0.0;
                let mut samples = 0.0;
                for (da, de) in [(0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)] {
                    let d = direction(
                        shot.azimuth + da * footprint[0],
                        shot.elevation + de * footprint[1],
                    );
                    if let Some(h) = scene.cast(&origin, &(rotation * d)) {
                        refl += scene.materials[h.material].reflectivity_at(&h.point);
                        samples += 1.0;
                    }
                }
                let refl = refl / samples;
                // Dark surfaces return less often.
                if rng.random::<f64>() < 0.01 + 0.04 * (1.0 - refl) {
                    continue;
                }
                let cos_incidence = hit.normal.dot(&(rotation * dir)).abs();
                let intensity = (150.0 * refl * (0.6 + 0.4 * cos_incidence))
                    * (1.0 + 0.06 * unit.sample(&mut rng))
                    + 1.5 * unit.sample(&mut rng);
                let range = hit.distance + range_sigma * unit.sample(&mut rng);
                // The sensor reports its own (noisy) encoder angles with the measured range.
                let point = Point3::from(direction(az, el) * range);
                out.push((
                    point,
                    intensity.clamp(0.0, 255.0) as f32,
                    shot.time,
                    shot.ring,
                ));
            }
            out
        })
        .collect();
    let n: usize = results.iter().map(Vec::len).sum();
    let mut cloud = PointCloud {
        points: Vec::with_capacity(n),
        intensity: Some(Vec::with_capacity(n)),
        time: Some(Vec::with_capacity(n)),
        ring: Some(Vec::with_capacity(n)),
        rgb: None,
        label: None,
    };
    for (p, i, t, r) in results.into_iter().flatten() {
        cloud.points.push(p);
        cloud.intensity.as_mut().expect("set above").push(i);
        cloud.time.as_mut().expect("set above").push(t);
        cloud.ring.as_mut().expect("set above").push(r);
    }
    cloud
}

/// A small random rotation (uniform direction, angle up to `max_rad`).
pub fn small_rotation(max_rad: f64, rng: &mut impl Rng) -> Rotation3<f64> {
    let axis = loop {
        let v = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        if v.norm() > 0.1 && v.norm() <= 1.0 {
            break nalgebra::Unit::new_normalize(v);
        }
    };
    Rotation3::from_axis_angle(&axis, rng.random_range(-max_rad..max_rad))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn avia_covers_its_field_and_ranges_match_a_wall() {
        // A wall 4 m ahead filling the field.
        let mut scene = Scene::empty();
        let m = scene.add_material(crate::sim::Material::plain([0.5; 3], 0.5));
        scene.add_polygon(
            vec![
                Point3::new(4.0, -10.0, -10.0),
                Point3::new(4.0, 10.0, -10.0),
                Point3::new(4.0, 10.0, 10.0),
                Point3::new(4.0, -10.0, 10.0),
            ],
            m,
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let cloud = simulate_cloud(
            &scene,
            &Pose3::identity(),
            Lidar3dModel::Avia,
            0.1,
            &mut rng,
        );
        // 24 000 shots in 0.1 s, a few percent dropped.
        assert!(
            cloud.len() > 22_000 && cloud.len() <= 24_000,
            "{}",
            cloud.len()
        );
        let proj = Lidar3dModel::Avia.default_projection();
        let inside = cloud
            .points
            .iter()
            .filter(|p| proj.pixel_of(&p.coords).is_some())
            .count();
        assert!(inside as f64 > 0.99 * cloud.len() as f64);
        // Depth along x is 4 m within the range noise (2 cm along the ray).
        let dx: Vec<f64> = cloud.points.iter().map(|p| p.x - 4.0).collect();
        let mean = dx.iter().sum::<f64>() / dx.len() as f64;
        let sd = (dx.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / dx.len() as f64).sqrt();
        assert!(
            mean.abs() < 0.002 && sd > 0.012 && sd < 0.021,
            "{mean} {sd}"
        );
        let times = cloud.time.as_ref().unwrap();
        assert!(times.iter().all(|t| (0.0..0.1).contains(t)));
    }

    #[test]
    fn a_vlp16_fires_its_table_at_its_times() {
        let scene = Scene::bare_room(-5.0, 5.0, -5.0, 5.0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let pose = Pose3::translation(0.0, 0.0, 1.2);
        let cloud = simulate_cloud(&scene, &pose, Lidar3dModel::Vlp16, 0.1, &mut rng);
        let (rings, times) = (cloud.ring.as_ref().unwrap(), cloud.time.as_ref().unwrap());
        // Ring r (velodyne numbering, from the bottom) is at -15 + 2 r degrees.
        for (p, &r) in cloud.points.iter().zip(rings).take(5000) {
            let el = p.z.atan2(p.x.hypot(p.y)).to_degrees();
            assert!(
                (el - (-15.0 + 2.0 * r as f64)).abs() < 0.1,
                "ring {r}: {el}"
            );
        }
        // Firing times: laser id l fires l x 2.304 us into its 55.296 us cycle; laser 0 is
        // ring 0 (-15 degrees), laser 1 ring 8 (+1), laser 2 ring 1 (-13), ...
        for (&r, &t) in rings.iter().zip(times).take(2000) {
            let in_cycle = t.rem_euclid(55.296e-6);
            // (24 slots of 2.304 us make a cycle; a time a rounding short of the next cycle
            // is slot 0.)
            let expected_laser = (in_cycle / 2.304e-6).round() as usize % 24;
            let ring_of = [0u16, 8, 1, 9, 2, 10, 3, 11, 4, 12, 5, 13, 6, 14, 7, 15];
            assert_eq!(ring_of[expected_laser], r, "time {t}");
        }
        // 1808 columns per revolution at 600 rpm: 0.2 degrees apart.
        let firing = Lidar3dModel::Vlp16.firing().unwrap();
        assert_eq!(firing.columns(), 1808);
    }

    #[test]
    fn spinning_rings_are_at_their_elevations() {
        let scene = Scene::bare_room(-5.0, 5.0, -5.0, 5.0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let pose = Pose3::translation(0.0, 0.0, 1.2);
        let cloud = simulate_cloud(&scene, &pose, Lidar3dModel::Spinning32, 0.1, &mut rng);
        let rings = cloud.ring.as_ref().unwrap();
        assert!(rings.iter().all(|&r| r < 32));
        for (p, &r) in cloud.points.iter().zip(rings).take(5000) {
            let el = p.z.atan2(p.x.hypot(p.y)).to_degrees();
            let expected = -25.0 + 40.0 * r as f64 / 31.0;
            // Angle noise 0.01 degrees plus range noise seen at >= 1 m.
            assert!((el - expected).abs() < 0.1, "ring {r}: {el} vs {expected}");
        }
    }
}
