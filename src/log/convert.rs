//! Between the stack's types and ROS messages: scans, poses, camera frames, the rig's static
//! transforms.

use crate::geometry::Pose3;
use crate::lidar2d::LaserScan;
use crate::log::msgs::{
    CompressedImageMsg, Header, LaserScanMsg, OdometryMsg, PoseMsg, TfMessage, Time, TransformMsg,
    TransformStampedMsg,
};
use crate::rig::Rig;

/// The base frame every sensor hangs from.
pub const BASE_FRAME: &str = "base_link";

/// Seconds since the Unix epoch to nanoseconds (MCAP log time); negative times clamp to 0.
pub fn nanos(seconds: f64) -> u64 {
    (seconds.max(0.0) * 1e9).round() as u64
}

/// A camera frame as a PNG `CompressedImage` stamped at `stamp_s` (seconds since the epoch).
pub fn png_frame_msg(
    image: &image::RgbImage,
    stamp_s: f64,
    frame_id: &str,
) -> Result<CompressedImageMsg, image::ImageError> {
    let mut png = Vec::new();
    image.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    Ok(CompressedImageMsg {
        header: Header {
            stamp: Time::from_secs_f64(stamp_s),
            frame_id: frame_id.to_string(),
        },
        format: "png".into(),
        data: png,
    })
}

pub fn scan_to_msg(scan: &LaserScan, frame_id: &str) -> LaserScanMsg {
    let n = scan.ranges.len();
    LaserScanMsg {
        header: Header {
            stamp: Time::from_secs_f64(scan.stamp),
            frame_id: frame_id.to_string(),
        },
        angle_min: scan.angle_min as f32,
        angle_max: (scan.angle_min + scan.angle_increment * n.saturating_sub(1) as f64) as f32,
        angle_increment: scan.angle_increment as f32,
        time_increment: scan.time_increment as f32,
        scan_time: (scan.time_increment.abs() * n as f64) as f32,
        range_min: scan.range_min as f32,
        range_max: scan.range_max as f32,
        ranges: scan.ranges.clone(),
        intensities: scan.intensities.clone(),
    }
}

pub fn msg_to_scan(msg: &LaserScanMsg) -> LaserScan {
    LaserScan {
        stamp: msg.header.stamp.to_secs_f64(),
        angle_min: msg.angle_min as f64,
        angle_increment: msg.angle_increment as f64,
        time_increment: msg.time_increment as f64,
        range_min: msg.range_min as f64,
        range_max: msg.range_max as f64,
        ranges: msg.ranges.clone(),
        intensities: msg.intensities.clone(),
    }
}

pub fn transform_of(pose: &Pose3) -> TransformMsg {
    let t = pose.translation.vector;
    let q = pose.rotation.coords; // x, y, z, w
    TransformMsg {
        translation: [t.x, t.y, t.z],
        rotation: [q.x, q.y, q.z, q.w],
    }
}

pub fn pose_of(pose: &Pose3) -> PoseMsg {
    let t = transform_of(pose);
    PoseMsg {
        position: t.translation,
        orientation: t.rotation,
    }
}

/// Back from a ROS pose; a zero quaternion (unset) reads as the identity rotation.
pub fn pose_from_msg(p: &PoseMsg) -> Pose3 {
    let [x, y, z, w] = p.orientation;
    let q = nalgebra::Quaternion::new(w, x, y, z);
    let rotation = if q.norm() > 1e-9 {
        nalgebra::UnitQuaternion::from_quaternion(q)
    } else {
        nalgebra::UnitQuaternion::identity()
    };
    Pose3::from_parts(
        nalgebra::Translation3::new(p.position[0], p.position[1], p.position[2]),
        rotation,
    )
}

/// The rig's sensors on the base as `/tf_static` transforms (nominal or calibrated poses, as
/// the rig file holds them). Unusable poses are left out and named in the second value.
pub fn rig_static_transforms(rig: &Rig, stamp_s: f64) -> (TfMessage, Vec<String>) {
    let stamp = Time::from_secs_f64(stamp_s);
    let mut transforms = Vec::new();
    let mut skipped = Vec::new();
    let mut push = |child: String, pose: Result<Pose3, String>| match pose {
        Ok(p) => transforms.push(TransformStampedMsg {
            header: Header {
                stamp,
                frame_id: BASE_FRAME.to_string(),
            },
            child_frame_id: child,
            transform: transform_of(&p),
        }),
        Err(e) => skipped.push(format!("{child}: {e}")),
    };
    for l in &rig.lidars {
        push(
            l.name.clone(),
            l.base_from_lidar.to_pose().map_err(|e| e.to_string()),
        );
    }
    for c in &rig.cameras {
        push(
            c.frame_id(),
            c.base_from_camera.to_pose().map_err(|e| e.to_string()),
        );
    }
    (TfMessage { transforms }, skipped)
}

/// An odometry message for `world_from_base` at `stamp_s` with the given velocities in the
/// base frame; covariances on the diagonals.
pub fn odometry_msg(
    stamp_s: f64,
    world_from_base: &Pose3,
    linear_mps: f64,
    angular_rps: f64,
    pose_variance: [f64; 6],
    twist_variance: [f64; 6],
) -> OdometryMsg {
    let mut msg = OdometryMsg {
        header: Header {
            stamp: Time::from_secs_f64(stamp_s),
            frame_id: "odom".to_string(),
        },
        child_frame_id: BASE_FRAME.to_string(),
        ..OdometryMsg::default()
    };
    msg.pose.pose = pose_of(world_from_base);
    msg.twist.twist.linear = [linear_mps, 0.0, 0.0];
    msg.twist.twist.angular = [0.0, 0.0, angular_rps];
    for i in 0..6 {
        msg.pose.covariance[i * 7] = pose_variance[i];
        msg.twist.covariance[i * 7] = twist_variance[i];
    }
    msg
}
