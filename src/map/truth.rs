//! The map against a simulated drive's ground truth (`/sim/truth`, `/sim/ground_truth/odom`).
//!
//! The map lives in the odometry frame, which drifts from the world (wheel scale and heading
//! errors). Position errors are therefore measured where the odometry believed the object
//! was: the true position carried through the drift `odom_from_world(t)` at the times the
//! camera saw it (averaged). That is the error the map builder makes; the drift of the wheels
//! is the base's, and is reported beside it (`position_error_world_cm`).

use nalgebra::{Point2, Point3, Vector2};
use serde::{Deserialize, Serialize};

use crate::camera::PinholeCamera;
use crate::geometry::{Pose3, median};
use crate::map::MapObject;
use crate::map::pairing::OdomSample;
use crate::sim::drive::{ObjectKind, SimObject};

/// What `/sim/truth` holds.
#[derive(Debug, Clone, Deserialize)]
pub struct DriveTruth {
    pub seed: u64,
    pub objects: Vec<SimObject>,
}

impl DriveTruth {
    pub fn parse(json: &[u8]) -> Result<DriveTruth, String> {
        serde_json::from_slice(json).map_err(|e| format!("/sim/truth: {e}"))
    }
}

/// One mapped frame's poses: as odometry had it, and as it was.
#[derive(Debug, Clone, Copy)]
pub struct TruthFrame {
    pub odom: OdomSample,
    pub truth: OdomSample,
}

/// One true object and what the map made of it.
#[derive(Debug, Clone, Serialize)]
pub struct ObjectError {
    pub truth_id: usize,
    pub kind: ObjectKind,
    pub height_true_m: f64,
    /// Frames in which the camera saw it.
    pub frames_visible: usize,
    pub map_id: Option<usize>,
    /// The true position (world), and as the odometry believed it (mean over the frames
    /// that saw it): what the map's position is compared with.
    pub position_true_m: [f64; 2],
    pub position_true_odom_m: Option<[f64; 2]>,
    pub map_position_m: Option<[f64; 2]>,
    pub position_error_cm: Option<f64>,
    pub position_error_world_cm: Option<f64>,
    pub height_error_pct: Option<f64>,
    pub height_ray_error_pct: Option<f64>,
}

/// The map's errors against the truth.
#[derive(Debug, Clone, Serialize)]
pub struct TruthEvaluation {
    /// Objects the camera saw in enough frames to be mapped.
    pub objects_true: usize,
    pub objects_in_scene: usize,
    pub objects_found: usize,
    /// True objects without a map object.
    pub objects_missed: usize,
    /// Map objects beyond the first on one true object.
    pub objects_duplicated: usize,
    /// Map objects near no true object.
    pub objects_invented: usize,
    /// Medians over the objects found.
    pub position_error_cm: Option<f64>,
    pub position_error_world_cm: Option<f64>,
    pub height_error_pct: Option<f64>,
    pub height_ray_error_pct: Option<f64>,
    /// How many objects each height median is over.
    pub height_error_objects: usize,
    pub height_ray_error_objects: usize,
    pub per_object: Vec<ObjectError>,
}

/// Whether the camera at the true pose saw the object's centre (at half its height).
fn visible(
    o: &SimObject,
    world_from_base: &Pose3,
    base_from_camera: &Pose3,
    camera: &PinholeCamera,
) -> bool {
    let p = Point3::new(o.position[0], o.position[1], 0.5 * o.height_m);
    let c = (world_from_base * base_from_camera).inverse() * p;
    c.z > 0.3
        && c.z < 5.0
        && camera
            .project(&c)
            .is_some_and(|uv| camera.contains(&uv, 0.0))
}

/// Compares the map's objects with the truth. `min_frames`: a true object counts when the
/// camera saw it in at least that many mapped frames.
pub fn evaluate(
    truth: &DriveTruth,
    frames: &[TruthFrame],
    objects: &[MapObject],
    camera: &PinholeCamera,
    base_from_camera: &Pose3,
    min_frames: usize,
) -> TruthEvaluation {
    // Per true object: frames seen, and its position as odometry believed it.
    let seen: Vec<(usize, Option<Point2<f64>>)> = truth
        .objects
        .iter()
        .map(|o| {
            let mut sum = Vector2::zeros();
            let mut n = 0;
            for f in frames {
                let (true_pose, odom_pose) = (f.truth.pose(), f.odom.pose());
                if visible(o, &true_pose, base_from_camera, camera) {
                    let p = odom_pose
                        * true_pose.inverse()
                        * Point3::new(o.position[0], o.position[1], 0.0);
                    sum += Vector2::new(p.x, p.y);
                    n += 1;
                }
            }
            (n, (n > 0).then(|| Point2::from(sum / n as f64)))
        })
        .collect();
    let gate = |o: &SimObject| (0.75 * o.width_m.max(o.depth_m)).max(0.3);
    // Greedy one-to-one matching, nearest pairs first.
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for (ti, o) in truth.objects.iter().enumerate() {
        let Some(at) = seen[ti].1 else { continue };
        for (mi, m) in objects.iter().enumerate() {
            let d = (Point2::new(m.position_m[0], m.position_m[1]) - at).norm();
            if d <= gate(o) {
                pairs.push((d, ti, mi));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut truth_of_map: Vec<Option<usize>> = vec![None; objects.len()];
    let mut map_of_truth: Vec<Option<usize>> = vec![None; truth.objects.len()];
    let mut near_some_truth = vec![false; objects.len()];
    for &(_, ti, mi) in &pairs {
        near_some_truth[mi] = true;
        if truth_of_map[mi].is_none() && map_of_truth[ti].is_none() {
            truth_of_map[mi] = Some(ti);
            map_of_truth[ti] = Some(mi);
        }
    }
    let is_true = |ti: usize| seen[ti].0 >= min_frames;
    let mut per_object = Vec::new();
    for (ti, o) in truth.objects.iter().enumerate() {
        let m = map_of_truth[ti].map(|mi| &objects[mi]);
        let pct = |h: Option<f64>| h.map(|h| 100.0 * (h - o.height_m).abs() / o.height_m);
        per_object.push(ObjectError {
            truth_id: o.id,
            kind: o.kind,
            height_true_m: o.height_m,
            frames_visible: seen[ti].0,
            map_id: m.map(|m| m.id),
            position_true_m: o.position,
            position_true_odom_m: seen[ti].1.map(|p| [p.x, p.y]),
            map_position_m: m.map(|m| m.position_m),
            position_error_cm: m
                .zip(seen[ti].1)
                .map(|(m, at)| 100.0 * (Point2::new(m.position_m[0], m.position_m[1]) - at).norm()),
            position_error_world_cm: m.map(|m| {
                100.0
                    * (Vector2::new(m.position_m[0], m.position_m[1])
                        - Vector2::new(o.position[0], o.position[1]))
                    .norm()
            }),
            height_error_pct: m.and_then(|m| pct(m.height_m)),
            height_ray_error_pct: m.and_then(|m| pct(m.height_ray_m)),
        });
    }
    let found: Vec<&ObjectError> = per_object
        .iter()
        .enumerate()
        .filter(|(ti, e)| is_true(*ti) && e.map_id.is_some())
        .map(|(_, e)| e)
        .collect();
    let collect = |f: &dyn Fn(&ObjectError) -> Option<f64>| -> Vec<f64> {
        found.iter().filter_map(|e| f(e)).collect()
    };
    let heights = collect(&|e| e.height_error_pct);
    let ray_heights = collect(&|e| e.height_ray_error_pct);
    TruthEvaluation {
        objects_true: (0..truth.objects.len()).filter(|&t| is_true(t)).count(),
        objects_in_scene: truth.objects.len(),
        objects_found: found.len(),
        objects_missed: (0..truth.objects.len()).filter(|&t| is_true(t)).count() - found.len(),
        objects_duplicated: (0..objects.len())
            .filter(|&mi| truth_of_map[mi].is_none() && near_some_truth[mi])
            .count(),
        objects_invented: (0..objects.len())
            .filter(|&mi| !near_some_truth[mi])
            .count(),
        position_error_cm: median(&collect(&|e| e.position_error_cm)),
        position_error_world_cm: median(&collect(&|e| e.position_error_world_cm)),
        height_error_objects: heights.len(),
        height_ray_error_objects: ray_heights.len(),
        height_error_pct: median(&heights),
        height_ray_error_pct: median(&ray_heights),
        per_object,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::{HeightMethod, ObjectSpread};
    use crate::rig::default_rig;

    fn map_object(id: usize, x: f64, y: f64, h: f64) -> MapObject {
        MapObject {
            id,
            position_m: [x, y],
            yaw_rad: 0.0,
            width_m: 0.4,
            depth_m: None,
            height_m: Some(h),
            height_ray_m: None,
            height_method: HeightMethod::ProportionFactor,
            frames_seen: 10,
            spread: ObjectSpread::default(),
            rgb: [0; 3],
        }
    }

    #[test]
    fn counts_found_duplicated_invented_and_removes_the_drift() {
        let rig = default_rig();
        let cam = rig.cameras[0].model().unwrap();
        let bfc = rig.cameras[0].base_from_camera();
        let obj = |id, x, y| SimObject {
            id,
            kind: ObjectKind::Box,
            position: [x, y],
            yaw_rad: 0.0,
            width_m: 0.4,
            depth_m: 0.3,
            height_m: 0.5,
            rgb: [0; 3],
        };
        let truth = DriveTruth {
            seed: 0,
            objects: vec![obj(0, 3.0, 0.5), obj(1, 4.0, -0.6), obj(2, -5.0, 0.0)],
        };
        // The odometry believes it is 0.1 m further along x than it is.
        let frames: Vec<TruthFrame> = (0..10)
            .map(|k| {
                let x = 0.05 * k as f64;
                TruthFrame {
                    odom: OdomSample {
                        t: k as f64,
                        x: x + 0.1,
                        y: 0.0,
                        yaw: 0.0,
                    },
                    truth: OdomSample {
                        t: k as f64,
                        x,
                        y: 0.0,
                        yaw: 0.0,
                    },
                }
            })
            .collect();
        let objects = vec![
            map_object(0, 3.12, 0.5, 0.51), // object 0, 2 cm off in the odom frame
            map_object(1, 3.18, 0.45, 0.5), // a duplicate of object 0
            map_object(2, 4.1, -0.6, 0.49), // object 1, exact
            map_object(3, 1.0, 2.5, 0.3),   // nothing there
        ];
        let e = evaluate(&truth, &frames, &objects, &cam, &bfc, 3);
        assert_eq!(e.objects_in_scene, 3);
        assert_eq!(e.objects_true, 2, "the one behind the robot was never seen");
        assert_eq!(e.objects_found, 2);
        assert_eq!(e.objects_missed, 0);
        assert_eq!(e.objects_duplicated, 1);
        assert_eq!(e.objects_invented, 1);
        assert!((e.position_error_cm.unwrap() - 1.0).abs() < 1e-9, "{e:?}");
        assert!((e.position_error_world_cm.unwrap() - 11.0).abs() < 1e-9);
        assert!((e.height_error_pct.unwrap() - 2.0).abs() < 1e-9);
    }
}
