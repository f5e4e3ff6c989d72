//! The map's output files: the point cloud (PLY, PCD), the object table (CSV, JSON), an MCAP
//! file for Foxglove, and a top-down overview PNG.
//!
//! Everything is in the world frame [`WORLD_FRAME`] (`odom`, REP-103: z up, metres, the floor
//! at z = 0).
//!
//! # Files
//!
//! - **PLY** ([`write_map_ply`]): binary little-endian, one `vertex` element with `x y z`
//!   `float` (f32, rounded from the f64 map), `red green blue` `uchar` and `source` `uchar`
//!   (0 = LiDAR, 1 = virtual; [`PointSource`](super::PointSource) as a number).
//! - **PCD** ([`write_map_pcd`]): v0.7 binary, fields `x y z` (F 4), `rgb` (F 4, PCL's packed
//!   colour: the float's bits as u32 are 0x00RRGGBB) and `source` (U 1).
//! - **CSV** ([`write_objects_csv`]): the header [`OBJECTS_CSV_HEADER`], one row per object,
//!   empty cells for `None`, numbers in Rust's shortest round-trip form, `height_method` as
//!   the JSON names it (`proportion-factor`, `ray`, `none`).
//! - **JSON** ([`write_objects_json`]): `{"frame": "odom", "objects": [...]}`, each object as
//!   [`MapObject`] serialises (NaN becomes `null`).
//! - **MCAP** ([`write_map_mcap`]): ROS 2 conventions (as [`LogWriter`] writes them), one
//!   message per topic at the map's stamp: [`TOPIC_POINTS`] (`sensor_msgs/msg/PointCloud2`, see
//!   [`map_cloud_msg`]), [`TOPIC_OBJECTS`] (`visualization_msgs/msg/MarkerArray`, see
//!   [`object_markers`]) and [`TOPIC_PATH`] (`nav_msgs/msg/Path`). No `/tf_static`: every
//!   message is in `odom`, which a viewer takes as its fixed frame.
//! - **PNG** ([`write_overview_png`]): a top-down plot, see [`render_overview`].
//!
//! # Object geometry
//!
//! An object's `position_m` is the centre of its footprint on the floor, and `yaw_rad` the
//! outward normal of its seen face (towards the robot). Where the map could not measure its
//! depth ([`MapObject::depth_m`] is `None`), the MCAP cube is [`MapObject::width_m`] deep and
//! the overview's rectangle [`NOMINAL_DEPTH_M`] deep. A [`TruthFootprint`]'s `position_m` is
//! the centre of its footprint too.
//!
//! Not for: building the map (see [`super`]) or reading these files back.

use std::io::Write;
use std::path::{Path, PathBuf};

use image::{ImageFormat, Rgb, RgbImage};
use imageproc::drawing::{
    draw_filled_circle_mut, draw_filled_rect_mut, draw_hollow_circle_mut, draw_hollow_rect_mut,
    draw_line_segment_mut, draw_polygon_mut,
};
use imageproc::point::Point;
use imageproc::rect::Rect;
use nalgebra::Point3;
use serde::Serialize;

use super::{HeightMethod, MapObject, MapPoint, PathPose};
use crate::log::mcap_log::{LogError, LogWriter};
use crate::log::msgs::{
    ColorRgbaMsg, Header, MarkerArrayMsg, MarkerMsg, PathMsg, PointCloud2Msg, PointFieldMsg,
    PoseMsg, PoseStampedMsg, Time,
};
use crate::pointcloud::{
    CloudError, PcdEncoding, PlyEncoding, PointCloud, WriteOptions, pcd::write_pcd_with,
    ply::write_ply_with,
};

/// The frame every output is in.
pub const WORLD_FRAME: &str = "odom";
/// MCAP topic of the map's points.
pub const TOPIC_POINTS: &str = "/map/points";
/// MCAP topic of the objects' markers.
pub const TOPIC_OBJECTS: &str = "/map/objects";
/// MCAP topic of the robot's path.
pub const TOPIC_PATH: &str = "/map/path";
/// Name of the per-point source field in the PLY, PCD and PointCloud2 outputs.
pub const SOURCE_FIELD: &str = "source";
/// Header line of [`write_objects_csv`].
pub const OBJECTS_CSV_HEADER: &str = "id,x_m,y_m,yaw_rad,width_m,height_m,height_ray_m,\
height_method,frames_seen,spread_position_m,spread_yaw_rad,spread_width_m,spread_height_m,\
spread_height_ray_m";
/// Depth drawn behind an object's face in the overview (objects have no measured depth).
pub const NOMINAL_DEPTH_M: f64 = 0.1;
/// Height of an object's MCAP cube when it has no height.
pub const FLAT_HEIGHT_M: f64 = 0.05;
/// Alpha of the objects' MCAP cubes.
pub const CUBE_ALPHA: f32 = 0.6;
/// Height of the MCAP text labels, metres.
pub const LABEL_HEIGHT_M: f64 = 0.12;

/// Bytes per point of [`map_cloud_msg`]'s records: x y z rgb (4 bytes each), source (1),
/// 3 bytes of zero padding so every record's floats stay 4-byte aligned.
pub const CLOUD_POINT_STEP: u32 = 20;

/// Why an output file could not be written; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{}: writing failed: {source}", .path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The point-cloud writer's error (its message names the file).
    #[error("{source}")]
    Cloud {
        path: PathBuf,
        #[source]
        source: Box<CloudError>,
    },
    /// The MCAP writer's error (its message names the file).
    #[error("{source}")]
    Log {
        path: PathBuf,
        #[source]
        source: Box<LogError>,
    },
    #[error("{}: encoding JSON failed: {source}", .path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{}: writing PNG failed: {source}", .path.display())]
    Image {
        path: PathBuf,
        #[source]
        source: Box<image::ImageError>,
    },
}

impl OutputError {
    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            OutputError::Io { path, .. }
            | OutputError::Cloud { path, .. }
            | OutputError::Log { path, .. }
            | OutputError::Json { path, .. }
            | OutputError::Image { path, .. } => path,
        }
    }
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> OutputError + '_ {
    move |source| OutputError::Io {
        path: path.to_path_buf(),
        source,
    }
}

// ---------------------------------------------------------------------------------------------
// Point clouds

/// The map as a [`PointCloud`]: positions, colours, and the source in `label`.
fn map_cloud(points: &[MapPoint]) -> PointCloud {
    PointCloud {
        points: points
            .iter()
            .map(|p| Point3::new(p.xyz[0], p.xyz[1], p.xyz[2]))
            .collect(),
        rgb: Some(points.iter().map(|p| p.rgb).collect()),
        label: Some(points.iter().map(|p| p.source as u8).collect()),
        ..Default::default()
    }
}

const SOURCE_OPTIONS: WriteOptions<'static> = WriteOptions {
    label_name: SOURCE_FIELD,
};

/// Writes the map's points as binary little-endian PLY: `x y z` float (f32), `red green blue`
/// uchar, `source` uchar (0 = LiDAR, 1 = virtual).
pub fn write_map_ply(path: &Path, points: &[MapPoint]) -> Result<(), OutputError> {
    write_ply_with(
        path,
        &map_cloud(points),
        PlyEncoding::BinaryLittleEndian,
        &SOURCE_OPTIONS,
    )
    .map_err(|source| OutputError::Cloud {
        path: path.to_path_buf(),
        source: Box::new(source),
    })
}

/// Writes the map's points as binary PCD v0.7: `x y z` F 4, `rgb` F 4 (PCL's packed colour),
/// `source` U 1 (0 = LiDAR, 1 = virtual).
pub fn write_map_pcd(path: &Path, points: &[MapPoint]) -> Result<(), OutputError> {
    write_pcd_with(
        path,
        &map_cloud(points),
        PcdEncoding::Binary,
        &SOURCE_OPTIONS,
    )
    .map_err(|source| OutputError::Cloud {
        path: path.to_path_buf(),
        source: Box::new(source),
    })
}

// ---------------------------------------------------------------------------------------------
// Object table

/// The name [`HeightMethod`] serialises to (`proportion-factor`, `ray`, `none`).
pub fn height_method_name(m: HeightMethod) -> &'static str {
    match m {
        HeightMethod::ProportionFactor => "proportion-factor",
        HeightMethod::Ray => "ray",
        HeightMethod::None => "none",
    }
}

/// The object's height by its `height_method`; if that one is missing, the other; `None` if
/// neither is known.
pub fn chosen_height(o: &MapObject) -> Option<f64> {
    match o.height_method {
        HeightMethod::ProportionFactor => o.height_m.or(o.height_ray_m),
        HeightMethod::Ray => o.height_ray_m.or(o.height_m),
        HeightMethod::None => None,
    }
}

/// Writes the object table as CSV (header [`OBJECTS_CSV_HEADER`], empty cells for `None`).
pub fn write_objects_csv(path: &Path, objects: &[MapObject]) -> Result<(), OutputError> {
    let opt = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
    let mut out = String::with_capacity(256 + objects.len() * 160);
    out.push_str(OBJECTS_CSV_HEADER);
    out.push('\n');
    for o in objects {
        let cells = [
            o.id.to_string(),
            o.position_m[0].to_string(),
            o.position_m[1].to_string(),
            o.yaw_rad.to_string(),
            o.width_m.to_string(),
            opt(o.height_m),
            opt(o.height_ray_m),
            height_method_name(o.height_method).to_string(),
            o.frames_seen.to_string(),
            o.spread.position_m.to_string(),
            o.spread.yaw_rad.to_string(),
            o.spread.width_m.to_string(),
            opt(o.spread.height_m),
            opt(o.spread.height_ray_m),
        ];
        out.push_str(&cells.join(","));
        out.push('\n');
    }
    crate::output_file::write_atomic(path, out).map_err(io_err(path))
}

#[derive(Serialize)]
struct ObjectsFile<'a> {
    frame: &'static str,
    objects: &'a [MapObject],
}

/// Writes the objects as pretty-printed JSON: `{"frame": "odom", "objects": [...]}`.
pub fn write_objects_json(path: &Path, objects: &[MapObject]) -> Result<(), OutputError> {
    let mut w = crate::output_file::AtomicFile::create(path).map_err(io_err(path))?;
    let doc = ObjectsFile {
        frame: WORLD_FRAME,
        objects,
    };
    serde_json::to_writer_pretty(&mut w, &doc).map_err(|source| OutputError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    w.write_all(b"\n").map_err(io_err(path))?;
    w.commit().map_err(io_err(path))
}

// ---------------------------------------------------------------------------------------------
// MCAP

/// Quaternion `[x, y, z, w]` of a rotation by `yaw` about +z.
fn yaw_quaternion(yaw: f64) -> [f64; 4] {
    let h = 0.5 * yaw;
    [0.0, 0.0, h.sin(), h.cos()]
}

/// PCL's packed colour: the bits 0x00RRGGBB read as an f32.
fn packed_rgb([r, g, b]: [u8; 3]) -> f32 {
    f32::from_bits((u32::from(r) << 16) | (u32::from(g) << 8) | u32::from(b))
}

/// The map's points as an unordered PointCloud2 in `odom`: fields `x y z` float32 at 0, 4,
/// 8, `rgb` float32 at 12 (packed as PCL does, which Foxglove colours by), `source` uint8 at
/// 16, then 3 bytes of padding ([`CLOUD_POINT_STEP`]). Little-endian; `is_dense` is true when
/// every coordinate is finite.
pub fn map_cloud_msg(points: &[MapPoint], stamp: Time) -> PointCloud2Msg {
    let field = |name: &str, offset: u32, datatype: u8| PointFieldMsg {
        name: name.into(),
        offset,
        datatype,
        count: 1,
    };
    let fields = vec![
        field("x", 0, PointFieldMsg::FLOAT32),
        field("y", 4, PointFieldMsg::FLOAT32),
        field("z", 8, PointFieldMsg::FLOAT32),
        field("rgb", 12, PointFieldMsg::FLOAT32),
        field(SOURCE_FIELD, 16, PointFieldMsg::UINT8),
    ];
    let mut data = Vec::with_capacity(points.len() * CLOUD_POINT_STEP as usize);
    for p in points {
        for v in p.xyz {
            data.extend_from_slice(&(v as f32).to_le_bytes());
        }
        data.extend_from_slice(&packed_rgb(p.rgb).to_le_bytes());
        data.extend_from_slice(&[p.source as u8, 0, 0, 0]);
    }
    let width = u32::try_from(points.len()).expect("at most u32::MAX points");
    PointCloud2Msg {
        header: Header {
            stamp,
            frame_id: WORLD_FRAME.into(),
        },
        height: 1,
        width,
        fields,
        is_bigendian: false,
        point_step: CLOUD_POINT_STEP,
        row_step: CLOUD_POINT_STEP * width,
        data,
        is_dense: points.iter().all(|p| p.xyz.iter().all(|v| v.is_finite())),
    }
}

/// The object's label: `"3: 1.10 m (pf) / 1.09 m (ray)"`, with only the heights it has, or
/// `"3: no height"`.
pub fn object_label(o: &MapObject) -> String {
    let mut parts = Vec::new();
    if let Some(h) = o.height_m {
        parts.push(format!("{h:.2} m (pf)"));
    }
    if let Some(h) = o.height_ray_m {
        parts.push(format!("{h:.2} m (ray)"));
    }
    if parts.is_empty() {
        format!("{}: no height", o.id)
    } else {
        format!("{}: {}", o.id, parts.join(" / "))
    }
}

/// Corners (counter-clockwise) of a rectangle on the floor whose front edge is the face of
/// width `width` centred at `face_centre` with outward normal `yaw`, reaching `depth` behind it.
fn rect_behind_face(face_centre: [f64; 2], yaw: f64, width: f64, depth: f64) -> [[f64; 2]; 4] {
    let (s, c) = yaw.sin_cos();
    let n = [c, s]; // outward normal
    let t = [-s, c]; // along the face
    let hw = 0.5 * width;
    let at = |a: f64, b: f64| {
        [
            face_centre[0] + t[0] * a - n[0] * b,
            face_centre[1] + t[1] * a - n[1] * b,
        ]
    };
    [at(-hw, 0.0), at(hw, 0.0), at(hw, depth), at(-hw, depth)]
}

/// Corners of an object's footprint rectangle, centred at its position, at least `min_depth`
/// deep.
fn object_rect(o: &MapObject, min_depth: f64) -> [[f64; 2]; 4] {
    let depth = o.depth_m.unwrap_or(NOMINAL_DEPTH_M).max(min_depth);
    let (s, c) = o.yaw_rad.sin_cos();
    let face = [
        o.position_m[0] + c * 0.5 * depth,
        o.position_m[1] + s * 0.5 * depth,
    ];
    rect_behind_face(face, o.yaw_rad, o.width_m, depth)
}

/// The objects as markers in `odom`, two per object, both with the object's `id`:
///
/// - namespace `objects`: a `CUBE` centred over `position_m`, turned to `yaw_rad`; scale x
///   (depth, along the normal) = `depth_m`, or the width where the depth is unknown; y = the
///   width; z = [`chosen_height`] or [`FLAT_HEIGHT_M`]; standing on the
///   floor; the object's colour at alpha [`CUBE_ALPHA`];
/// - namespace `labels`: a white `TEXT_VIEW_FACING` [`object_label`], [`LABEL_HEIGHT_M`]
///   tall, just above the cube.
pub fn object_markers(objects: &[MapObject], stamp: Time) -> MarkerArrayMsg {
    let header = Header {
        stamp,
        frame_id: WORLD_FRAME.into(),
    };
    let mut markers = Vec::with_capacity(2 * objects.len());
    for o in objects {
        let id = i32::try_from(o.id).unwrap_or(i32::MAX);
        let height = chosen_height(o).unwrap_or(FLAT_HEIGHT_M);
        let depth = o.depth_m.unwrap_or(o.width_m);
        let centre = o.position_m;
        let [r, g, b] = o.rgb.map(|v| f32::from(v) / 255.0);
        markers.push(MarkerMsg {
            header: header.clone(),
            ns: "objects".into(),
            id,
            type_: MarkerMsg::CUBE,
            action: MarkerMsg::ADD,
            pose: PoseMsg {
                position: [centre[0], centre[1], 0.5 * height],
                orientation: yaw_quaternion(o.yaw_rad),
            },
            scale: [depth, o.width_m, height],
            color: ColorRgbaMsg {
                r,
                g,
                b,
                a: CUBE_ALPHA,
            },
            ..Default::default()
        });
        markers.push(MarkerMsg {
            header: header.clone(),
            ns: "labels".into(),
            id,
            type_: MarkerMsg::TEXT_VIEW_FACING,
            action: MarkerMsg::ADD,
            pose: PoseMsg {
                position: [centre[0], centre[1], height + LABEL_HEIGHT_M],
                orientation: [0.0, 0.0, 0.0, 1.0],
            },
            // Text markers use only scale z, the height of a capital letter.
            scale: [0.0, 0.0, LABEL_HEIGHT_M],
            color: ColorRgbaMsg {
                r: 1.0,
                g: 1.0,
                b: 1.0,
                a: 1.0,
            },
            text: object_label(o),
            ..Default::default()
        });
    }
    MarkerArrayMsg { markers }
}

/// The robot's path in `odom`: each pose on the floor (z = 0), stamped with its own time.
pub fn path_msg(poses: &[PathPose], stamp: Time) -> PathMsg {
    PathMsg {
        header: Header {
            stamp,
            frame_id: WORLD_FRAME.into(),
        },
        poses: poses
            .iter()
            .map(|p| PoseStampedMsg {
                header: Header {
                    stamp: Time::from_secs_f64(p.stamp_s),
                    frame_id: WORLD_FRAME.into(),
                },
                pose: PoseMsg {
                    position: [p.x, p.y, 0.0],
                    orientation: yaw_quaternion(p.yaw),
                },
            })
            .collect(),
    }
}

/// Writes the map as an MCAP file for Foxglove: [`TOPIC_POINTS`], [`TOPIC_OBJECTS`] and
/// [`TOPIC_PATH`], one message each, stamped and logged at `stamp_s` (seconds since the Unix
/// epoch, or since the log's start for a simulation).
pub fn write_map_mcap(
    path: &Path,
    points: &[MapPoint],
    objects: &[MapObject],
    path_poses: &[PathPose],
    stamp_s: f64,
) -> Result<(), OutputError> {
    let log = |source| OutputError::Log {
        path: path.to_path_buf(),
        source: Box::new(source),
    };
    let stamp = Time::from_secs_f64(stamp_s);
    let t = stamp.to_nanos();
    let mut w = LogWriter::create_atomic(path).map_err(log)?;
    w.write(TOPIC_POINTS, t, &map_cloud_msg(points, stamp))
        .map_err(log)?;
    w.write(TOPIC_OBJECTS, t, &object_markers(objects, stamp))
        .map_err(log)?;
    w.write(TOPIC_PATH, t, &path_msg(path_poses, stamp))
        .map_err(log)?;
    w.finish().map_err(log)
}

// ---------------------------------------------------------------------------------------------
// Overview PNG

/// What the overview shows; every slice may be empty.
#[derive(Debug, Clone, Copy)]
pub struct Overview<'a> {
    /// The robot's path, drawn as a line with an arrow at its last pose.
    pub path: &'a [PathPose],
    /// LiDAR points (x, y) in `odom`, drawn as small grey dots.
    pub scan_points: &'a [[f64; 2]],
    /// The map's objects, drawn as filled rectangles with labels.
    pub objects: &'a [MapObject],
    /// Ground-truth footprints (simulation), drawn as dashed outlines.
    pub truth: &'a [TruthFootprint],
}

/// An object's true footprint on the floor, `odom`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthFootprint {
    /// Centre of the footprint rectangle.
    pub position_m: [f64; 2],
    /// Direction the object's front faces, from +x.
    pub yaw_rad: f64,
    /// Extent across `yaw_rad` (along the front face).
    pub width_m: f64,
    /// Extent along `yaw_rad`.
    pub depth_m: f64,
    pub height_m: f64,
}

impl TruthFootprint {
    fn corners(&self) -> [[f64; 2]; 4] {
        let (s, c) = self.yaw_rad.sin_cos();
        let front = [
            self.position_m[0] + c * 0.5 * self.depth_m,
            self.position_m[1] + s * 0.5 * self.depth_m,
        ];
        rect_behind_face(front, self.yaw_rad, self.width_m, self.depth_m)
    }
}

/// Colours of the overview.
mod colour {
    use image::Rgb;
    pub const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);
    pub const GRID: Rgb<u8> = Rgb([228, 228, 228]);
    pub const AXIS: Rgb<u8> = Rgb([175, 175, 175]);
    pub const FRAME: Rgb<u8> = Rgb([90, 90, 90]);
    pub const TEXT: Rgb<u8> = Rgb([20, 20, 20]);
    pub const SCAN: Rgb<u8> = Rgb([150, 150, 150]);
    pub const PATH: Rgb<u8> = Rgb([25, 90, 220]);
    pub const TRUTH: Rgb<u8> = Rgb([220, 0, 160]);
    pub const OUTLINE: Rgb<u8> = Rgb([30, 30, 30]);
    pub const LEADER: Rgb<u8> = Rgb([120, 120, 120]);
}

/// Pixels per side of the plot area's longer side; the image adds the margins around it.
const PLOT_LONG_PX: f64 = 900.0;
/// The plot area's shorter side is at least this, so a long thin map still has room for the
/// legend and labels.
const PLOT_SHORT_MIN_PX: f64 = 420.0;
/// Least depth an object is drawn with, pixels.
const MIN_DEPTH_PX: f64 = 8.0;
const PAD_LEFT: i32 = 64;
const PAD_RIGHT: i32 = 24;
const PAD_TOP: i32 = 44;
const PAD_BOTTOM: i32 = 56;

/// World (x, y) to pixel, equal scale, x right and y up.
#[derive(Debug, Clone, Copy)]
struct View {
    x0: f64,
    y1: f64,
    px_per_m: f64,
}

impl View {
    fn px(&self, [x, y]: [f64; 2]) -> (f32, f32) {
        (
            (f64::from(PAD_LEFT) + (x - self.x0) * self.px_per_m) as f32,
            (f64::from(PAD_TOP) + (self.y1 - y) * self.px_per_m) as f32,
        )
    }
}

/// Writes [`render_overview`]'s image as a PNG.
pub fn write_overview_png(path: &Path, overview: &Overview<'_>) -> Result<(), OutputError> {
    crate::output_file::save_image_with_format(&render_overview(overview), path, ImageFormat::Png)
        .map_err(|source| OutputError::Image {
            path: path.to_path_buf(),
            source: Box::new(source),
        })
}

/// A top-down plot of the map in `odom`: about 1000 px on the long side, fitted to the data
/// with a margin, equal scale, x to the right and y up, a grid every metre with labelled
/// ticks (every 1, 2, 5, 10, ... m so the labels do not crowd), the path as a blue line with
/// an arrow at its last pose's heading (a circle marks the start), scan points as grey dots,
/// each object as a rectangle in its colour with a dark outline, its seen face drawn thick and
/// [`NOMINAL_DEPTH_M`] deep behind it (at least 8 px, so the colour shows at any scale),
/// labelled with [`object_label`] in a box joined to it by a grey leader line, placed clear of
/// other labels, the legend, the path and the objects where it can be; truth footprints as
/// dashed magenta outlines; a legend in the corner with the least data under it.
///
/// Text uses `font8x8`'s public-domain 8×8 bitmap font, drawn here pixel by pixel.
pub fn render_overview(ov: &Overview<'_>) -> RgbImage {
    let object_rects: Vec<[[f64; 2]; 4]> = ov.objects.iter().map(|o| object_rect(o, 0.0)).collect();
    let truth_rects: Vec<[[f64; 2]; 4]> = ov.truth.iter().map(|t| t.corners()).collect();

    // Extent of everything drawn.
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    let mut grow = |p: [f64; 2]| {
        if p[0].is_finite() && p[1].is_finite() {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
    };
    ov.path.iter().for_each(|p| grow([p.x, p.y]));
    ov.scan_points.iter().copied().for_each(&mut grow);
    object_rects.iter().flatten().copied().for_each(&mut grow);
    truth_rects.iter().flatten().copied().for_each(&mut grow);
    if lo[0] > hi[0] {
        lo = [-1.0, -1.0];
        hi = [1.0, 1.0];
    }
    // At least 2 m each way, then a margin for labels and the arrow.
    for k in 0..2 {
        let mid = 0.5 * (lo[k] + hi[k]);
        let half = (0.5 * (hi[k] - lo[k])).max(1.0);
        lo[k] = mid - half;
        hi[k] = mid + half;
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]);
    let margin = 0.4 + 0.06 * span;
    for k in 0..2 {
        lo[k] -= margin;
        hi[k] += margin;
    }
    let px_per_m = PLOT_LONG_PX / (hi[0] - lo[0]).max(hi[1] - lo[1]);
    for k in 0..2 {
        let need = PLOT_SHORT_MIN_PX / px_per_m;
        if hi[k] - lo[k] < need {
            let mid = 0.5 * (lo[k] + hi[k]);
            lo[k] = mid - 0.5 * need;
            hi[k] = mid + 0.5 * need;
        }
    }
    let plot_w = ((hi[0] - lo[0]) * px_per_m).round() as i32;
    let plot_h = ((hi[1] - lo[1]) * px_per_m).round() as i32;
    let view = View {
        x0: lo[0],
        y1: hi[1],
        px_per_m,
    };
    let (w, h) = (
        (PAD_LEFT + plot_w + PAD_RIGHT) as u32,
        (PAD_TOP + plot_h + PAD_BOTTOM) as u32,
    );
    let mut img = RgbImage::from_pixel(w, h, colour::BACKGROUND);
    let plot = Rect::at(PAD_LEFT, PAD_TOP).of_size(plot_w as u32, plot_h as u32);
    // Objects are drawn at least MIN_DEPTH_PX deep, so their colour shows at any scale.
    let min_depth = MIN_DEPTH_PX / px_per_m;
    let object_rects: Vec<[[f64; 2]; 4]> = ov
        .objects
        .iter()
        .map(|o| object_rect(o, min_depth))
        .collect();

    draw_grid(&mut img, &view, lo, hi, plot);

    // Scan points: 2×2 grey dots.
    for p in ov.scan_points {
        let (x, y) = view.px(*p);
        if x.is_finite() && y.is_finite() {
            draw_filled_rect_mut(
                &mut img,
                Rect::at(x.round() as i32 - 1, y.round() as i32 - 1).of_size(2, 2),
                colour::SCAN,
            );
        }
    }

    // Objects: filled rectangle, outline, thick seen face.
    for (o, rect) in ov.objects.iter().zip(&object_rects) {
        let pts = rect.map(|c| view.px(c));
        fill_polygon(&mut img, &pts, Rgb(o.rgb));
        for i in 0..4 {
            let (a, b) = (pts[i], pts[(i + 1) % 4]);
            draw_line_segment_mut(&mut img, a, b, colour::OUTLINE);
        }
        thick_line(&mut img, pts[0], pts[1], 2.0, colour::OUTLINE);
    }

    // Truth: dashed outlines.
    for rect in &truth_rects {
        let pts = rect.map(|c| view.px(c));
        for i in 0..4 {
            dashed_line(&mut img, pts[i], pts[(i + 1) % 4], 2.0, colour::TRUTH);
        }
    }

    // Path: line, start circle, arrow at the end.
    let path_px: Vec<(f32, f32)> = ov
        .path
        .iter()
        .filter(|p| p.x.is_finite() && p.y.is_finite())
        .map(|p| view.px([p.x, p.y]))
        .collect();
    for seg in path_px.windows(2) {
        thick_line(&mut img, seg[0], seg[1], 3.0, colour::PATH);
    }
    if let Some(&(x, y)) = path_px.first() {
        let c = (x.round() as i32, y.round() as i32);
        draw_hollow_circle_mut(&mut img, c, 6, colour::PATH);
        draw_hollow_circle_mut(&mut img, c, 5, colour::PATH);
    }
    if let (Some(&tip), Some(last)) = (
        path_px.last(),
        ov.path
            .iter()
            .rev()
            .find(|p| p.x.is_finite() && p.y.is_finite()),
    ) {
        let yaw = if last.yaw.is_finite() { last.yaw } else { 0.0 };
        draw_arrow_head(&mut img, tip, yaw, colour::PATH);
    }

    // Labels, placed where they overlap nothing placed before; then the legend.
    let mut taken: Vec<Rect> = Vec::new();
    let legend = legend_rect(ov, &view, plot);
    taken.push(legend);
    // Pixels labels should rather not cover: the path (every 4 px) and the objects' corners.
    let mut avoid: Vec<(f32, f32)> = Vec::new();
    for seg in path_px.windows(2) {
        let (a, b) = (seg[0], seg[1]);
        let n = ((b.0 - a.0).hypot(b.1 - a.1) / 4.0).ceil().clamp(1.0, 1e4) as usize;
        avoid.extend((0..=n).map(|k| {
            let t = k as f32 / n as f32;
            (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t)
        }));
    }
    for rect in object_rects.iter().chain(&truth_rects) {
        avoid.extend(rect.iter().map(|c| view.px(*c)));
    }
    for (o, rect) in ov.objects.iter().zip(&object_rects) {
        let pts = rect.map(|c| view.px(c));
        let label = object_label(o);
        draw_object_label(&mut img, &label, &pts, Rgb(o.rgb), plot, &mut taken, &avoid);
    }
    draw_legend(&mut img, legend, !ov.truth.is_empty());

    draw_frame_and_axes(&mut img, &view, lo, hi, plot);
    img
}

/// The tick step: the smallest of 1, 2, 5, 10, 20, 50, ... m that puts labels 48 px apart.
fn tick_step(px_per_m: f64) -> f64 {
    let mut step = 1.0;
    loop {
        for k in [1.0, 2.0, 5.0] {
            if k * step * px_per_m >= 48.0 {
                return k * step;
            }
        }
        step *= 10.0;
    }
}

fn draw_grid(img: &mut RgbImage, view: &View, lo: [f64; 2], hi: [f64; 2], plot: Rect) {
    // A line every metre, unless that is under 6 px apart: then one per tick.
    let step = if view.px_per_m >= 6.0 {
        1.0
    } else {
        tick_step(view.px_per_m)
    };
    let (top, bottom) = (plot.top() as f32, plot.bottom() as f32);
    let (left, right) = (plot.left() as f32, plot.right() as f32);
    let mut x = (lo[0] / step).ceil() * step;
    while x <= hi[0] {
        let (px, _) = view.px([x, 0.0]);
        let c = if x == 0.0 { colour::AXIS } else { colour::GRID };
        draw_line_segment_mut(img, (px, top), (px, bottom), c);
        x += step;
    }
    let mut y = (lo[1] / step).ceil() * step;
    while y <= hi[1] {
        let (_, py) = view.px([0.0, y]);
        let c = if y == 0.0 { colour::AXIS } else { colour::GRID };
        draw_line_segment_mut(img, (left, py), (right, py), c);
        y += step;
    }
}

fn draw_frame_and_axes(img: &mut RgbImage, view: &View, lo: [f64; 2], hi: [f64; 2], plot: Rect) {
    draw_hollow_rect_mut(img, plot, colour::FRAME);
    let step = tick_step(view.px_per_m);
    let fmt = |v: f64| {
        let v = (v / step).round() * step;
        if v == 0.0 {
            "0".to_string()
        } else {
            format!("{v}")
        }
    };
    let mut x = (lo[0] / step).ceil() * step;
    while x <= hi[0] + 1e-9 {
        let (px, _) = view.px([x, 0.0]);
        let px = px.round() as i32;
        draw_line_segment_mut(
            img,
            (px as f32, plot.bottom() as f32),
            (px as f32, plot.bottom() as f32 + 5.0),
            colour::FRAME,
        );
        let t = fmt(x);
        draw_text(
            img,
            px - text_width(&t, 2) / 2,
            plot.bottom() + 9,
            &t,
            2,
            colour::TEXT,
        );
        x += step;
    }
    let mut y = (lo[1] / step).ceil() * step;
    while y <= hi[1] + 1e-9 {
        let (_, py) = view.px([0.0, y]);
        let py = py.round() as i32;
        draw_line_segment_mut(
            img,
            (plot.left() as f32 - 5.0, py as f32),
            (plot.left() as f32, py as f32),
            colour::FRAME,
        );
        let t = fmt(y);
        draw_text(
            img,
            plot.left() - 8 - text_width(&t, 2),
            py - 8,
            &t,
            2,
            colour::TEXT,
        );
        y += step;
    }
    let xl = "x (m)";
    let cx = plot.left() + plot.width() as i32 / 2 - text_width(xl, 2) / 2;
    draw_text(img, cx, plot.bottom() + 31, xl, 2, colour::TEXT);
    draw_text(img, 4, PAD_TOP - 20, "y (m)", 2, colour::TEXT);
    let title = "Map, top view (odom), grid 1 m";
    let tx = plot.left() + plot.width() as i32 / 2 - text_width(title, 2) / 2;
    draw_text(img, tx.max(80), 8, title, 2, colour::TEXT);
}

/// The legend's entries: (sample kind, text).
fn legend_entries(with_truth: bool) -> Vec<(u8, &'static str)> {
    let mut v = vec![
        (0, "robot path (arrow: end)"),
        (1, "LiDAR scan points"),
        (2, "object (thick edge: seen face)"),
    ];
    if with_truth {
        v.push((3, "ground truth footprint"));
    }
    v.push((4, "pf: proportion factor"));
    v.push((4, "ray: pixel rays"));
    v
}

const LEGEND_LINE: i32 = 16;

/// The legend's box, in the plot corner with the least data under it.
fn legend_rect(ov: &Overview<'_>, view: &View, plot: Rect) -> Rect {
    let entries = legend_entries(!ov.truth.is_empty());
    let w = 36
        + entries
            .iter()
            .map(|(_, t)| text_width(t, 1))
            .max()
            .unwrap_or(0)
        + 10;
    let h = 10 + LEGEND_LINE * entries.len() as i32;
    let inset = 8;
    let corners = [
        (plot.right() - inset - w, plot.top() + inset),
        (plot.left() + inset, plot.top() + inset),
        (plot.right() - inset - w, plot.bottom() - inset - h),
        (plot.left() + inset, plot.bottom() - inset - h),
    ];
    let mut best = (usize::MAX, corners[0]);
    for &(x, y) in &corners {
        let r = Rect::at(x, y).of_size(w as u32, h as u32);
        let inside = |p: (f32, f32)| {
            let (px, py) = (p.0 as i32, p.1 as i32);
            px >= r.left() - 20
                && px <= r.right() + 20
                && py >= r.top() - 20
                && py <= r.bottom() + 20
        };
        // Objects and the path weigh more than single scan points.
        let mut n = ov
            .scan_points
            .iter()
            .filter(|p| inside(view.px(**p)))
            .count();
        n += 50
            * ov.path
                .iter()
                .filter(|p| inside(view.px([p.x, p.y])))
                .count();
        n += 500
            * ov.objects
                .iter()
                .filter(|o| inside(view.px(o.position_m)))
                .count();
        n += 500
            * ov.truth
                .iter()
                .filter(|t| inside(view.px(t.position_m)))
                .count();
        if n < best.0 {
            best = (n, (x, y));
        }
    }
    Rect::at(best.1.0, best.1.1).of_size(w as u32, h as u32)
}

fn draw_legend(img: &mut RgbImage, r: Rect, with_truth: bool) {
    draw_filled_rect_mut(img, r, Rgb([250, 250, 250]));
    draw_hollow_rect_mut(img, r, colour::FRAME);
    for (i, (kind, text)) in legend_entries(with_truth).into_iter().enumerate() {
        let y = r.top() + 6 + LEGEND_LINE * i as i32;
        let (sx, sy) = (r.left() + 8, y + 4);
        match kind {
            0 => {
                thick_line(
                    img,
                    (sx as f32, sy as f32),
                    (sx as f32 + 18.0, sy as f32),
                    3.0,
                    colour::PATH,
                );
                draw_arrow_head(img, (sx as f32 + 24.0, sy as f32), 0.0, colour::PATH);
            }
            1 => {
                for k in 0..4 {
                    let x = sx + 2 + 6 * k;
                    draw_filled_rect_mut(
                        img,
                        Rect::at(x, sy - 1 + (k % 2)).of_size(2, 2),
                        colour::SCAN,
                    );
                }
            }
            2 => {
                let rect = Rect::at(sx, sy - 4).of_size(22, 9);
                draw_filled_rect_mut(img, rect, Rgb([230, 150, 40]));
                draw_hollow_rect_mut(img, rect, colour::OUTLINE);
                thick_line(
                    img,
                    (sx as f32, sy as f32 + 4.0),
                    (sx as f32 + 21.0, sy as f32 + 4.0),
                    3.0,
                    colour::OUTLINE,
                );
            }
            3 => {
                let (x0, y0, x1, y1) = (
                    sx as f32,
                    sy as f32 - 4.0,
                    sx as f32 + 22.0,
                    sy as f32 + 5.0,
                );
                for (a, b) in [
                    ((x0, y0), (x1, y0)),
                    ((x1, y0), (x1, y1)),
                    ((x1, y1), (x0, y1)),
                    ((x0, y1), (x0, y0)),
                ] {
                    dashed_line(img, a, b, 2.0, colour::TRUTH);
                }
            }
            _ => {}
        }
        draw_text(img, r.left() + 36, y, text, 1, colour::TEXT);
    }
}

/// Draws an object's label in a box next to its rectangle: to the right, left, above or below,
/// then further out, wherever it overlaps no earlier label, the legend, or the plot's edge; a
/// leader line joins a label that had to move away.
fn draw_object_label(
    img: &mut RgbImage,
    text: &str,
    pts: &[(f32, f32); 4],
    rgb: Rgb<u8>,
    plot: Rect,
    taken: &mut Vec<Rect>,
    avoid: &[(f32, f32)],
) {
    let (w, h) = (text_width(text, 1) + 16, 8 + 6);
    let min_x = pts.iter().map(|p| p.0).fold(f32::INFINITY, f32::min) as i32;
    let max_x = pts.iter().map(|p| p.0).fold(f32::NEG_INFINITY, f32::max) as i32;
    let min_y = pts.iter().map(|p| p.1).fold(f32::INFINITY, f32::min) as i32;
    let max_y = pts.iter().map(|p| p.1).fold(f32::NEG_INFINITY, f32::max) as i32;
    let (cx, cy) = ((min_x + max_x) / 2, (min_y + max_y) / 2);
    let gap = 6;
    let mut candidates = Vec::new();
    // Centred above or below first (unambiguous for objects along a wall), then beside, then
    // the diagonals; each ring one label height further out.
    for ring in 0..8 {
        let d = gap + ring * (h + 4);
        candidates.push((cx - w / 2, min_y - d - h));
        candidates.push((cx - w / 2, max_y + d));
        candidates.push((max_x + d, cy - h / 2));
        candidates.push((min_x - d - w, cy - h / 2));
        candidates.push((max_x + d, min_y - d - h));
        candidates.push((max_x + d, max_y + d));
        candidates.push((min_x - d - w, min_y - d - h));
        candidates.push((min_x - d - w, max_y + d));
    }
    let fits = |r: &Rect| {
        r.left() >= plot.left() + 2
            && r.right() <= plot.right() - 2
            && r.top() >= plot.top() + 2
            && r.bottom() <= plot.bottom() - 2
            && taken.iter().all(|t| t.intersect(*r).is_none())
    };
    let clear = |r: &Rect| {
        !avoid.iter().any(|p| {
            let (x, y) = (p.0.round() as i32, p.1.round() as i32);
            x >= r.left() - 2 && x <= r.right() + 2 && y >= r.top() - 2 && y <= r.bottom() + 2
        })
    };
    let rects = candidates
        .iter()
        .map(|&(x, y)| Rect::at(x, y).of_size(w as u32, h as u32));
    let chosen =
        (rects.clone().find(|r| fits(r) && clear(r))).or_else(|| rects.clone().find(|r| fits(r)));
    let chosen = chosen.unwrap_or_else(|| {
        // Nowhere free: the first candidate, kept inside the plot.
        let (x, y) = candidates[0];
        let x = x.clamp(plot.left() + 2, (plot.right() - 2 - w).max(plot.left() + 2));
        let y = y.clamp(plot.top() + 2, (plot.bottom() - 2 - h).max(plot.top() + 2));
        Rect::at(x, y).of_size(w as u32, h as u32)
    });
    // A leader line from the label's nearest point to the object's bounding box.
    let lx = cx.clamp(chosen.left(), chosen.right());
    let ly = cy.clamp(chosen.top(), chosen.bottom());
    let (ox, oy) = (lx.clamp(min_x, max_x), ly.clamp(min_y, max_y));
    if (lx - ox).abs() + (ly - oy).abs() > 3 {
        let (a, b) = ((lx as f32, ly as f32), (ox as f32, oy as f32));
        draw_line_segment_mut(img, a, b, colour::LEADER);
    }
    draw_filled_rect_mut(img, chosen, Rgb([255, 255, 255]));
    draw_hollow_rect_mut(img, chosen, colour::OUTLINE);
    // A swatch of the object's colour on the left edge ties label and object together.
    draw_filled_rect_mut(
        img,
        Rect::at(chosen.left() + 1, chosen.top() + 1).of_size(7, (h - 2) as u32),
        rgb,
    );
    draw_text(
        img,
        chosen.left() + 11,
        chosen.top() + 3,
        text,
        1,
        colour::TEXT,
    );
    taken.push(chosen);
}

/// Fills a convex polygon given in pixels (any vertex count ≥ 3); degenerate ones become a
/// line, so a tiny object still shows.
fn fill_polygon(img: &mut RgbImage, pts: &[(f32, f32)], c: Rgb<u8>) {
    if pts.iter().any(|p| !p.0.is_finite() || !p.1.is_finite()) {
        return;
    }
    let mut poly: Vec<Point<i32>> = Vec::with_capacity(pts.len());
    for p in pts {
        let q = Point::new(p.0.round() as i32, p.1.round() as i32);
        if poly.last() != Some(&q) {
            poly.push(q);
        }
    }
    while poly.len() > 1 && poly.first() == poly.last() {
        poly.pop();
    }
    if poly.len() >= 3 {
        draw_polygon_mut(img, &poly, c);
    } else if let (Some(a), Some(b)) = (pts.first(), pts.get(pts.len() / 2)) {
        draw_line_segment_mut(img, *a, *b, c);
    }
}

/// A line `width` px wide, with round ends.
fn thick_line(img: &mut RgbImage, a: (f32, f32), b: (f32, f32), width: f32, c: Rgb<u8>) {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len = (dx * dx + dy * dy).sqrt();
    if !len.is_finite() {
        return;
    }
    let r = 0.5 * width;
    if len >= 0.5 {
        let (nx, ny) = (-dy / len * r, dx / len * r);
        fill_polygon(
            img,
            &[
                (a.0 + nx, a.1 + ny),
                (b.0 + nx, b.1 + ny),
                (b.0 - nx, b.1 - ny),
                (a.0 - nx, a.1 - ny),
            ],
            c,
        );
    }
    if width >= 2.5 {
        let ri = (r - 0.5).round().max(1.0) as i32;
        for p in [a, b] {
            draw_filled_circle_mut(img, (p.0.round() as i32, p.1.round() as i32), ri, c);
        }
    }
}

/// A dashed line: 7 px on, 5 px off.
fn dashed_line(img: &mut RgbImage, a: (f32, f32), b: (f32, f32), width: f32, c: Rgb<u8>) {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len = (dx * dx + dy * dy).sqrt();
    if !len.is_finite() || len < 0.5 {
        return;
    }
    let (ux, uy) = (dx / len, dy / len);
    let mut s = 0.0;
    while s < len {
        let e = (s + 7.0).min(len);
        thick_line(
            img,
            (a.0 + ux * s, a.1 + uy * s),
            (a.0 + ux * e, a.1 + uy * e),
            width,
            c,
        );
        s += 12.0;
    }
}

/// A filled arrow head with its tip at `tip`, pointing along world `yaw` (y up).
fn draw_arrow_head(img: &mut RgbImage, tip: (f32, f32), yaw: f64, c: Rgb<u8>) {
    // Image y points down: world direction (cos, sin) is pixel (cos, -sin).
    let (s, co) = yaw.sin_cos();
    let (ux, uy) = (co as f32, -s as f32);
    let (len, half) = (16.0, 7.0);
    let base = (tip.0 - ux * len, tip.1 - uy * len);
    fill_polygon(
        img,
        &[
            tip,
            (base.0 - uy * half, base.1 + ux * half),
            (base.0 + uy * half, base.1 - ux * half),
        ],
        c,
    );
}

/// Width in pixels of `text` at `scale` (8 px per character at scale 1).
fn text_width(text: &str, scale: i32) -> i32 {
    8 * scale * text.chars().count() as i32
}

/// The glyph of `ch`: font8x8's, except a lowercase `m` with arches (font8x8's, from the IBM
/// PC font, reads as a Cyrillic "м" in "1.10 m"); characters outside ASCII show as `?`.
fn glyph(ch: char) -> [u8; 8] {
    match ch {
        'm' => [0x00, 0x00, 0x37, 0x6B, 0x6B, 0x6B, 0x6B, 0x00],
        c if c.is_ascii() => font8x8::legacy::BASIC_LEGACY[c as usize],
        _ => font8x8::legacy::BASIC_LEGACY[b'?' as usize],
    }
}

/// Draws `text` with its top-left corner at (x, y), 8×8 glyphs scaled by `scale`; at scale 1
/// each glyph is drawn twice, one pixel apart, so small text stays legible. Pixels outside
/// the image are skipped.
fn draw_text(img: &mut RgbImage, x: i32, y: i32, text: &str, scale: i32, c: Rgb<u8>) {
    let (w, h) = (img.width() as i32, img.height() as i32);
    let bold = i32::from(scale == 1);
    for (i, ch) in text.chars().enumerate() {
        let glyph = glyph(ch);
        let gx = x + 8 * scale * i as i32;
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits >> col & 1 == 0 {
                    continue;
                }
                for sy in 0..scale {
                    for sx in 0..scale + bold {
                        let (px, py) = (gx + col * scale + sx, y + row as i32 * scale + sy);
                        if px >= 0 && py >= 0 && px < w && py < h {
                            img.put_pixel(px as u32, py as u32, c);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::log::msgs::RosMessage;
    use crate::map::{ObjectSpread, PointSource};
    use std::collections::BTreeMap;
    use std::f64::consts::FRAC_PI_2;

    /// A fresh folder under the system temp dir for one test.
    fn temp_dir(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("lidarcam-map-output-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn points() -> Vec<MapPoint> {
        let mut v = Vec::new();
        for i in 0..40 {
            let a = f64::from(i) * 0.1;
            v.push(MapPoint {
                xyz: [2.0 + a.cos(), a.sin() - 0.5, 0.0],
                rgb: [200, 200, 200],
                source: PointSource::Lidar,
            });
        }
        for i in 0..25 {
            v.push(MapPoint {
                xyz: [3.0, 0.1 * f64::from(i % 5), 0.05 * f64::from(i / 5)],
                rgb: [230, (i * 10) as u8, 20],
                source: PointSource::Virtual,
            });
        }
        v
    }

    fn objects() -> Vec<MapObject> {
        vec![
            MapObject {
                id: 3,
                position_m: [3.0, 0.2],
                yaw_rad: std::f64::consts::PI,
                width_m: 0.6,
                depth_m: None,
                height_m: Some(1.1),
                height_ray_m: Some(1.09),
                height_method: HeightMethod::ProportionFactor,
                frames_seen: 12,
                spread: ObjectSpread {
                    position_m: 0.01,
                    yaw_rad: 0.02,
                    width_m: 0.03,
                    height_m: Some(0.004),
                    height_ray_m: Some(0.006),
                },
                rgb: [220, 60, 40],
            },
            MapObject {
                id: 7,
                position_m: [1.0, 2.5],
                yaw_rad: -1.2,
                width_m: 0.4,
                depth_m: None,
                height_m: None,
                height_ray_m: Some(0.75),
                height_method: HeightMethod::Ray,
                frames_seen: 4,
                spread: ObjectSpread {
                    position_m: 0.02,
                    yaw_rad: 0.05,
                    width_m: 0.01,
                    height_m: None,
                    height_ray_m: Some(0.01),
                },
                rgb: [40, 170, 60],
            },
            MapObject {
                id: 11,
                position_m: [-0.5, -1.5],
                yaw_rad: 0.6,
                width_m: 0.8,
                depth_m: None,
                height_m: None,
                height_ray_m: None,
                height_method: HeightMethod::None,
                frames_seen: 1,
                spread: ObjectSpread::default(),
                rgb: [60, 80, 200],
            },
        ]
    }

    fn path_poses() -> Vec<PathPose> {
        (0..30)
            .map(|i| {
                let t = f64::from(i) * 0.1;
                PathPose {
                    stamp_s: 100.0 + t,
                    x: -1.0 + t * 0.8,
                    y: 0.3 * (t * 1.5).sin(),
                    yaw: (0.45 * (t * 1.5).cos()).atan(),
                }
            })
            .collect()
    }

    fn truth() -> Vec<TruthFootprint> {
        vec![
            TruthFootprint {
                position_m: [3.2, 0.2],
                yaw_rad: std::f64::consts::PI,
                width_m: 0.6,
                depth_m: 0.4,
                height_m: 1.1,
            },
            TruthFootprint {
                position_m: [1.1, 2.75],
                yaw_rad: -1.2,
                width_m: 0.45,
                depth_m: 0.5,
                height_m: 0.75,
            },
        ]
    }

    /// Splits a PLY or PCD file at the end of its header line `end`.
    fn split_header<'a>(bytes: &'a [u8], end: &str) -> (Vec<String>, &'a [u8]) {
        let mut lines = Vec::new();
        let mut pos = 0;
        loop {
            let nl = pos + bytes[pos..].iter().position(|&b| b == b'\n').unwrap();
            let line = std::str::from_utf8(&bytes[pos..nl]).unwrap().to_string();
            pos = nl + 1;
            let done = line.starts_with(end);
            lines.push(line);
            if done {
                return (lines, &bytes[pos..]);
            }
        }
    }

    fn f32_at(b: &[u8], at: usize) -> f32 {
        f32::from_le_bytes(b[at..at + 4].try_into().unwrap())
    }

    #[test]
    fn ply_has_xyz_colour_and_source() {
        let dir = temp_dir("ply");
        let file = dir.join("map.ply");
        let pts = points();
        write_map_ply(&file, &pts).unwrap();
        let bytes = std::fs::read(&file).unwrap();
        let (header, data) = split_header(&bytes, "end_header");
        assert_eq!(header[0], "ply");
        assert_eq!(header[1], "format binary_little_endian 1.0");
        let props: Vec<&str> = header
            .iter()
            .filter_map(|l| l.strip_prefix("property "))
            .collect();
        assert_eq!(
            props,
            [
                "float x",
                "float y",
                "float z",
                "uchar red",
                "uchar green",
                "uchar blue",
                "uchar source"
            ]
        );
        assert!(header.contains(&format!("element vertex {}", pts.len())));
        // Records: x y z (f32 each), red green blue, source: 16 bytes.
        assert_eq!(data.len(), pts.len() * 16);
        for (p, rec) in pts.iter().zip(data.chunks(16)) {
            for k in 0..3 {
                assert_eq!(f32_at(rec, 4 * k), p.xyz[k] as f32);
            }
            assert_eq!(&rec[12..15], &p.rgb);
            assert_eq!(rec[15], p.source as u8);
        }
        assert!(data.chunks(16).any(|r| r[15] == 0) && data.chunks(16).any(|r| r[15] == 1));
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn pcd_has_packed_rgb_and_source() {
        let dir = temp_dir("pcd");
        let file = dir.join("map.pcd");
        let pts = points();
        write_map_pcd(&file, &pts).unwrap();
        let bytes = std::fs::read(&file).unwrap();
        let (header, data) = split_header(&bytes, "DATA");
        let get = |key: &str| {
            header
                .iter()
                .find_map(|l| l.strip_prefix(&format!("{key} ")))
                .unwrap_or_else(|| panic!("no {key}"))
                .to_string()
        };
        assert_eq!(get("VERSION"), "0.7");
        assert_eq!(get("FIELDS"), "x y z rgb source");
        assert_eq!(get("SIZE"), "4 4 4 4 1");
        assert_eq!(get("TYPE"), "F F F F U");
        assert_eq!(get("COUNT"), "1 1 1 1 1");
        assert_eq!(get("WIDTH"), pts.len().to_string());
        assert_eq!(get("HEIGHT"), "1");
        assert_eq!(get("POINTS"), pts.len().to_string());
        assert_eq!(get("DATA"), "binary");
        assert_eq!(data.len(), pts.len() * 17);
        for (p, rec) in pts.iter().zip(data.chunks(17)) {
            for k in 0..3 {
                assert_eq!(f32_at(rec, 4 * k), p.xyz[k] as f32);
            }
            let packed = u32::from_le_bytes(rec[12..16].try_into().unwrap());
            let [r, g, b] = p.rgb;
            assert_eq!(
                packed,
                (u32::from(r) << 16) | (u32::from(g) << 8) | u32::from(b)
            );
            assert_eq!(rec[16], p.source as u8);
        }
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn csv_rows_read_back() {
        let dir = temp_dir("csv");
        let file = dir.join("objects.csv");
        let objs = objects();
        write_objects_csv(&file, &objs).unwrap();
        let text = std::fs::read_to_string(&file).unwrap();
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        assert_eq!(header.len(), 14);
        assert_eq!(header.join(","), OBJECTS_CSV_HEADER);
        let rows: Vec<BTreeMap<&str, &str>> = lines
            .map(|l| header.iter().copied().zip(l.split(',')).collect())
            .collect();
        assert_eq!(rows.len(), objs.len());
        let num = |s: &str| -> Option<f64> {
            if s.is_empty() {
                None
            } else {
                Some(s.parse().unwrap())
            }
        };
        for (o, row) in objs.iter().zip(&rows) {
            assert_eq!(row.len(), 14);
            assert_eq!(row["id"], o.id.to_string());
            assert_eq!(num(row["x_m"]), Some(o.position_m[0]));
            assert_eq!(num(row["y_m"]), Some(o.position_m[1]));
            assert_eq!(num(row["yaw_rad"]), Some(o.yaw_rad));
            assert_eq!(num(row["width_m"]), Some(o.width_m));
            assert_eq!(num(row["height_m"]), o.height_m);
            assert_eq!(num(row["height_ray_m"]), o.height_ray_m);
            // The method as JSON names it.
            let json = serde_json::to_value(o.height_method).unwrap();
            assert_eq!(row["height_method"], json.as_str().unwrap());
            assert_eq!(row["frames_seen"], o.frames_seen.to_string());
            assert_eq!(num(row["spread_position_m"]), Some(o.spread.position_m));
            assert_eq!(num(row["spread_yaw_rad"]), Some(o.spread.yaw_rad));
            assert_eq!(num(row["spread_width_m"]), Some(o.spread.width_m));
            assert_eq!(num(row["spread_height_m"]), o.spread.height_m);
            assert_eq!(num(row["spread_height_ray_m"]), o.spread.height_ray_m);
        }
        assert_eq!(rows[1]["height_m"], "");
        assert_eq!(rows[2]["height_method"], "none");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn json_reads_back_as_the_objects_serialise() {
        let dir = temp_dir("json");
        let file = dir.join("objects.json");
        let objs = objects();
        write_objects_json(&file, &objs).unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        assert_eq!(v["frame"], "odom");
        assert_eq!(v["objects"], serde_json::to_value(&objs).unwrap());
        assert_eq!(v["objects"][0]["height_method"], "proportion-factor");
        assert_eq!(v["objects"][1]["height_m"], serde_json::Value::Null);
        assert_eq!(v.as_object().unwrap().len(), 2);
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn errors_name_the_file() {
        let dir = temp_dir("err");
        let bad = dir.join("no-such-dir").join("x.csv");
        let err = write_objects_csv(&bad, &objects()).unwrap_err();
        assert_eq!(err.path(), bad);
        assert!(err.to_string().contains("no-such-dir"), "{err}");
        for err in [
            write_map_ply(&dir.join("no-such-dir/m.ply"), &points()).unwrap_err(),
            write_map_pcd(&dir.join("no-such-dir/m.pcd"), &points()).unwrap_err(),
            write_objects_json(&dir.join("no-such-dir/o.json"), &objects()).unwrap_err(),
            write_map_mcap(&dir.join("no-such-dir/m.mcap"), &[], &[], &[], 0.0).unwrap_err(),
            write_overview_png(
                &dir.join("no-such-dir/o.png"),
                &Overview {
                    path: &[],
                    scan_points: &[],
                    objects: &[],
                    truth: &[],
                },
            )
            .unwrap_err(),
        ] {
            assert!(err.to_string().contains("no-such-dir"), "{err}");
        }
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn mcap_reads_back_with_the_mcap_crate() {
        let dir = temp_dir("mcap");
        let file = dir.join("map.mcap");
        let (pts, objs, poses) = (points(), objects(), path_poses());
        let stamp_s = 1_700_000_000.25;
        write_map_mcap(&file, &pts, &objs, &poses, stamp_s).unwrap();
        let bytes = std::fs::read(&file).unwrap();

        let mut seen = BTreeMap::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            let ch = &m.channel;
            let schema = ch.schema.as_ref().expect("every channel has a schema");
            // The rules tools/check_mcap_ros2.py checks: cdr channels carry QoS metadata and
            // a ros2msg schema.
            assert_eq!(ch.message_encoding, "cdr", "{}", ch.topic);
            assert!(
                ch.metadata.contains_key("offered_qos_profiles"),
                "{}",
                ch.topic
            );
            assert_eq!(schema.encoding, "ros2msg", "{}", ch.topic);
            assert_eq!(m.log_time, Time::from_secs_f64(stamp_s).to_nanos());
            let text = std::str::from_utf8(&schema.data).unwrap();
            match ch.topic.as_str() {
                TOPIC_POINTS => {
                    assert_eq!(schema.name, "sensor_msgs/msg/PointCloud2");
                    assert_eq!(text, PointCloud2Msg::ros2_definition());
                    let msg = PointCloud2Msg::from_cdr(&m.data).unwrap();
                    assert_eq!(msg.header.frame_id, "odom");
                    assert_eq!(msg.header.stamp, Time::new(1_700_000_000, 250_000_000));
                    assert_eq!((msg.height, msg.width), (1, pts.len() as u32));
                    let names: Vec<(&str, u32, u8)> = msg
                        .fields
                        .iter()
                        .map(|f| (f.name.as_str(), f.offset, f.datatype))
                        .collect();
                    assert_eq!(
                        names,
                        [
                            ("x", 0, PointFieldMsg::FLOAT32),
                            ("y", 4, PointFieldMsg::FLOAT32),
                            ("z", 8, PointFieldMsg::FLOAT32),
                            ("rgb", 12, PointFieldMsg::FLOAT32),
                            ("source", 16, PointFieldMsg::UINT8)
                        ]
                    );
                    assert!(msg.is_dense && !msg.is_bigendian);
                    let step = msg.point_step as usize;
                    assert_eq!(msg.row_step as usize, step * pts.len());
                    assert_eq!(msg.data.len(), step * pts.len());
                    for (p, rec) in pts.iter().zip(msg.data.chunks(step)) {
                        for k in 0..3 {
                            assert_eq!(f32_at(rec, 4 * k), p.xyz[k] as f32);
                        }
                        let bits = f32_at(rec, 12).to_bits();
                        assert_eq!(bits.to_be_bytes(), [0, p.rgb[0], p.rgb[1], p.rgb[2]]);
                        assert_eq!(rec[16], p.source as u8);
                    }
                }
                TOPIC_OBJECTS => {
                    assert_eq!(schema.name, "visualization_msgs/msg/MarkerArray");
                    assert_eq!(text, MarkerArrayMsg::ros2_definition());
                    let msg = MarkerArrayMsg::from_cdr(&m.data).unwrap();
                    assert_eq!(msg.markers.len(), 2 * objs.len());
                    for (o, pair) in objs.iter().zip(msg.markers.chunks(2)) {
                        let (cube, label) = (&pair[0], &pair[1]);
                        assert_eq!(cube.header.frame_id, "odom");
                        assert_eq!((cube.type_, cube.id), (MarkerMsg::CUBE, o.id as i32));
                        assert_eq!(label.type_, MarkerMsg::TEXT_VIEW_FACING);
                        assert_eq!((cube.ns.as_str(), label.ns.as_str()), ("objects", "labels"));
                        let h = chosen_height(o).unwrap_or(FLAT_HEIGHT_M);
                        assert_eq!(cube.scale, [o.width_m, o.width_m, h]);
                        assert!((cube.pose.position[2] - h / 2.0).abs() < 1e-12);
                        // The cube stands centred over the object's position.
                        let q = cube.pose.orientation;
                        let yaw = 2.0 * q[2].atan2(q[3]);
                        assert!((cube.pose.position[0] - o.position_m[0]).abs() < 1e-9);
                        assert!((cube.pose.position[1] - o.position_m[1]).abs() < 1e-9);
                        assert!((yaw - o.yaw_rad).sin().abs() < 1e-9);
                        let c = cube.color;
                        assert_eq!([c.r, c.g, c.b], o.rgb.map(|v| f32::from(v) / 255.0));
                        assert!(c.a > 0.0 && c.a < 1.0);
                        assert_eq!(label.text, object_label(o));
                        assert!(label.pose.position[2] > h);
                    }
                    assert_eq!(msg.markers[0].text, "");
                    assert_eq!(msg.markers[1].text, "3: 1.10 m (pf) / 1.09 m (ray)");
                    assert_eq!(msg.markers[3].text, "7: 0.75 m (ray)");
                    assert_eq!(msg.markers[5].text, "11: no height");
                    assert_eq!(msg.markers[4].scale[2], FLAT_HEIGHT_M);
                }
                TOPIC_PATH => {
                    assert_eq!(schema.name, "nav_msgs/msg/Path");
                    assert_eq!(text, PathMsg::ros2_definition());
                    let msg = PathMsg::from_cdr(&m.data).unwrap();
                    assert_eq!(msg.header.frame_id, "odom");
                    assert_eq!(msg.poses.len(), poses.len());
                    for (p, ps) in poses.iter().zip(&msg.poses) {
                        assert_eq!(ps.pose.position, [p.x, p.y, 0.0]);
                        let q = ps.pose.orientation;
                        assert!((2.0 * q[2].atan2(q[3]) - p.yaw).abs() < 1e-12);
                        assert!((ps.header.stamp.to_secs_f64() - p.stamp_s).abs() < 1e-6);
                    }
                }
                other => panic!("unexpected topic {other}"),
            }
            *seen.entry(ch.topic.clone()).or_insert(0) += 1;
        }
        let want: BTreeMap<String, i32> = [TOPIC_OBJECTS, TOPIC_PATH, TOPIC_POINTS]
            .iter()
            .map(|t| (t.to_string(), 1))
            .collect();
        assert_eq!(seen, want);
        // Keep a copy for an external check (tools/check_mcap_ros2.py), when asked to.
        if let Ok(keep) = std::env::var("LIDARCAM_KEEP_TEST_OUTPUT") {
            std::fs::copy(&file, Path::new(&keep).join("map.mcap")).unwrap();
        }
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn mcap_with_nothing_in_it_still_has_the_three_topics() {
        let dir = temp_dir("mcap-empty");
        let file = dir.join("empty.mcap");
        write_map_mcap(&file, &[], &[], &[], 5.0).unwrap();
        let bytes = std::fs::read(&file).unwrap();
        let topics: Vec<String> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| m.unwrap().channel.topic.clone())
            .collect();
        assert_eq!(topics.len(), 3);
        std::fs::remove_dir_all(dir).unwrap();
    }

    fn count_colour(img: &RgbImage, c: [u8; 3]) -> usize {
        img.pixels().filter(|p| p.0 == c).count()
    }

    #[test]
    fn overview_png_shows_objects_path_and_truth() {
        let dir = temp_dir("png");
        let file = dir.join("overview.png");
        let (objs, poses, tr) = (objects(), path_poses(), truth());
        let scan: Vec<[f64; 2]> = points()
            .iter()
            .filter(|p| p.source == PointSource::Lidar)
            .map(|p| [p.xyz[0], p.xyz[1]])
            .chain((0..200).map(|i| {
                let a = f64::from(i) * 0.0314;
                [0.5 + 4.0 * a.cos(), 0.5 + 3.0 * a.sin()]
            }))
            .collect();
        let ov = Overview {
            path: &poses,
            scan_points: &scan,
            objects: &objs,
            truth: &tr,
        };
        write_overview_png(&file, &ov).unwrap();
        let img = image::open(&file).unwrap().to_rgb8();
        let long = img.width().max(img.height());
        assert!(
            (900..=1100).contains(&long),
            "{}x{}",
            img.width(),
            img.height()
        );
        // The scan circle is 8 m × 6 m: equal scale keeps the image wider than tall.
        assert!(img.width() > img.height());
        for o in &objs {
            assert!(count_colour(&img, o.rgb) > 20, "object {} colour", o.id);
        }
        assert!(count_colour(&img, colour::PATH.0) > 100);
        assert!(count_colour(&img, colour::TRUTH.0) > 50);
        assert!(count_colour(&img, colour::SCAN.0) > 200);
        // Each object's colour sits in one compact patch (its rectangle and label swatch).
        for o in &objs {
            let hits: Vec<(u32, u32)> = img
                .enumerate_pixels()
                .filter(|(_, _, p)| p.0 == o.rgb)
                .map(|(x, y, _)| (x, y))
                .collect();
            let span_x =
                hits.iter().map(|h| h.0).max().unwrap() - hits.iter().map(|h| h.0).min().unwrap();
            let span_y =
                hits.iter().map(|h| h.1).max().unwrap() - hits.iter().map(|h| h.1).min().unwrap();
            assert!(
                span_x < 400 && span_y < 400,
                "object {}: {span_x} x {span_y}",
                o.id
            );
        }
        if let Ok(keep) = std::env::var("LIDARCAM_KEEP_TEST_OUTPUT") {
            std::fs::copy(&file, Path::new(&keep).join("overview.png")).unwrap();
        }
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn overview_of_a_long_corridor() {
        // 24 m × 4 m, a dozen objects along both walls, a path down the middle.
        let mut scan = Vec::new();
        for i in 0..2400 {
            let x = f64::from(i) * 0.01;
            scan.push([x, 2.0 + 0.01 * (x * 7.0).sin()]);
            scan.push([x, -2.0]);
        }
        let objs: Vec<MapObject> = (0..12)
            .map(|i| {
                let left = i % 2 == 0;
                let x = 1.0 + 1.9 * f64::from(i);
                MapObject {
                    id: i as usize,
                    position_m: [x, if left { 1.7 } else { -1.7 }],
                    yaw_rad: if left { -FRAC_PI_2 } else { FRAC_PI_2 },
                    width_m: 0.5 + 0.05 * f64::from(i),
                    depth_m: None,
                    height_m: (i % 3 != 0).then_some(0.5 + 0.1 * f64::from(i)),
                    height_ray_m: Some(0.52 + 0.1 * f64::from(i)),
                    height_method: if i % 3 != 0 {
                        HeightMethod::ProportionFactor
                    } else {
                        HeightMethod::Ray
                    },
                    frames_seen: 5,
                    spread: ObjectSpread::default(),
                    rgb: [
                        (40 + 17 * i) as u8,
                        (200 - 13 * i) as u8,
                        (90 + 11 * i) as u8,
                    ],
                }
            })
            .collect();
        let poses: Vec<PathPose> = (0..220)
            .map(|i| PathPose {
                stamp_s: f64::from(i) * 0.1,
                x: 0.1 * f64::from(i),
                y: 0.2 * (0.05 * f64::from(i)).sin(),
                yaw: 0.0,
            })
            .collect();
        let img = render_overview(&Overview {
            path: &poses,
            scan_points: &scan,
            objects: &objs,
            truth: &[],
        });
        let long = img.width().max(img.height());
        assert!(
            (900..=1100).contains(&long),
            "{}x{}",
            img.width(),
            img.height()
        );
        assert!(img.width() > img.height() * 3 / 2);
        for o in &objs {
            assert!(count_colour(&img, o.rgb) > 10, "object {}", o.id);
        }
        if let Ok(keep) = std::env::var("LIDARCAM_KEEP_TEST_OUTPUT") {
            img.save(Path::new(&keep).join("corridor.png")).unwrap();
        }
    }

    #[test]
    fn overview_of_nothing_or_one_point_is_a_sane_image() {
        for scan in [vec![], vec![[5.0, 5.0]], vec![[0.0, 0.0], [100.0, 0.5]]] {
            let img = render_overview(&Overview {
                path: &[],
                scan_points: &scan,
                objects: &[],
                truth: &[],
            });
            let long = img.width().max(img.height());
            assert!(
                (900..=1100).contains(&long),
                "{}x{}",
                img.width(),
                img.height()
            );
            assert!(img.width().min(img.height()) >= 400);
        }
    }

    #[test]
    fn labels_and_heights() {
        let objs = objects();
        assert_eq!(object_label(&objs[0]), "3: 1.10 m (pf) / 1.09 m (ray)");
        assert_eq!(chosen_height(&objs[0]), Some(1.1));
        assert_eq!(chosen_height(&objs[1]), Some(0.75));
        assert_eq!(chosen_height(&objs[2]), None);
        for m in [
            HeightMethod::ProportionFactor,
            HeightMethod::Ray,
            HeightMethod::None,
        ] {
            assert_eq!(
                serde_json::to_value(m).unwrap().as_str().unwrap(),
                height_method_name(m)
            );
        }
    }
}
