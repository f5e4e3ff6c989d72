//! Between the stack's types and ROS messages: scans, poses, camera frames, the rig's static
//! transforms.

use crate::geometry::Pose3;
use crate::lidar2d::LaserScan;
use crate::log::msgs::{
    CompressedImageMsg, Header, LaserScanMsg, OdometryMsg, PointCloud2Msg, PointFieldMsg, PoseMsg,
    TfMessage, Time, TransformMsg, TransformStampedMsg,
};
use crate::pointcloud::{CloudError, PackedField, PointCloud, from_packed};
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
    Ok(compressed_frame(stamp_s, frame_id, "png", png))
}

/// A camera frame as a JPEG `CompressedImage` at `quality` (1-100), as usb_cam,
/// v4l2_camera and image_transport's compressed plugin publish frames.
pub fn jpeg_frame_msg(
    image: &image::RgbImage,
    stamp_s: f64,
    frame_id: &str,
    quality: u8,
) -> Result<CompressedImageMsg, image::ImageError> {
    Ok(compressed_frame(
        stamp_s,
        frame_id,
        "jpeg",
        encode_jpeg(image, quality)?,
    ))
}

/// Baseline JPEG at `quality` (clamped to 1-100) in the image's own colour type (RGB or
/// grey), as a camera driver compresses a frame.
pub fn encode_jpeg<I>(image: &I, quality: u8) -> Result<Vec<u8>, image::ImageError>
where
    I: image::GenericImageView,
    I::Pixel: image::PixelWithColorType,
{
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, quality.clamp(1, 100))
        .encode_image(image)?;
    Ok(jpeg)
}

fn compressed_frame(
    stamp_s: f64,
    frame_id: &str,
    format: &str,
    data: Vec<u8>,
) -> CompressedImageMsg {
    CompressedImageMsg {
        header: Header {
            stamp: Time::from_secs_f64(stamp_s),
            frame_id: frame_id.to_string(),
        },
        format: format.into(),
        data,
    }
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

/// A cloud as velodyne_pointcloud publishes it: `x y z intensity` float32 at 0-12, `ring`
/// uint16 at 16, `time` float32 at 18 (seconds after `stamp_s`), little-endian, 22-byte
/// records; `intensity`, `ring` and `time` only where the cloud has them (zeros otherwise).
pub fn cloud_msg(cloud: &PointCloud, stamp_s: f64, frame_id: &str) -> PointCloud2Msg {
    const STEP: u32 = 22;
    let field = |name: &str, offset: u32, datatype: u8| PointFieldMsg {
        name: name.into(),
        offset,
        datatype,
        count: 1,
    };
    let mut fields = vec![
        field("x", 0, PointFieldMsg::FLOAT32),
        field("y", 4, PointFieldMsg::FLOAT32),
        field("z", 8, PointFieldMsg::FLOAT32),
    ];
    if cloud.intensity.is_some() {
        fields.push(field("intensity", 12, PointFieldMsg::FLOAT32));
    }
    if cloud.ring.is_some() {
        fields.push(field("ring", 16, PointFieldMsg::UINT16));
    }
    if cloud.time.is_some() {
        fields.push(field("time", 18, PointFieldMsg::FLOAT32));
    }
    let n = cloud.points.len();
    let mut data = Vec::with_capacity(n * STEP as usize);
    for (i, p) in cloud.points.iter().enumerate() {
        for v in [p.x, p.y, p.z] {
            data.extend_from_slice(&(v as f32).to_le_bytes());
        }
        let intensity = cloud.intensity.as_ref().map_or(0.0, |v| v[i]);
        data.extend_from_slice(&intensity.to_le_bytes());
        let ring = cloud.ring.as_ref().map_or(0, |v| v[i]);
        data.extend_from_slice(&ring.to_le_bytes());
        let time = cloud.time.as_ref().map_or(0.0, |v| v[i] - stamp_s) as f32;
        data.extend_from_slice(&time.to_le_bytes());
    }
    let width = u32::try_from(n).expect("at most u32::MAX points");
    PointCloud2Msg {
        header: Header {
            stamp: Time::from_secs_f64(stamp_s),
            frame_id: frame_id.to_string(),
        },
        height: 1,
        width,
        fields,
        is_bigendian: false,
        point_step: STEP,
        row_step: STEP * width,
        data,
        is_dense: cloud
            .points
            .iter()
            .all(|p| p.coords.iter().all(|v| v.is_finite())),
    }
}

/// A `PointCloud2`'s points, with the fields and time rules of [`from_packed`] (the PCD
/// reader's), rows of an organised cloud one after another and their padding skipped.
/// Per-point times are as the driver stamps them (velodyne and ouster: relative to the
/// header's stamp). `name` names the message in errors (its topic and stamp).
pub fn cloud_from_msg(msg: &PointCloud2Msg, name: &str) -> Result<PointCloud, CloudError> {
    let fields: Vec<PackedField<'_>> = msg
        .fields
        .iter()
        .map(|f| PackedField {
            name: &f.name,
            offset: f.offset,
            datatype: f.datatype,
            count: f.count,
        })
        .collect();
    let step = msg.point_step as usize;
    let (width, height) = (msg.width as usize, msg.height as usize);
    let points = width as u64 * height as u64;
    if points > crate::pointcloud::pcd::MAX_CLOUD_POINTS {
        return Err(CloudError::HeaderTooLarge {
            file: name.to_string(),
            what: "points",
            claimed: points,
            limit: crate::pointcloud::pcd::MAX_CLOUD_POINTS,
        });
    }
    let row_bytes = width * step;
    let row_step = msg.row_step as usize;
    if height <= 1 || row_step == row_bytes {
        return from_packed(
            name,
            &fields,
            &msg.data,
            step,
            points as usize,
            msg.is_bigendian,
        );
    }
    if row_step < row_bytes {
        return Err(CloudError::Header {
            file: name.to_string(),
            line: 0,
            expected: format!(
                "row_step of at least width × point_step = {width} × {step} = {row_bytes}"
            ),
            found: row_step.to_string(),
        });
    }
    // Padded rows: copied together first (a padded organised cloud is rare).
    let needed = row_step * (height - 1) + row_bytes;
    if msg.data.len() < needed {
        return Err(CloudError::Truncated {
            file: name.to_string(),
            offset: 0,
            what: format!("{height} rows of {row_step} bytes"),
            expected_bytes: needed as u64,
            available_bytes: msg.data.len() as u64,
        });
    }
    let mut rows = Vec::with_capacity(row_bytes * height);
    for r in 0..height {
        rows.extend_from_slice(&msg.data[r * row_step..r * row_step + row_bytes]);
    }
    from_packed(
        name,
        &fields,
        &rows,
        step,
        points as usize,
        msg.is_bigendian,
    )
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
