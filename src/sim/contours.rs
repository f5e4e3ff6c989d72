//! Training and evaluation data for the contour detector: 320x320 views of the robot's world
//! (floor, walls, clutter, changing light) with one to three objects of the paper's kinds
//! (cones, boxes, balls, sofas or cabinets, toy-like shapes) in varied colours, textures, poses
//! and distances, some partly occluded or cut by the image border, with exact labels:
//!
//! - the contour label: 255 on the outline of every object, 0 elsewhere. At each boundary
//!   between an object and the background the object's pixel is marked, between two objects
//!   the nearer one's, so outlines are one pixel wide and lie where the image edge is; the
//!   image border, texture and wall clutter (doors, posters) are not outlines;
//! - the instance mask: 0 for the background, `k` for the k-th object (1-based).
//!
//! Labels come from one ray per pixel centre through the same camera as the image (which is
//! supersampled), so they are exact to the pixel.

use std::path::Path;

use image::{GrayImage, Luma, RgbImage};
use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::camera::{Intrinsics, PinholeCamera};
use crate::geometry::Pose3;
use crate::sim::camera::{CameraProfile, RenderOptions, render};
use crate::sim::{Material, Scene};

/// Side of the square images, as the paper trains.
pub const SIZE: u32 = 320;

/// What kind of object a view shows (for statistics; labels do not depend on it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ContourObject {
    Cone,
    Box,
    Ball,
    Sofa,
    Cabinet,
    Toy,
}

/// One rendered view with its exact labels.
pub struct ContourSample {
    pub image: RgbImage,
    pub label: GrayImage,
    pub mask: GrayImage,
    pub objects: Vec<ContourObject>,
}

fn random_rgb(rng: &mut impl Rng) -> [f64; 3] {
    // Saturated or muted colours, never the floor's exact hue.
    let h = rng.random::<f64>() * 6.0;
    let s = rng.random_range(0.35..0.95);
    let v = rng.random_range(0.35..0.95);
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r, g, b) = match h as usize {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r + m, g + m, b + m]
}

fn object_material(rng: &mut impl Rng) -> Material {
    let mut m = Material::plain(random_rgb(rng), 0.7);
    if rng.random::<f64>() < 0.3 {
        // A checker texture: edges inside the object that are not its outline.
        m.checker_m = Some(rng.random_range(0.05..0.15));
        m.checker_contrast = rng.random_range(0.1..0.3);
    }
    m
}

/// Adds an upright prism (a cylinder of `sides` faces, with a top) on the floor at `c`.
fn add_prism(scene: &mut Scene, c: Point3<f64>, radius: f64, height: f64, sides: usize, m: usize) {
    let at = |k: usize, z: f64| {
        let a = std::f64::consts::TAU * k as f64 / sides as f64;
        c + Vector3::new(radius * a.cos(), radius * a.sin(), z)
    };
    for k in 0..sides {
        scene.add_polygon(
            vec![at(k, 0.0), at(k + 1, 0.0), at(k + 1, height), at(k, height)],
            m,
        );
    }
    scene.add_polygon((0..sides).map(|k| at(k, height)).collect(), m);
}

/// Adds one object of `kind` standing at `c` turned by `yaw`, with materials of its own;
/// returns the materials it uses.
fn add_object(
    scene: &mut Scene,
    kind: ContourObject,
    c: Point3<f64>,
    yaw: f64,
    rng: &mut impl Rng,
) -> Vec<usize> {
    let m = scene.add_material(object_material(rng));
    let s = rng.random_range(0.8..1.25); // size variation
    match kind {
        ContourObject::Cone => scene.add_cone(c, 0.15 * s, 0.45 * s, 16, m),
        ContourObject::Box => scene.add_box(
            c,
            Vector3::new(
                rng.random_range(0.2..0.5),
                rng.random_range(0.2..0.5),
                rng.random_range(0.2..0.5),
            ),
            yaw,
            m,
        ),
        ContourObject::Ball => scene.add_ball(c, 0.18 * s, 8, 14, m),
        ContourObject::Cabinet => scene.add_box(c, Vector3::new(0.4 * s, 0.6 * s, 1.1 * s), yaw, m),
        ContourObject::Sofa => {
            // Seat, back and two arms: one object of four boxes.
            let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
            let place = |dx: f64, dy: f64| c + r * Vector3::new(dx, dy, 0.0);
            scene.add_box(
                place(0.0, 0.0),
                Vector3::new(0.7 * s, 1.4 * s, 0.42 * s),
                yaw,
                m,
            );
            scene.add_box(
                place(-0.28 * s, 0.0),
                Vector3::new(0.16 * s, 1.4 * s, 0.8 * s),
                yaw,
                m,
            );
            scene.add_box(
                place(0.0, 0.62 * s),
                Vector3::new(0.7 * s, 0.16 * s, 0.6 * s),
                yaw,
                m,
            );
            scene.add_box(
                place(0.0, -0.62 * s),
                Vector3::new(0.7 * s, 0.16 * s, 0.6 * s),
                yaw,
                m,
            );
        }
        ContourObject::Toy => {
            // A stack: a prism under a smaller box or ball, in two colours.
            let m2 = scene.add_material(object_material(rng));
            let h = rng.random_range(0.15..0.3);
            add_prism(
                scene,
                c,
                rng.random_range(0.08..0.16),
                h,
                rng.random_range(5..9),
                m,
            );
            let top = c + Vector3::new(0.0, 0.0, h);
            if rng.random::<bool>() {
                scene.add_box(top, Vector3::new(0.12, 0.12, 0.12) * s, yaw, m2);
            } else {
                scene.add_ball(top, 0.07 * s, 6, 10, m2);
            }
            return vec![m, m2];
        }
    }
    vec![m]
}

/// The JPEG qualities a realistic view is compressed at (a camera driver's range).
const VIEW_JPEG_QUALITY: std::ops::RangeInclusive<u8> = 70..=95;

/// Renders view `index` of the dataset drawn with `seed` (each view has its own generator, so
/// any view can be rendered alone) through the camera `profile`: the realistic camera's views
/// also go through JPEG at a quality of 70-95, as frames from a camera driver do (the scene
/// and the labels are the same under either profile).
pub fn render_contour_sample(seed: u64, index: u64, profile: CameraProfile) -> ContourSample {
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index);
    let mut scene = Scene::bare_room(
        -4.0,
        rng.random_range(4.0..7.0),
        rng.random_range(-4.0..-2.5),
        rng.random_range(2.5..4.0),
    );
    // Lighting changes: direction, ambient share, exposure.
    scene.light = nalgebra::Unit::new_normalize(Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(0.3..1.5),
    ));
    scene.ambient = rng.random_range(0.25..0.6);
    let gain = rng.random_range(0.7..1.3);
    // Wall clutter, not labelled: doors, posters and skirting on the walls give straight,
    // contrasted edges that are not object outlines.
    let front_wall = scene
        .polygons
        .iter()
        .map(|p| p.vertices[0].x)
        .fold(f64::MIN, f64::max);
    for _ in 0..rng.random_range(0..4) {
        let m = scene.add_material(Material::plain(random_rgb(&mut rng), 0.7));
        let x = front_wall - 0.01;
        let (y0, z0) = (rng.random_range(-2.5..2.0), rng.random_range(0.0..1.2));
        let (w, h) = (rng.random_range(0.3..1.2), rng.random_range(0.3..1.5));
        let p = Point3::new;
        scene.add_polygon(
            vec![
                p(x, y0, z0),
                p(x, y0, z0 + h),
                p(x, y0 + w, z0 + h),
                p(x, y0 + w, z0),
            ],
            m,
        );
    }
    let clutter_end = scene.materials.len();

    // Camera: at the robot's camera height, looking ahead with some pitch and roll.
    let height = rng.random_range(0.2..0.5);
    let yaw = rng.random_range(-0.3..0.3);
    let pitch = rng.random_range(-0.05..0.25); // positive: looking down
    let roll = rng.random_range(-0.05..0.05);
    let fx = rng.random_range(240.0..320.0);
    let cam = PinholeCamera::new(
        SIZE,
        SIZE,
        Intrinsics::plumb_bob(
            fx,
            fx,
            SIZE as f64 / 2.0 - 0.5,
            SIZE as f64 / 2.0 - 0.5,
            [0.0; 5],
        ),
    );
    // Optical frame: z forward (+x world), x right (-y), y down (-z), then yaw, pitch, roll.
    let optical = UnitQuaternion::from_matrix(&nalgebra::Matrix3::new(
        0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
    ));
    let turn = UnitQuaternion::from_euler_angles(roll, pitch, yaw);
    let world_from_camera = Pose3::from_parts(Translation3::new(0.0, 0.0, height), turn * optical);

    // One to three objects ahead, some near the border of the view, some behind others.
    let kinds = [
        ContourObject::Cone,
        ContourObject::Box,
        ContourObject::Ball,
        ContourObject::Sofa,
        ContourObject::Cabinet,
        ContourObject::Toy,
    ];
    let count = rng.random_range(1..=3);
    let mut objects = Vec::new();
    let mut object_materials: Vec<Vec<usize>> = Vec::new();
    let half_fov = (SIZE as f64 / 2.0 / fx).atan();
    for _ in 0..count {
        let kind = kinds[rng.random_range(0..kinds.len())];
        let distance = rng.random_range(0.9..3.5);
        // Bearing within the view, a little beyond it now and then (cut by the border).
        let bearing = yaw + rng.random_range(-1.15..1.15) * half_fov;
        let c = Point3::new(distance * bearing.cos(), distance * bearing.sin(), 0.0);
        let mats = add_object(&mut scene, kind, c, rng.random_range(-1.5..1.5), &mut rng);
        objects.push(kind);
        object_materials.push(mats);
    }
    let instance_of = |material: usize| -> u8 {
        // The room (walls, floor) and the clutter behind are background.
        if material < clutter_end {
            return 0;
        }
        object_materials
            .iter()
            .position(|ms| ms.contains(&material))
            .map_or(0, |k| k as u8 + 1)
    };

    let options = RenderOptions {
        samples_per_side: 2,
        noise_sigma: rng.random_range(1.0..4.0),
        gain,
        profile,
        adaptive: false,
    };
    let mut image = render(&scene, &cam, &world_from_camera, &options, &mut rng);
    if profile == CameraProfile::Realistic {
        let quality = rng.random_range(VIEW_JPEG_QUALITY);
        // An in-memory round trip of a valid image at a valid quality cannot fail.
        image = crate::sim::photo::jpeg_round_trip_rgb(&image, quality)
            .expect("in-memory JPEG round trip");
    }

    // Labels: one ray per pixel centre.
    let origin: Point3<f64> = world_from_camera.translation.vector.into();
    let (w, h) = (SIZE as usize, SIZE as usize);
    let hits: Vec<(u8, f64)> = (0..w * h)
        .into_par_iter()
        .map(|i| {
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            let x = (u - cam.intrinsics.cx) / cam.intrinsics.fx;
            let y = (v - cam.intrinsics.cy) / cam.intrinsics.fy;
            let dir = world_from_camera.rotation * Vector3::new(x, y, 1.0);
            match scene.cast(&origin, &dir) {
                Some(hit) => (instance_of(hit.material), hit.distance),
                None => (0, f64::INFINITY),
            }
        })
        .collect();
    let mut mask = GrayImage::new(SIZE, SIZE);
    let mut label = GrayImage::new(SIZE, SIZE);
    for (i, &(id, _)) in hits.iter().enumerate() {
        mask.put_pixel((i % w) as u32, (i / w) as u32, Luma([id]));
    }
    for v in 0..h {
        for u in 0..w {
            let p = v * w + u;
            for q in [
                if u + 1 < w { Some(p + 1) } else { None },
                if v + 1 < h { Some(p + w) } else { None },
            ]
            .into_iter()
            .flatten()
            {
                let (a, b) = (hits[p], hits[q]);
                if a.0 == b.0 {
                    continue;
                }
                // Outlines lie on object pixels: the object's side of an object-background
                // boundary (the floor just below a base is nearer, yet the edge is the
                // object's), the front object's side between two objects.
                let marked = match (a.0, b.0) {
                    (0, _) => q,
                    (_, 0) => p,
                    _ if a.1 <= b.1 => p,
                    _ => q,
                };
                label.put_pixel((marked % w) as u32, (marked / w) as u32, Luma([255]));
            }
        }
    }
    ContourSample {
        image,
        label,
        mask,
        objects,
    }
}

/// Writes `count` views as `DIR/images/NNNN.png`, `DIR/labels/NNNN.png` and
/// `DIR/masks/NNNN.png`, rendering views in parallel through the camera `profile`.
pub fn write_contour_dataset(
    dir: &Path,
    count: usize,
    seed: u64,
    profile: CameraProfile,
) -> std::io::Result<Vec<Vec<ContourObject>>> {
    for sub in ["images", "labels", "masks"] {
        std::fs::create_dir_all(dir.join(sub))?;
    }
    let io = |e: image::ImageError| std::io::Error::other(e.to_string());
    (0..count)
        .into_par_iter()
        .map(|i| {
            let s = render_contour_sample(seed, i as u64, profile);
            let name = format!("{i:04}.png");
            crate::output_file::save_image(&s.image, &dir.join("images").join(&name))
                .map_err(io)?;
            crate::output_file::save_image(&s.label, &dir.join("labels").join(&name))
                .map_err(io)?;
            crate::output_file::save_image(&s.mask, &dir.join("masks").join(&name)).map_err(io)?;
            Ok(s.objects)
        })
        .collect()
}
