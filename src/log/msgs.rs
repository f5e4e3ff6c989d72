//! ROS message types for the sensor logs, each encodable in two wire formats:
//!
//! - **ROS 2 CDR** (what rosbag2 and MCAP `cdr` channels hold): little-endian, a 4-byte
//!   encapsulation header `00 01 00 00`, every primitive aligned to its own size counted from the
//!   byte after that header, strings as `u32` length *including* a terminating NUL + bytes + NUL,
//!   sequences as `u32` count + elements, fixed arrays without a count.
//! - **ROS 1** (what ROS 1 bags hold): little-endian, no alignment, strings as `u32` length +
//!   bytes (no NUL), variable arrays as `u32` count + elements, fixed arrays without a count, and a
//!   `uint32 seq` at the front of `std_msgs/Header`.
//!
//! Each type also carries its full `.msg` definition in both dialects (for MCAP `ros2msg` schemas
//! and ROS 1 connection records) and its ROS 1 MD5 sum. The definitions keep every field, type,
//! constant and default of the real ROS files; comments are dropped.
//!
//! # Why a hand-written codec
//!
//! There are a dozen fixed message types. serde-based CDR crates need workarounds for `float64[36]`
//! (serde's derives stop at 32-element arrays) and hide the alignment rules, which are exactly
//! the part that has to match rosbag2 byte for byte. The small `Enc`/`Dec` pair below states
//! each rule once, serves both wire formats (they differ only in alignment, string terminators
//! and the Header's `seq`), and its decoder bounds-checks every read, so no input can make it
//! panic or allocate more than the input's size.
//!
//! Not for: reading or writing bag/MCAP containers (see [`super::rosbag1`]).

use thiserror::Error;

// ---------------------------------------------------------------------------------------------
// Errors

/// Why a message could not be decoded. Every variant names the message type (`msg`), the field
/// being read (`what`, e.g. ``"`ranges` count"``) and the byte offset in the input buffer
/// (counted from the buffer's first byte, so for CDR the encapsulation header is bytes 0..4).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum MsgError {
    /// The input ends before the field.
    #[error("{msg}: need {need} bytes for {what} at byte {offset}, only {left} left")]
    Truncated {
        msg: &'static str,
        what: String,
        need: usize,
        offset: usize,
        left: usize,
    },
    /// A sequence or string length that cannot fit in the bytes left (refused before allocating).
    #[error("{msg}: {what} {count} at byte {offset} would need {need} bytes, only {left} left")]
    BadCount {
        msg: &'static str,
        what: String,
        count: usize,
        need: usize,
        offset: usize,
        left: usize,
    },
    /// A CDR string whose last byte is not the terminating NUL.
    #[error("{msg}: CDR string {what} at byte {offset} does not end in a NUL byte")]
    MissingNul {
        msg: &'static str,
        what: String,
        offset: usize,
    },
    /// A string that is not UTF-8.
    #[error("{msg}: {what} at byte {offset} is not valid UTF-8")]
    Utf8 {
        msg: &'static str,
        what: String,
        offset: usize,
    },
    /// The CDR encapsulation header is not plain little-endian CDR (`00 01`).
    #[error(
        "{msg}: CDR encapsulation header {found:02x?} is not plain little-endian CDR (00 01 xx xx)"
    )]
    Encapsulation { msg: &'static str, found: [u8; 2] },
    /// Bytes left over after the last field (for CDR, more than 3 bytes of end padding).
    #[error("{msg}: {left} unexpected bytes after the end of the message at byte {offset}")]
    Trailing {
        msg: &'static str,
        offset: usize,
        left: usize,
    },
}

// ---------------------------------------------------------------------------------------------
// Message types

const NANOS_PER_SEC: u64 = 1_000_000_000;

/// `builtin_interfaces/msg/Time` (ROS 2), also used for the ROS 1 `time` primitive.
///
/// ROS 1 stores `secs` as `u32`; encoding to ROS 1 reinterprets `sec`'s bits (so negative
/// seconds, which ROS 1 cannot express, still round-trip through this type).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// A time from its two parts.
    pub const fn new(sec: i32, nanosec: u32) -> Self {
        Self { sec, nanosec }
    }

    /// Seconds (e.g. since the Unix epoch) to a time, rounded to the nearest nanosecond.
    /// NaN gives zero; values outside `i32` seconds saturate.
    pub fn from_secs_f64(secs: f64) -> Self {
        if secs.is_nan() {
            return Self::default();
        }
        let whole = secs.floor();
        let mut sec = whole;
        let mut nanos = ((secs - whole) * 1e9).round();
        if nanos >= 1e9 {
            sec += 1.0;
            nanos -= 1e9;
        }
        if sec < f64::from(i32::MIN) {
            Self::new(i32::MIN, 0)
        } else if sec > f64::from(i32::MAX) {
            Self::new(i32::MAX, 999_999_999)
        } else {
            // In range by the checks above; `nanos` is in [0, 1e9).
            Self::new(sec as i32, nanos as u32)
        }
    }

    /// The time in seconds.
    pub fn to_secs_f64(self) -> f64 {
        f64::from(self.sec) + f64::from(self.nanosec) * 1e-9
    }

    /// Nanoseconds (e.g. an MCAP log time or a ROS 1 bag time) to a time; saturates past
    /// `i32::MAX` seconds (the year 2038).
    pub fn from_nanos(nanos: u64) -> Self {
        let sec = nanos / NANOS_PER_SEC;
        match i32::try_from(sec) {
            Ok(sec) => Self::new(sec, (nanos % NANOS_PER_SEC) as u32),
            Err(_) => Self::new(i32::MAX, 999_999_999),
        }
    }

    /// The time in nanoseconds, as MCAP log times want it. Times before zero clamp to 0.
    pub fn to_nanos(self) -> u64 {
        let n = i128::from(self.sec) * i128::from(NANOS_PER_SEC) + i128::from(self.nanosec);
        u64::try_from(n.max(0)).unwrap_or(u64::MAX)
    }
}

/// `std_msgs/Header` without ROS 1's `seq` (which is an argument of [`RosMessage::to_ros1`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/LaserScan`: one sweep of a planar range finder.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LaserScanMsg {
    pub header: Header,
    pub angle_min: f32,
    pub angle_max: f32,
    pub angle_increment: f32,
    pub time_increment: f32,
    pub scan_time: f32,
    pub range_min: f32,
    pub range_max: f32,
    pub ranges: Vec<f32>,
    pub intensities: Vec<f32>,
}

/// `sensor_msgs/Image`: an uncompressed image.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ImageMsg {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: Vec<u8>,
}

/// `sensor_msgs/CompressedImage`: a JPEG or PNG image (`format` is e.g. `"jpeg"`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CompressedImageMsg {
    pub header: Header,
    pub format: String,
    pub data: Vec<u8>,
}

/// `sensor_msgs/RegionOfInterest`: a window of the image (all zero: the full image).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RegionOfInterestMsg {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/CameraInfo`: a camera's calibration as drivers publish it beside the images
/// (`d`, `k`, `r`, `p` are ROS 1's `D`, `K`, `R`, `P`; `k` and `r` row-major 3x3, `p` 3x4).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CameraInfoMsg {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    /// `plumb_bob` (`d` = k1 k2 p1 p2 k3), `rational_polynomial` (8 values) or `equidistant`.
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterestMsg,
}

/// `geometry_msgs/Transform`: translation `[x, y, z]` and rotation quaternion `[x, y, z, w]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TransformMsg {
    pub translation: [f64; 3],
    pub rotation: [f64; 4],
}

impl Default for TransformMsg {
    /// The identity (ROS 2's default quaternion is `w = 1`).
    fn default() -> Self {
        Self {
            translation: [0.0; 3],
            rotation: [0.0, 0.0, 0.0, 1.0],
        }
    }
}

/// `geometry_msgs/TransformStamped`: the pose of `child_frame_id` in `header.frame_id`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TransformStampedMsg {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: TransformMsg,
}

/// `tf2_msgs/TFMessage`: what `/tf` and `/tf_static` carry.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TfMessage {
    pub transforms: Vec<TransformStampedMsg>,
}

/// `geometry_msgs/Pose`: `position` `[x, y, z]`, `orientation` quaternion `[x, y, z, w]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseMsg {
    pub position: [f64; 3],
    pub orientation: [f64; 4],
}

impl Default for PoseMsg {
    /// The identity pose.
    fn default() -> Self {
        Self {
            position: [0.0; 3],
            orientation: [0.0, 0.0, 0.0, 1.0],
        }
    }
}

/// `geometry_msgs/PoseWithCovariance`: row-major 6×6 covariance over (x, y, z, rot x, rot y,
/// rot z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseWithCovarianceMsg {
    pub pose: PoseMsg,
    pub covariance: [f64; 36],
}

impl Default for PoseWithCovarianceMsg {
    fn default() -> Self {
        Self {
            pose: PoseMsg::default(),
            covariance: [0.0; 36],
        }
    }
}

/// `geometry_msgs/Twist`: `linear` and `angular` velocity `[x, y, z]`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TwistMsg {
    pub linear: [f64; 3],
    pub angular: [f64; 3],
}

/// `geometry_msgs/TwistWithCovariance`: row-major 6×6 covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwistWithCovarianceMsg {
    pub twist: TwistMsg,
    pub covariance: [f64; 36],
}

impl Default for TwistWithCovarianceMsg {
    fn default() -> Self {
        Self {
            twist: TwistMsg::default(),
            covariance: [0.0; 36],
        }
    }
}

/// `nav_msgs/Odometry`: pose in `header.frame_id`, twist in `child_frame_id`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OdometryMsg {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: PoseWithCovarianceMsg,
    pub twist: TwistWithCovarianceMsg,
}

/// `builtin_interfaces/msg/Duration` (ROS 2), also used for the ROS 1 `duration` primitive.
///
/// ROS 1 stores `nsecs` as `i32`; encoding to ROS 1 reinterprets `nanosec`'s bits (as
/// [`Time`] does with `sec`), so every value round-trips.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct DurationMsg {
    pub sec: i32,
    pub nanosec: u32,
}

/// `std_msgs/ColorRGBA`: each channel in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ColorRgbaMsg {
    pub r: f32,
    pub g: f32,
    pub b: f32,
    pub a: f32,
}

/// `sensor_msgs/PointField`: one field of a [`PointCloud2Msg`] point record.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PointFieldMsg {
    pub name: String,
    /// Byte offset from the start of the point record.
    pub offset: u32,
    /// One of the `INT8` .. `FLOAT64` constants.
    pub datatype: u8,
    /// Elements in the field (1 for a scalar).
    pub count: u32,
}

impl PointFieldMsg {
    pub const INT8: u8 = 1;
    pub const UINT8: u8 = 2;
    pub const INT16: u8 = 3;
    pub const UINT16: u8 = 4;
    pub const INT32: u8 = 5;
    pub const UINT32: u8 = 6;
    pub const FLOAT32: u8 = 7;
    pub const FLOAT64: u8 = 8;
}

/// `sensor_msgs/PointCloud2`: points as packed records described by `fields`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PointCloud2Msg {
    pub header: Header,
    /// 1 for an unordered cloud.
    pub height: u32,
    /// Points per row (all points for an unordered cloud).
    pub width: u32,
    pub fields: Vec<PointFieldMsg>,
    pub is_bigendian: bool,
    /// Bytes per point record.
    pub point_step: u32,
    /// Bytes per row.
    pub row_step: u32,
    /// `row_step × height` bytes.
    pub data: Vec<u8>,
    /// True if no point is invalid (NaN).
    pub is_dense: bool,
}

/// `visualization_msgs/UVCoordinate` (ROS 2 only): a texture coordinate in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct UvCoordinateMsg {
    pub u: f32,
    pub v: f32,
}

/// `visualization_msgs/MeshFile` (ROS 2 only): a mesh sent inside the message.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MeshFileMsg {
    pub filename: String,
    pub data: Vec<u8>,
}

/// `visualization_msgs/Marker`, with every field of ROS 2 Humble's definition.
///
/// ROS 1 (Noetic) has no `texture_resource`, `texture`, `uv_coordinates` or `mesh_file`: the
/// ROS 1 encoding leaves them out, and decoding ROS 1 gives their defaults.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MarkerMsg {
    pub header: Header,
    pub ns: String,
    pub id: i32,
    /// The `type` field (a Rust keyword): one of the shape constants (`CUBE`, ...).
    pub type_: i32,
    /// `ADD`, `DELETE` or `DELETEALL`.
    pub action: i32,
    pub pose: PoseMsg,
    /// `[x, y, z]` size, metres (its meaning depends on the type).
    pub scale: [f64; 3],
    pub color: ColorRgbaMsg,
    /// Zero: forever.
    pub lifetime: DurationMsg,
    pub frame_locked: bool,
    pub points: Vec<[f64; 3]>,
    pub colors: Vec<ColorRgbaMsg>,
    pub texture_resource: String,
    pub texture: CompressedImageMsg,
    pub uv_coordinates: Vec<UvCoordinateMsg>,
    pub text: String,
    pub mesh_resource: String,
    pub mesh_file: MeshFileMsg,
    pub mesh_use_embedded_materials: bool,
}

impl MarkerMsg {
    pub const ARROW: i32 = 0;
    pub const CUBE: i32 = 1;
    pub const SPHERE: i32 = 2;
    pub const CYLINDER: i32 = 3;
    pub const LINE_STRIP: i32 = 4;
    pub const LINE_LIST: i32 = 5;
    pub const CUBE_LIST: i32 = 6;
    pub const SPHERE_LIST: i32 = 7;
    pub const POINTS: i32 = 8;
    pub const TEXT_VIEW_FACING: i32 = 9;
    pub const MESH_RESOURCE: i32 = 10;
    pub const TRIANGLE_LIST: i32 = 11;
    pub const ADD: i32 = 0;
    pub const MODIFY: i32 = 0;
    pub const DELETE: i32 = 2;
    pub const DELETEALL: i32 = 3;
}

/// `visualization_msgs/MarkerArray`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MarkerArrayMsg {
    pub markers: Vec<MarkerMsg>,
}

/// `geometry_msgs/PoseStamped`: a pose in `header.frame_id`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PoseStampedMsg {
    pub header: Header,
    pub pose: PoseMsg,
}

/// `nav_msgs/Path`: poses in order, each with its own header.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PathMsg {
    pub header: Header,
    pub poses: Vec<PoseStampedMsg>,
}

// ---------------------------------------------------------------------------------------------
// The trait

/// A ROS message with both wire encodings and its definitions.
pub trait RosMessage: Sized {
    /// ROS 2 type name, e.g. `"sensor_msgs/msg/LaserScan"` (an MCAP schema name).
    const ROS2_TYPE: &'static str;
    /// ROS 1 type name, e.g. `"sensor_msgs/LaserScan"` (a bag connection's `type`).
    const ROS1_TYPE: &'static str;
    /// ROS 1 MD5 sum of the definition (a bag connection's `md5sum`).
    const ROS1_MD5: &'static str;

    /// Full ROS 2 `.msg` text as MCAP's `ros2msg` schema encoding expects it: the type's own
    /// definition, then each dependency after a line of 80 `=` and a line `MSG: pkg/Type`, in
    /// the order rosbag2's writer emits them (depth first, each type's dependencies sorted).
    fn ros2_definition() -> &'static str;

    /// ROS 1 `message_definition` for a bag connection record (`gendeps --cat` style:
    /// dependencies depth first in field order, each after 80 `=` and `MSG: pkg/Type`).
    fn ros1_definition() -> &'static str;

    /// The message as ROS 2 CDR, encapsulation header included.
    ///
    /// # Panics
    /// If a string or sequence holds more than `u32::MAX` elements (the format cannot say so).
    fn to_cdr(&self) -> Vec<u8>;

    /// Decodes ROS 2 CDR (little-endian only). Up to 3 trailing padding bytes are accepted.
    fn from_cdr(bytes: &[u8]) -> Result<Self, MsgError>;

    /// The message in the ROS 1 wire format, with `seq` in the message's own `header.seq`
    /// (headers nested in a sequence, as in `TFMessage`, get 0, as tf's broadcasters send).
    ///
    /// # Panics
    /// As [`RosMessage::to_cdr`].
    fn to_ros1(&self, seq: u32) -> Vec<u8>;

    /// Decodes the ROS 1 wire format; `header.seq` is read and dropped.
    fn from_ros1(bytes: &[u8]) -> Result<Self, MsgError>;
}

// ---------------------------------------------------------------------------------------------
// Definitions. Each text macro is one .msg file without comments; `dep!` is the separator
// before a dependency. Macros (not consts) so `concat!` can build the full texts at compile time.

macro_rules! dep {
    ($name:literal) => {
        concat!(
            "\n================================================================================\n",
            "MSG: ",
            $name,
            "\n"
        )
    };
}

macro_rules! header1 {
    () => {
        "uint32 seq\ntime stamp\nstring frame_id\n"
    };
}
macro_rules! header2 {
    () => {
        "builtin_interfaces/Time stamp\nstring frame_id\n"
    };
}
macro_rules! time2 {
    () => {
        "int32 sec\nuint32 nanosec\n"
    };
}
macro_rules! scan_fields {
    () => {
        "float32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\nfloat32 time_increment\n\
         float32 scan_time\nfloat32 range_min\nfloat32 range_max\nfloat32[] ranges\n\
         float32[] intensities\n"
    };
}
macro_rules! image_fields {
    () => {
        "uint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n\
         uint8[] data\n"
    };
}
macro_rules! cimage_fields {
    () => {
        "string format\nuint8[] data\n"
    };
}
macro_rules! tstamped_fields {
    () => {
        "string child_frame_id\nTransform transform\n"
    };
}
macro_rules! transform {
    () => {
        "Vector3 translation\nQuaternion rotation\n"
    };
}
macro_rules! vector3 {
    () => {
        "float64 x\nfloat64 y\nfloat64 z\n"
    };
}
macro_rules! point {
    () => {
        "float64 x\nfloat64 y\nfloat64 z\n"
    };
}
macro_rules! quaternion1 {
    () => {
        "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
    };
}
// ROS 2's Quaternion.msg gives defaults (the identity), which are part of its definition.
macro_rules! quaternion2 {
    () => {
        "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
    };
}
macro_rules! tfmessage {
    () => {
        "geometry_msgs/TransformStamped[] transforms\n"
    };
}
macro_rules! odom_fields {
    () => {
        "string child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n\
         geometry_msgs/TwistWithCovariance twist\n"
    };
}
macro_rules! pose_cov {
    () => {
        "Pose pose\nfloat64[36] covariance\n"
    };
}
macro_rules! pose {
    () => {
        "Point position\nQuaternion orientation\n"
    };
}
macro_rules! twist_cov {
    () => {
        "Twist twist\nfloat64[36] covariance\n"
    };
}
macro_rules! twist {
    () => {
        "Vector3 linear\nVector3 angular\n"
    };
}

macro_rules! camera_info1 {
    () => {
        "Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] D\n\
         float64[9]  K\nfloat64[9]  R\nfloat64[12] P\nuint32 binning_x\nuint32 binning_y\n\
         RegionOfInterest roi\n"
    };
}
macro_rules! camera_info2 {
    () => {
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n\
         float64[] d\nfloat64[9]  k\nfloat64[9]  r\nfloat64[12] p\nuint32 binning_x\n\
         uint32 binning_y\nRegionOfInterest roi\n"
    };
}
macro_rules! region_of_interest {
    () => {
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
    };
}

const CAMERA_INFO_ROS1: &str = concat!(
    camera_info1!(),
    dep!("std_msgs/Header"),
    header1!(),
    dep!("sensor_msgs/RegionOfInterest"),
    region_of_interest!()
);
const CAMERA_INFO_ROS2: &str = concat!(
    camera_info2!(),
    dep!("sensor_msgs/RegionOfInterest"),
    region_of_interest!(),
    dep!("std_msgs/Header"),
    header2!(),
    dep!("builtin_interfaces/Time"),
    time2!()
);
const LASER_SCAN_ROS1: &str = concat!(
    "Header header\n",
    scan_fields!(),
    dep!("std_msgs/Header"),
    header1!()
);
const LASER_SCAN_ROS2: &str = concat!(
    "std_msgs/Header header\n",
    scan_fields!(),
    dep!("std_msgs/Header"),
    header2!(),
    dep!("builtin_interfaces/Time"),
    time2!()
);
const IMAGE_ROS1: &str = concat!(
    "Header header\n",
    image_fields!(),
    dep!("std_msgs/Header"),
    header1!()
);
const IMAGE_ROS2: &str = concat!(
    "std_msgs/Header header\n",
    image_fields!(),
    dep!("std_msgs/Header"),
    header2!(),
    dep!("builtin_interfaces/Time"),
    time2!()
);
const COMPRESSED_IMAGE_ROS1: &str = concat!(
    "Header header\n",
    cimage_fields!(),
    dep!("std_msgs/Header"),
    header1!()
);
const COMPRESSED_IMAGE_ROS2: &str = concat!(
    "std_msgs/Header header\n",
    cimage_fields!(),
    dep!("std_msgs/Header"),
    header2!(),
    dep!("builtin_interfaces/Time"),
    time2!()
);
const TRANSFORM_STAMPED_ROS1: &str = concat!(
    "Header header\n",
    tstamped_fields!(),
    dep!("std_msgs/Header"),
    header1!(),
    dep!("geometry_msgs/Transform"),
    transform!(),
    dep!("geometry_msgs/Vector3"),
    vector3!(),
    dep!("geometry_msgs/Quaternion"),
    quaternion1!()
);
const TRANSFORM_STAMPED_ROS2: &str = concat!(
    "std_msgs/Header header\n",
    tstamped_fields!(),
    dep!("geometry_msgs/Transform"),
    transform!(),
    dep!("geometry_msgs/Quaternion"),
    quaternion2!(),
    dep!("geometry_msgs/Vector3"),
    vector3!(),
    dep!("std_msgs/Header"),
    header2!(),
    dep!("builtin_interfaces/Time"),
    time2!()
);
const TF_MESSAGE_ROS1: &str = concat!(
    tfmessage!(),
    dep!("geometry_msgs/TransformStamped"),
    "Header header\n",
    tstamped_fields!(),
    dep!("std_msgs/Header"),
    header1!(),
    dep!("geometry_msgs/Transform"),
    transform!(),
    dep!("geometry_msgs/Vector3"),
    vector3!(),
    dep!("geometry_msgs/Quaternion"),
    quaternion1!()
);
const TF_MESSAGE_ROS2: &str = concat!(
    tfmessage!(),
    dep!("geometry_msgs/TransformStamped"),
    "std_msgs/Header header\n",
    tstamped_fields!(),
    dep!("geometry_msgs/Transform"),
    transform!(),
    dep!("geometry_msgs/Quaternion"),
    quaternion2!(),
    dep!("geometry_msgs/Vector3"),
    vector3!(),
    dep!("std_msgs/Header"),
    header2!(),
    dep!("builtin_interfaces/Time"),
    time2!()
);
const ODOMETRY_ROS1: &str = concat!(
    "Header header\n",
    odom_fields!(),
    dep!("std_msgs/Header"),
    header1!(),
    dep!("geometry_msgs/PoseWithCovariance"),
    pose_cov!(),
    dep!("geometry_msgs/Pose"),
    pose!(),
    dep!("geometry_msgs/Point"),
    point!(),
    dep!("geometry_msgs/Quaternion"),
    quaternion1!(),
    dep!("geometry_msgs/TwistWithCovariance"),
    twist_cov!(),
    dep!("geometry_msgs/Twist"),
    twist!(),
    dep!("geometry_msgs/Vector3"),
    vector3!()
);
const ODOMETRY_ROS2: &str = concat!(
    "std_msgs/Header header\n",
    odom_fields!(),
    dep!("geometry_msgs/PoseWithCovariance"),
    pose_cov!(),
    dep!("geometry_msgs/Pose"),
    pose!(),
    dep!("geometry_msgs/Point"),
    point!(),
    dep!("geometry_msgs/Quaternion"),
    quaternion2!(),
    dep!("geometry_msgs/TwistWithCovariance"),
    twist_cov!(),
    dep!("geometry_msgs/Twist"),
    twist!(),
    dep!("geometry_msgs/Vector3"),
    vector3!(),
    dep!("std_msgs/Header"),
    header2!(),
    dep!("builtin_interfaces/Time"),
    time2!()
);

macro_rules! duration2 {
    () => {
        "int32 sec\nuint32 nanosec\n"
    };
}
macro_rules! color_rgba {
    () => {
        "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n"
    };
}
macro_rules! point_field {
    () => {
        "uint8 INT8    = 1\nuint8 UINT8   = 2\nuint8 INT16   = 3\nuint8 UINT16  = 4\n\
         uint8 INT32   = 5\nuint8 UINT32  = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\n\
         string name\nuint32 offset\nuint8  datatype\nuint32 count\n"
    };
}
macro_rules! cloud2_fields {
    () => {
        "uint32 height\nuint32 width\nPointField[] fields\nbool    is_bigendian\n\
         uint32  point_step\nuint32  row_step\nuint8[] data\nbool is_dense\n"
    };
}
// Noetic's Marker.msg: uint8 constants, `duration`, and none of Humble's texture/mesh fields.
macro_rules! marker1 {
    () => {
        "uint8 ARROW=0\nuint8 CUBE=1\nuint8 SPHERE=2\nuint8 CYLINDER=3\nuint8 LINE_STRIP=4\n\
         uint8 LINE_LIST=5\nuint8 CUBE_LIST=6\nuint8 SPHERE_LIST=7\nuint8 POINTS=8\n\
         uint8 TEXT_VIEW_FACING=9\nuint8 MESH_RESOURCE=10\nuint8 TRIANGLE_LIST=11\n\n\
         uint8 ADD=0\nuint8 MODIFY=0\nuint8 DELETE=2\nuint8 DELETEALL=3\n\n\
         Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\n\
         geometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nduration lifetime\n\
         bool frame_locked\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\n\
         string text\nstring mesh_resource\nbool mesh_use_embedded_materials\n"
    };
}
// Humble's Marker.msg (no ARROW_STRIP: that constant came after Humble).
macro_rules! marker2 {
    () => {
        "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\n\
         int32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\n\
         int32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\n\n\
         int32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n\n\
         std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\n\
         geometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\n\
         builtin_interfaces/Duration lifetime\nbool frame_locked\n\
         geometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\n\
         string texture_resource\nsensor_msgs/CompressedImage texture\n\
         UVCoordinate[] uv_coordinates\nstring text\nstring mesh_resource\nMeshFile mesh_file\n\
         bool mesh_use_embedded_materials\n"
    };
}
macro_rules! uv_coordinate {
    () => {
        "float32 u\nfloat32 v\n"
    };
}
macro_rules! mesh_file {
    () => {
        "string filename\nuint8[] data\n"
    };
}
macro_rules! marker_array {
    () => {
        "Marker[] markers\n"
    };
}
macro_rules! path1 {
    () => {
        "Header header\ngeometry_msgs/PoseStamped[] poses\n"
    };
}
macro_rules! path2 {
    () => {
        "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n"
    };
}
// The dependency tails shared by Marker and MarkerArray.
macro_rules! marker1_deps {
    () => {
        concat!(
            dep!("std_msgs/Header"),
            header1!(),
            dep!("geometry_msgs/Pose"),
            pose!(),
            dep!("geometry_msgs/Point"),
            point!(),
            dep!("geometry_msgs/Quaternion"),
            quaternion1!(),
            dep!("geometry_msgs/Vector3"),
            vector3!(),
            dep!("std_msgs/ColorRGBA"),
            color_rgba!()
        )
    };
}
macro_rules! marker2_deps {
    () => {
        concat!(
            dep!("builtin_interfaces/Duration"),
            duration2!(),
            dep!("geometry_msgs/Point"),
            point!(),
            dep!("geometry_msgs/Pose"),
            pose!(),
            dep!("geometry_msgs/Quaternion"),
            quaternion2!(),
            dep!("geometry_msgs/Vector3"),
            vector3!(),
            dep!("sensor_msgs/CompressedImage"),
            "std_msgs/Header header\n",
            cimage_fields!(),
            dep!("std_msgs/Header"),
            header2!(),
            dep!("builtin_interfaces/Time"),
            time2!(),
            dep!("std_msgs/ColorRGBA"),
            color_rgba!(),
            dep!("visualization_msgs/MeshFile"),
            mesh_file!(),
            dep!("visualization_msgs/UVCoordinate"),
            uv_coordinate!()
        )
    };
}

const POINT_CLOUD2_ROS1: &str = concat!(
    "Header header\n",
    cloud2_fields!(),
    dep!("std_msgs/Header"),
    header1!(),
    dep!("sensor_msgs/PointField"),
    point_field!()
);
const POINT_CLOUD2_ROS2: &str = concat!(
    "std_msgs/Header header\n",
    cloud2_fields!(),
    dep!("sensor_msgs/PointField"),
    point_field!(),
    dep!("std_msgs/Header"),
    header2!(),
    dep!("builtin_interfaces/Time"),
    time2!()
);
const MARKER_ROS1: &str = concat!(marker1!(), marker1_deps!());
const MARKER_ROS2: &str = concat!(marker2!(), marker2_deps!());
const MARKER_ARRAY_ROS1: &str = concat!(
    marker_array!(),
    dep!("visualization_msgs/Marker"),
    marker1!(),
    marker1_deps!()
);
const MARKER_ARRAY_ROS2: &str = concat!(
    marker_array!(),
    dep!("visualization_msgs/Marker"),
    marker2!(),
    marker2_deps!()
);
const POSE_STAMPED_ROS1: &str = concat!(
    "Header header\nPose pose\n",
    dep!("std_msgs/Header"),
    header1!(),
    dep!("geometry_msgs/Pose"),
    pose!(),
    dep!("geometry_msgs/Point"),
    point!(),
    dep!("geometry_msgs/Quaternion"),
    quaternion1!()
);
const POSE_STAMPED_ROS2: &str = concat!(
    "std_msgs/Header header\nPose pose\n",
    dep!("geometry_msgs/Pose"),
    pose!(),
    dep!("geometry_msgs/Point"),
    point!(),
    dep!("geometry_msgs/Quaternion"),
    quaternion2!(),
    dep!("std_msgs/Header"),
    header2!(),
    dep!("builtin_interfaces/Time"),
    time2!()
);
const PATH_ROS1: &str = concat!(
    path1!(),
    dep!("std_msgs/Header"),
    header1!(),
    dep!("geometry_msgs/PoseStamped"),
    "Header header\nPose pose\n",
    dep!("geometry_msgs/Pose"),
    pose!(),
    dep!("geometry_msgs/Point"),
    point!(),
    dep!("geometry_msgs/Quaternion"),
    quaternion1!()
);
const PATH_ROS2: &str = concat!(
    path2!(),
    dep!("geometry_msgs/PoseStamped"),
    "std_msgs/Header header\nPose pose\n",
    dep!("geometry_msgs/Pose"),
    pose!(),
    dep!("geometry_msgs/Point"),
    point!(),
    dep!("geometry_msgs/Quaternion"),
    quaternion2!(),
    dep!("std_msgs/Header"),
    header2!(),
    dep!("builtin_interfaces/Time"),
    time2!()
);

// ---------------------------------------------------------------------------------------------
// Codec

/// Which wire format an [`Enc`] or [`Dec`] speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Wire {
    Cdr,
    Ros1,
}

/// Plain little-endian CDR, options zero.
const CDR_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Appends fields in either wire format.
struct Enc {
    buf: Vec<u8>,
    wire: Wire,
}

impl Enc {
    fn new(wire: Wire) -> Self {
        let buf = match wire {
            Wire::Cdr => CDR_HEADER.to_vec(),
            Wire::Ros1 => Vec::new(),
        };
        Self { buf, wire }
    }

    /// CDR only: pads with zeros to a multiple of `n` counted from the byte after the
    /// encapsulation header.
    fn align(&mut self, n: usize) {
        if self.wire == Wire::Cdr {
            let rel = self.buf.len() - CDR_HEADER.len();
            let pad = (n - rel % n) % n;
            self.buf.resize(self.buf.len() + pad, 0);
        }
    }

    fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    fn bool(&mut self, v: bool) {
        self.buf.push(u8::from(v));
    }

    fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn f32(&mut self, v: f32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    fn f64s(&mut self, v: &[f64]) {
        for &x in v {
            self.f64(x);
        }
    }

    fn f64_seq(&mut self, v: &[f64]) {
        self.len(v.len());
        self.f64s(v);
    }

    /// A sequence count or string length.
    fn len(&mut self, n: usize) {
        let n = u32::try_from(n).expect("ROS strings and sequences hold at most u32::MAX elements");
        self.u32(n);
    }

    fn string(&mut self, s: &str) {
        match self.wire {
            Wire::Cdr => {
                self.len(s.len() + 1);
                self.buf.extend_from_slice(s.as_bytes());
                self.buf.push(0);
            }
            Wire::Ros1 => {
                self.len(s.len());
                self.buf.extend_from_slice(s.as_bytes());
            }
        }
    }

    fn f32_seq(&mut self, v: &[f32]) {
        self.len(v.len());
        for &x in v {
            self.f32(x);
        }
    }

    fn u8_seq(&mut self, v: &[u8]) {
        self.len(v.len());
        self.buf.extend_from_slice(v);
    }

    fn time(&mut self, t: Time) {
        match self.wire {
            Wire::Cdr => self.i32(t.sec),
            // ROS 1 `time` has u32 seconds: reinterpret the bits (see `Time`).
            Wire::Ros1 => self.u32(t.sec as u32),
        }
        self.u32(t.nanosec);
    }

    fn header(&mut self, h: &Header, seq: u32) {
        if self.wire == Wire::Ros1 {
            self.u32(seq);
        }
        self.time(h.stamp);
        self.string(&h.frame_id);
    }
}

/// Which part of a field a read is for, to word errors.
#[derive(Debug, Clone, Copy)]
enum Part {
    Value,
    Count,
    Length,
    Bytes,
    Padding,
}

/// Reads fields in either wire format, bounds-checking each read.
struct Dec<'a> {
    buf: &'a [u8],
    pos: usize,
    wire: Wire,
    /// Message name for errors, e.g. "LaserScan".
    msg: &'static str,
    /// While decoding a sequence element: the sequence's name and the element's index, so
    /// errors say e.g. `transforms[2].header.frame_id`.
    elem: Option<(&'static str, usize)>,
}

impl<'a> Dec<'a> {
    fn new(buf: &'a [u8], wire: Wire, msg: &'static str) -> Result<Self, MsgError> {
        let mut d = Self {
            buf,
            pos: 0,
            wire,
            msg,
            elem: None,
        };
        if wire == Wire::Cdr {
            let head = d.take(CDR_HEADER.len(), "CDR encapsulation header", Part::Value)?;
            // Byte 0 is reserved (0), byte 1 the representation (1 = CDR little-endian); bytes
            // 2..4 are options (a padding count some writers set), ignored.
            if head[..2] != CDR_HEADER[..2] {
                return Err(MsgError::Encapsulation {
                    msg,
                    found: [head[0], head[1]],
                });
            }
        }
        Ok(d)
    }

    fn describe(&self, field: &str, part: Part) -> String {
        let mut name = String::new();
        if let Some((seq, i)) = self.elem {
            name = format!("{seq}[{i}].");
        }
        name.push_str(field);
        match part {
            Part::Value => format!("`{name}`"),
            Part::Count => format!("`{name}` count"),
            Part::Length => format!("`{name}` length"),
            Part::Bytes => format!("`{name}` bytes"),
            Part::Padding => format!("padding before `{name}`"),
        }
    }

    fn left(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn take(&mut self, n: usize, field: &str, part: Part) -> Result<&'a [u8], MsgError> {
        let left = self.left();
        if n > left {
            return Err(MsgError::Truncated {
                msg: self.msg,
                what: self.describe(field, part),
                need: n,
                offset: self.pos,
                left,
            });
        }
        let bytes = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(bytes)
    }

    fn array<const N: usize>(&mut self, field: &str, part: Part) -> Result<[u8; N], MsgError> {
        let mut out = [0; N];
        out.copy_from_slice(self.take(N, field, part)?);
        Ok(out)
    }

    fn align(&mut self, n: usize, field: &str) -> Result<(), MsgError> {
        if self.wire == Wire::Cdr {
            let rel = self.pos - CDR_HEADER.len();
            self.take((n - rel % n) % n, field, Part::Padding)?;
        }
        Ok(())
    }

    fn u8(&mut self, field: &str) -> Result<u8, MsgError> {
        Ok(self.array::<1>(field, Part::Value)?[0])
    }

    /// Any non-zero byte is true.
    fn bool(&mut self, field: &str) -> Result<bool, MsgError> {
        Ok(self.u8(field)? != 0)
    }

    fn u32_part(&mut self, field: &str, part: Part) -> Result<u32, MsgError> {
        self.align(4, field)?;
        Ok(u32::from_le_bytes(self.array(field, part)?))
    }

    fn u32(&mut self, field: &str) -> Result<u32, MsgError> {
        self.u32_part(field, Part::Value)
    }

    fn i32(&mut self, field: &str) -> Result<i32, MsgError> {
        self.align(4, field)?;
        Ok(i32::from_le_bytes(self.array(field, Part::Value)?))
    }

    fn f32(&mut self, field: &str) -> Result<f32, MsgError> {
        self.align(4, field)?;
        Ok(f32::from_le_bytes(self.array(field, Part::Value)?))
    }

    fn f64(&mut self, field: &str) -> Result<f64, MsgError> {
        self.align(8, field)?;
        Ok(f64::from_le_bytes(self.array(field, Part::Value)?))
    }

    fn f64s<const N: usize>(&mut self, field: &str) -> Result<[f64; N], MsgError> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64(field)?;
        }
        Ok(out)
    }

    /// Reads a count or length and refuses it unless `count * elem_size` bytes are left, so an
    /// absurd count never reaches an allocation.
    fn count(&mut self, field: &str, part: Part, elem_size: usize) -> Result<usize, MsgError> {
        // Errors point at the count itself, after any CDR padding before it.
        self.align(4, field)?;
        let at = self.pos;
        let count = self.u32_part(field, part)? as usize;
        let left = self.left();
        match count.checked_mul(elem_size) {
            Some(need) if need <= left => Ok(count),
            need => Err(MsgError::BadCount {
                msg: self.msg,
                what: self.describe(field, part),
                count,
                need: need.unwrap_or(usize::MAX),
                offset: at,
                left,
            }),
        }
    }

    fn string(&mut self, field: &str) -> Result<String, MsgError> {
        let at = self.pos;
        let n = self.count(field, Part::Length, 1)?;
        let bytes = self.take(n, field, Part::Bytes)?;
        let text = match self.wire {
            Wire::Ros1 => bytes,
            // Length 0 is not valid CDR, but some writers send it for an empty string.
            Wire::Cdr => match bytes.split_last() {
                None => bytes,
                Some((0, text)) => text,
                Some(_) => {
                    return Err(MsgError::MissingNul {
                        msg: self.msg,
                        what: self.describe(field, Part::Value),
                        offset: at,
                    });
                }
            },
        };
        String::from_utf8(text.to_vec()).map_err(|_| MsgError::Utf8 {
            msg: self.msg,
            what: self.describe(field, Part::Value),
            offset: at,
        })
    }

    fn f32_seq(&mut self, field: &str) -> Result<Vec<f32>, MsgError> {
        let n = self.count(field, Part::Count, 4)?;
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            out.push(self.f32(field)?);
        }
        Ok(out)
    }

    fn f64_seq(&mut self, field: &str) -> Result<Vec<f64>, MsgError> {
        let n = self.count(field, Part::Count, 8)?;
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            out.push(self.f64(field)?);
        }
        Ok(out)
    }

    fn u8_seq(&mut self, field: &str) -> Result<Vec<u8>, MsgError> {
        let n = self.count(field, Part::Count, 1)?;
        Ok(self.take(n, field, Part::Bytes)?.to_vec())
    }

    fn time(&mut self, sec: &str, nanosec: &str) -> Result<Time, MsgError> {
        let sec = match self.wire {
            Wire::Cdr => self.i32(sec)?,
            Wire::Ros1 => self.u32(sec)? as i32,
        };
        Ok(Time::new(sec, self.u32(nanosec)?))
    }

    fn header(&mut self) -> Result<Header, MsgError> {
        if self.wire == Wire::Ros1 {
            self.u32("header.seq")?;
        }
        Ok(Header {
            stamp: self.time("header.stamp.sec", "header.stamp.nanosec")?,
            frame_id: self.string("header.frame_id")?,
        })
    }

    /// Checks nothing is left over. CDR writers may pad the payload to a multiple of 4, so up
    /// to 3 trailing bytes are fine there.
    fn finish(self) -> Result<(), MsgError> {
        let left = self.left();
        let allowed = match self.wire {
            Wire::Cdr => 3,
            Wire::Ros1 => 0,
        };
        if left > allowed {
            return Err(MsgError::Trailing {
                msg: self.msg,
                offset: self.pos,
                left,
            });
        }
        Ok(())
    }
}

fn decode_all<T>(
    bytes: &[u8],
    wire: Wire,
    msg: &'static str,
    decode: fn(&mut Dec<'_>) -> Result<T, MsgError>,
) -> Result<T, MsgError> {
    let mut d = Dec::new(bytes, wire, msg)?;
    let value = decode(&mut d)?;
    d.finish()?;
    Ok(value)
}

// ---------------------------------------------------------------------------------------------
// Per-message field order (the same list serves both wire formats)

impl LaserScanMsg {
    fn encode(&self, e: &mut Enc, seq: u32) {
        e.header(&self.header, seq);
        for v in [
            self.angle_min,
            self.angle_max,
            self.angle_increment,
            self.time_increment,
            self.scan_time,
            self.range_min,
            self.range_max,
        ] {
            e.f32(v);
        }
        e.f32_seq(&self.ranges);
        e.f32_seq(&self.intensities);
    }

    fn decode(d: &mut Dec<'_>) -> Result<Self, MsgError> {
        Ok(Self {
            header: d.header()?,
            angle_min: d.f32("angle_min")?,
            angle_max: d.f32("angle_max")?,
            angle_increment: d.f32("angle_increment")?,
            time_increment: d.f32("time_increment")?,
            scan_time: d.f32("scan_time")?,
            range_min: d.f32("range_min")?,
            range_max: d.f32("range_max")?,
            ranges: d.f32_seq("ranges")?,
            intensities: d.f32_seq("intensities")?,
        })
    }
}

impl ImageMsg {
    fn encode(&self, e: &mut Enc, seq: u32) {
        e.header(&self.header, seq);
        e.u32(self.height);
        e.u32(self.width);
        e.string(&self.encoding);
        e.u8(self.is_bigendian);
        e.u32(self.step);
        e.u8_seq(&self.data);
    }

    fn decode(d: &mut Dec<'_>) -> Result<Self, MsgError> {
        Ok(Self {
            header: d.header()?,
            height: d.u32("height")?,
            width: d.u32("width")?,
            encoding: d.string("encoding")?,
            is_bigendian: d.u8("is_bigendian")?,
            step: d.u32("step")?,
            data: d.u8_seq("data")?,
        })
    }
}

impl CompressedImageMsg {
    fn encode(&self, e: &mut Enc, seq: u32) {
        e.header(&self.header, seq);
        e.string(&self.format);
        e.u8_seq(&self.data);
    }

    fn decode(d: &mut Dec<'_>) -> Result<Self, MsgError> {
        Ok(Self {
            header: d.header()?,
            format: d.string("format")?,
            data: d.u8_seq("data")?,
        })
    }
}

impl CameraInfoMsg {
    fn encode(&self, e: &mut Enc, seq: u32) {
        e.header(&self.header, seq);
        e.u32(self.height);
        e.u32(self.width);
        e.string(&self.distortion_model);
        e.f64_seq(&self.d);
        e.f64s(&self.k);
        e.f64s(&self.r);
        e.f64s(&self.p);
        e.u32(self.binning_x);
        e.u32(self.binning_y);
        e.u32(self.roi.x_offset);
        e.u32(self.roi.y_offset);
        e.u32(self.roi.height);
        e.u32(self.roi.width);
        e.bool(self.roi.do_rectify);
    }

    fn decode(d: &mut Dec<'_>) -> Result<Self, MsgError> {
        Ok(Self {
            header: d.header()?,
            height: d.u32("height")?,
            width: d.u32("width")?,
            distortion_model: d.string("distortion_model")?,
            d: d.f64_seq("d")?,
            k: d.f64s("k")?,
            r: d.f64s("r")?,
            p: d.f64s("p")?,
            binning_x: d.u32("binning_x")?,
            binning_y: d.u32("binning_y")?,
            roi: RegionOfInterestMsg {
                x_offset: d.u32("roi.x_offset")?,
                y_offset: d.u32("roi.y_offset")?,
                height: d.u32("roi.height")?,
                width: d.u32("roi.width")?,
                do_rectify: d.bool("roi.do_rectify")?,
            },
        })
    }
}

impl TransformStampedMsg {
    fn encode(&self, e: &mut Enc, seq: u32) {
        e.header(&self.header, seq);
        e.string(&self.child_frame_id);
        e.f64s(&self.transform.translation);
        e.f64s(&self.transform.rotation);
    }

    fn decode(d: &mut Dec<'_>) -> Result<Self, MsgError> {
        Ok(Self {
            header: d.header()?,
            child_frame_id: d.string("child_frame_id")?,
            transform: TransformMsg {
                translation: d.f64s("transform.translation")?,
                rotation: d.f64s("transform.rotation")?,
            },
        })
    }
}

impl TfMessage {
    fn encode(&self, e: &mut Enc, _seq: u32) {
        e.len(self.transforms.len());
        for t in &self.transforms {
            t.encode(e, 0);
        }
    }

    fn decode(d: &mut Dec<'_>) -> Result<Self, MsgError> {
        // Every element takes at least one byte, so `count` bounds the count by the bytes left;
        // elements are pushed as decoded, so memory follows the input, not the count.
        let n = d.count("transforms", Part::Count, 1)?;
        let mut transforms = Vec::new();
        for i in 0..n {
            d.elem = Some(("transforms", i));
            transforms.push(TransformStampedMsg::decode(d)?);
        }
        d.elem = None;
        Ok(Self { transforms })
    }
}

impl OdometryMsg {
    fn encode(&self, e: &mut Enc, seq: u32) {
        e.header(&self.header, seq);
        e.string(&self.child_frame_id);
        e.f64s(&self.pose.pose.position);
        e.f64s(&self.pose.pose.orientation);
        e.f64s(&self.pose.covariance);
        e.f64s(&self.twist.twist.linear);
        e.f64s(&self.twist.twist.angular);
        e.f64s(&self.twist.covariance);
    }

    fn decode(d: &mut Dec<'_>) -> Result<Self, MsgError> {
        Ok(Self {
            header: d.header()?,
            child_frame_id: d.string("child_frame_id")?,
            pose: PoseWithCovarianceMsg {
                pose: PoseMsg {
                    position: d.f64s("pose.pose.position")?,
                    orientation: d.f64s("pose.pose.orientation")?,
                },
                covariance: d.f64s("pose.covariance")?,
            },
            twist: TwistWithCovarianceMsg {
                twist: TwistMsg {
                    linear: d.f64s("twist.twist.linear")?,
                    angular: d.f64s("twist.twist.angular")?,
                },
                covariance: d.f64s("twist.covariance")?,
            },
        })
    }
}

impl ColorRgbaMsg {
    fn encode(&self, e: &mut Enc) {
        for v in [self.r, self.g, self.b, self.a] {
            e.f32(v);
        }
    }

    fn decode(d: &mut Dec<'_>, field: &str) -> Result<Self, MsgError> {
        Ok(Self {
            r: d.f32(field)?,
            g: d.f32(field)?,
            b: d.f32(field)?,
            a: d.f32(field)?,
        })
    }
}

impl PointCloud2Msg {
    fn encode(&self, e: &mut Enc, seq: u32) {
        e.header(&self.header, seq);
        e.u32(self.height);
        e.u32(self.width);
        e.len(self.fields.len());
        for f in &self.fields {
            e.string(&f.name);
            e.u32(f.offset);
            e.u8(f.datatype);
            e.u32(f.count);
        }
        e.bool(self.is_bigendian);
        e.u32(self.point_step);
        e.u32(self.row_step);
        e.u8_seq(&self.data);
        e.bool(self.is_dense);
    }

    fn decode(d: &mut Dec<'_>) -> Result<Self, MsgError> {
        let header = d.header()?;
        let height = d.u32("height")?;
        let width = d.u32("width")?;
        // Each PointField takes at least 13 bytes (length, offset, datatype, count).
        let n = d.count("fields", Part::Count, 13)?;
        let mut fields = Vec::new();
        for i in 0..n {
            d.elem = Some(("fields", i));
            fields.push(PointFieldMsg {
                name: d.string("name")?,
                offset: d.u32("offset")?,
                datatype: d.u8("datatype")?,
                count: d.u32("count")?,
            });
        }
        d.elem = None;
        Ok(Self {
            header,
            height,
            width,
            fields,
            is_bigendian: d.bool("is_bigendian")?,
            point_step: d.u32("point_step")?,
            row_step: d.u32("row_step")?,
            data: d.u8_seq("data")?,
            is_dense: d.bool("is_dense")?,
        })
    }
}

impl MarkerMsg {
    /// ROS 1 leaves out the fields Noetic's Marker does not have.
    fn encode(&self, e: &mut Enc, seq: u32) {
        let cdr = e.wire == Wire::Cdr;
        e.header(&self.header, seq);
        e.string(&self.ns);
        e.i32(self.id);
        e.i32(self.type_);
        e.i32(self.action);
        e.f64s(&self.pose.position);
        e.f64s(&self.pose.orientation);
        e.f64s(&self.scale);
        self.color.encode(e);
        // ROS 1 `duration` nsecs is i32: the same four bytes (see `DurationMsg`).
        e.i32(self.lifetime.sec);
        e.u32(self.lifetime.nanosec);
        e.bool(self.frame_locked);
        e.len(self.points.len());
        for p in &self.points {
            e.f64s(p);
        }
        e.len(self.colors.len());
        for c in &self.colors {
            c.encode(e);
        }
        if cdr {
            e.string(&self.texture_resource);
            self.texture.encode(e, 0);
            e.len(self.uv_coordinates.len());
            for uv in &self.uv_coordinates {
                e.f32(uv.u);
                e.f32(uv.v);
            }
        }
        e.string(&self.text);
        e.string(&self.mesh_resource);
        if cdr {
            e.string(&self.mesh_file.filename);
            e.u8_seq(&self.mesh_file.data);
        }
        e.bool(self.mesh_use_embedded_materials);
    }

    fn decode(d: &mut Dec<'_>) -> Result<Self, MsgError> {
        let cdr = d.wire == Wire::Cdr;
        let mut m = Self {
            header: d.header()?,
            ns: d.string("ns")?,
            id: d.i32("id")?,
            type_: d.i32("type")?,
            action: d.i32("action")?,
            pose: PoseMsg {
                position: d.f64s("pose.position")?,
                orientation: d.f64s("pose.orientation")?,
            },
            scale: d.f64s("scale")?,
            color: ColorRgbaMsg::decode(d, "color")?,
            lifetime: DurationMsg {
                sec: d.i32("lifetime.sec")?,
                nanosec: d.u32("lifetime.nanosec")?,
            },
            frame_locked: d.bool("frame_locked")?,
            ..Default::default()
        };
        let n = d.count("points", Part::Count, 24)?;
        for _ in 0..n {
            m.points.push(d.f64s("points")?);
        }
        let n = d.count("colors", Part::Count, 16)?;
        for _ in 0..n {
            m.colors.push(ColorRgbaMsg::decode(d, "colors")?);
        }
        if cdr {
            m.texture_resource = d.string("texture_resource")?;
            m.texture = CompressedImageMsg::decode(d)?;
            let n = d.count("uv_coordinates", Part::Count, 8)?;
            for _ in 0..n {
                m.uv_coordinates.push(UvCoordinateMsg {
                    u: d.f32("uv_coordinates")?,
                    v: d.f32("uv_coordinates")?,
                });
            }
        }
        m.text = d.string("text")?;
        m.mesh_resource = d.string("mesh_resource")?;
        if cdr {
            m.mesh_file = MeshFileMsg {
                filename: d.string("mesh_file.filename")?,
                data: d.u8_seq("mesh_file.data")?,
            };
        }
        m.mesh_use_embedded_materials = d.bool("mesh_use_embedded_materials")?;
        Ok(m)
    }
}

impl MarkerArrayMsg {
    fn encode(&self, e: &mut Enc, _seq: u32) {
        e.len(self.markers.len());
        for m in &self.markers {
            m.encode(e, 0);
        }
    }

    fn decode(d: &mut Dec<'_>) -> Result<Self, MsgError> {
        // As in TFMessage: each element takes at least a byte, and memory follows the input.
        let n = d.count("markers", Part::Count, 1)?;
        let mut markers = Vec::new();
        for i in 0..n {
            d.elem = Some(("markers", i));
            markers.push(MarkerMsg::decode(d)?);
        }
        d.elem = None;
        Ok(Self { markers })
    }
}

impl PoseStampedMsg {
    fn encode(&self, e: &mut Enc, seq: u32) {
        e.header(&self.header, seq);
        e.f64s(&self.pose.position);
        e.f64s(&self.pose.orientation);
    }

    fn decode(d: &mut Dec<'_>) -> Result<Self, MsgError> {
        Ok(Self {
            header: d.header()?,
            pose: PoseMsg {
                position: d.f64s("pose.position")?,
                orientation: d.f64s("pose.orientation")?,
            },
        })
    }
}

impl PathMsg {
    fn encode(&self, e: &mut Enc, seq: u32) {
        e.header(&self.header, seq);
        e.len(self.poses.len());
        for p in &self.poses {
            p.encode(e, 0);
        }
    }

    fn decode(d: &mut Dec<'_>) -> Result<Self, MsgError> {
        let header = d.header()?;
        let n = d.count("poses", Part::Count, 1)?;
        let mut poses = Vec::new();
        for i in 0..n {
            d.elem = Some(("poses", i));
            poses.push(PoseStampedMsg::decode(d)?);
        }
        d.elem = None;
        Ok(Self { header, poses })
    }
}

/// Implements [`RosMessage`] from a type's inherent `encode`/`decode`.
macro_rules! ros_message {
    ($ty:ty, $name:literal, $ros2:literal, $ros1:literal, $md5:literal, $def2:expr, $def1:expr) => {
        impl RosMessage for $ty {
            const ROS2_TYPE: &'static str = $ros2;
            const ROS1_TYPE: &'static str = $ros1;
            const ROS1_MD5: &'static str = $md5;

            fn ros2_definition() -> &'static str {
                $def2
            }

            fn ros1_definition() -> &'static str {
                $def1
            }

            fn to_cdr(&self) -> Vec<u8> {
                let mut e = Enc::new(Wire::Cdr);
                self.encode(&mut e, 0);
                e.buf
            }

            fn from_cdr(bytes: &[u8]) -> Result<Self, MsgError> {
                decode_all(bytes, Wire::Cdr, $name, Self::decode)
            }

            fn to_ros1(&self, seq: u32) -> Vec<u8> {
                let mut e = Enc::new(Wire::Ros1);
                self.encode(&mut e, seq);
                e.buf
            }

            fn from_ros1(bytes: &[u8]) -> Result<Self, MsgError> {
                decode_all(bytes, Wire::Ros1, $name, Self::decode)
            }
        }
    };
}

ros_message!(
    LaserScanMsg,
    "LaserScan",
    "sensor_msgs/msg/LaserScan",
    "sensor_msgs/LaserScan",
    "90c7ef2dc6895d81024acba2ac42f369",
    LASER_SCAN_ROS2,
    LASER_SCAN_ROS1
);
ros_message!(
    ImageMsg,
    "Image",
    "sensor_msgs/msg/Image",
    "sensor_msgs/Image",
    "060021388200f6f0f447d0fcd9c64743",
    IMAGE_ROS2,
    IMAGE_ROS1
);
ros_message!(
    CompressedImageMsg,
    "CompressedImage",
    "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/CompressedImage",
    "8f7a12909da2c9d3332d540a0977563f",
    COMPRESSED_IMAGE_ROS2,
    COMPRESSED_IMAGE_ROS1
);
ros_message!(
    CameraInfoMsg,
    "CameraInfo",
    "sensor_msgs/msg/CameraInfo",
    "sensor_msgs/CameraInfo",
    "c9a58c1b0b154e0e6da7578cb991d214",
    CAMERA_INFO_ROS2,
    CAMERA_INFO_ROS1
);
ros_message!(
    TransformStampedMsg,
    "TransformStamped",
    "geometry_msgs/msg/TransformStamped",
    "geometry_msgs/TransformStamped",
    "b5764a33bfeb3588febc2682852579b0",
    TRANSFORM_STAMPED_ROS2,
    TRANSFORM_STAMPED_ROS1
);
ros_message!(
    TfMessage,
    "TFMessage",
    "tf2_msgs/msg/TFMessage",
    "tf2_msgs/TFMessage",
    "94810edda583a504dfda3829e70d7eec",
    TF_MESSAGE_ROS2,
    TF_MESSAGE_ROS1
);
ros_message!(
    OdometryMsg,
    "Odometry",
    "nav_msgs/msg/Odometry",
    "nav_msgs/Odometry",
    "cd5e73d190d741a2f92e81eda573aca7",
    ODOMETRY_ROS2,
    ODOMETRY_ROS1
);

ros_message!(
    PointCloud2Msg,
    "PointCloud2",
    "sensor_msgs/msg/PointCloud2",
    "sensor_msgs/PointCloud2",
    "1158d486dd51d683ce2f1be655c3c181",
    POINT_CLOUD2_ROS2,
    POINT_CLOUD2_ROS1
);
ros_message!(
    MarkerMsg,
    "Marker",
    "visualization_msgs/msg/Marker",
    "visualization_msgs/Marker",
    "4048c9de2a16f4ae8e0538085ebf1b97",
    MARKER_ROS2,
    MARKER_ROS1
);
ros_message!(
    MarkerArrayMsg,
    "MarkerArray",
    "visualization_msgs/msg/MarkerArray",
    "visualization_msgs/MarkerArray",
    "d155b9ce5188fbaf89745847fd5882d7",
    MARKER_ARRAY_ROS2,
    MARKER_ARRAY_ROS1
);
ros_message!(
    PoseStampedMsg,
    "PoseStamped",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/PoseStamped",
    "d3812c3cbc69362b77dc0b19b345f8f5",
    POSE_STAMPED_ROS2,
    POSE_STAMPED_ROS1
);
ros_message!(
    PathMsg,
    "Path",
    "nav_msgs/msg/Path",
    "nav_msgs/Path",
    "6227e2b7e9cce15051f669a5e197bbf7",
    PATH_ROS2,
    PATH_ROS1
);

/// Whether `data` parses as the ROS 2 type `type_name` in `encoding` (`ros1`, or `cdr`):
/// `None` for a type (or encoding) this crate has no decoder for. Used to drop messages a
/// container without checksums (a ROS 1 bag) hands out damaged.
pub fn check_message(type_name: &str, encoding: &str, data: &[u8]) -> Option<Result<(), MsgError>> {
    fn check<M: RosMessage>(encoding: &str, data: &[u8]) -> Option<Result<(), MsgError>> {
        match encoding {
            "ros1" => Some(M::from_ros1(data).map(|_| ())),
            "cdr" => Some(M::from_cdr(data).map(|_| ())),
            _ => None,
        }
    }
    macro_rules! by_type {
        ($($ty:ty),*) => {
            $(if type_name == <$ty>::ROS2_TYPE {
                return check::<$ty>(encoding, data);
            })*
        };
    }
    by_type!(
        LaserScanMsg,
        ImageMsg,
        CompressedImageMsg,
        CameraInfoMsg,
        TransformStampedMsg,
        TfMessage,
        OdometryMsg,
        PointCloud2Msg,
        MarkerMsg,
        MarkerArrayMsg,
        PoseStampedMsg,
        PathMsg
    );
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::{BTreeSet, HashMap};
    use std::fmt::Debug;

    fn header(frame: &str) -> Header {
        Header {
            stamp: Time::new(1_700_000_000, 123_456_789),
            frame_id: frame.into(),
        }
    }

    fn scan() -> LaserScanMsg {
        LaserScanMsg {
            header: header("laser"),
            angle_min: -3.1,
            angle_max: 3.1,
            angle_increment: 0.0175,
            time_increment: 1e-4,
            scan_time: 0.1,
            range_min: 0.15,
            range_max: 12.0,
            ranges: (0..37).map(|i| i as f32 * 0.25).collect(),
            intensities: (0..37).map(|i| (i % 5) as f32).collect(),
        }
    }

    fn image() -> ImageMsg {
        ImageMsg {
            header: header("camera_optical"),
            height: 2,
            width: 3,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 9,
            data: (0..18).collect(),
        }
    }

    fn compressed() -> CompressedImageMsg {
        CompressedImageMsg {
            header: header("cam"),
            format: "jpeg".into(),
            data: vec![0xff, 0xd8, 0xff, 0xe0, 1, 2, 3],
        }
    }

    /// What a calibrated 640x480 camera publishes (plumb_bob, numbers of a real calibration).
    fn camera_info() -> CameraInfoMsg {
        CameraInfoMsg {
            header: header("usb_cam"),
            height: 480,
            width: 640,
            distortion_model: "plumb_bob".into(),
            d: vec![-0.059, 0.021, 0.0005, -0.0004, 0.0],
            k: [503.2, 0.0, 318.9, 0.0, 502.7, 241.3, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                498.1, 0.0, 319.0, 0.0, 0.0, 499.5, 241.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            binning_x: 1,
            binning_y: 2,
            roi: RegionOfInterestMsg {
                x_offset: 3,
                y_offset: 4,
                height: 100,
                width: 200,
                do_rectify: true,
            },
        }
    }

    fn transform(i: u32) -> TransformStampedMsg {
        TransformStampedMsg {
            header: header("odom"),
            child_frame_id: format!("base_link{i}"),
            transform: TransformMsg {
                translation: [1.0 + f64::from(i), -2.0, 0.5],
                rotation: [0.0, 0.0, 0.382_683_4, 0.923_879_5],
            },
        }
    }

    fn tf() -> TfMessage {
        TfMessage {
            transforms: vec![transform(0), transform(1), transform(2)],
        }
    }

    fn odom() -> OdometryMsg {
        let mut m = OdometryMsg {
            header: header("odom"),
            child_frame_id: "base_link".into(),
            ..Default::default()
        };
        m.pose.pose.position = [1.0, 2.0, 0.0];
        m.pose.pose.orientation = [0.0, 0.0, 0.1, 0.995];
        m.pose.covariance = std::array::from_fn(|i| i as f64 * 0.01);
        m.twist.twist.linear = [0.3, 0.0, 0.0];
        m.twist.twist.angular = [0.0, 0.0, -0.2];
        m.twist.covariance = std::array::from_fn(|i| 1.0 - i as f64 * 0.01);
        m
    }

    /// Both encodings round-trip, every strict prefix is an error, and no single-byte mutation
    /// panics.
    fn check<M: RosMessage + PartialEq + Debug>(m: &M) {
        let cdr = m.to_cdr();
        let ros1 = m.to_ros1(42);
        assert_eq!(&M::from_cdr(&cdr).unwrap(), m);
        assert_eq!(&M::from_ros1(&ros1).unwrap(), m);
        for len in 0..cdr.len() {
            assert!(
                M::from_cdr(&cdr[..len]).is_err(),
                "CDR prefix of {len} bytes decoded"
            );
        }
        for len in 0..ros1.len() {
            assert!(
                M::from_ros1(&ros1[..len]).is_err(),
                "ROS 1 prefix of {len} bytes decoded"
            );
        }
        for (bytes, cdr_wire) in [(cdr, true), (ros1, false)] {
            for i in 0..bytes.len() {
                for flip in [0x01, 0x80, 0xff] {
                    let mut b = bytes.clone();
                    b[i] ^= flip;
                    // Only that it returns; the result may be Ok with different values.
                    let _ = if cdr_wire {
                        M::from_cdr(&b).map(|_| ())
                    } else {
                        M::from_ros1(&b).map(|_| ())
                    };
                }
            }
        }
    }

    #[test]
    fn every_type_round_trips_and_rejects_truncation() {
        check(&scan());
        check(&image());
        check(&compressed());
        check(&transform(7));
        check(&tf());
        check(&TfMessage::default());
        check(&odom());
        check(&LaserScanMsg::default());
        check(&camera_info());
        check(&CameraInfoMsg::default());
    }

    /// CameraInfo's layout worked out from the rules: where each field lands, in both formats.
    #[test]
    fn camera_info_layout() {
        let m = camera_info();
        // CDR: header "usb_cam" (stamp rel 0..8, length at 8, "usb_cam\0" 12..20), height at
        // 20, width 24, "plumb_bob\0" length at 28 and bytes 32..42, `d` count at 44 (aligned
        // to 4), its first float64 at 48 (aligned to 8).
        let b = m.to_cdr();
        let at = |rel: usize| 4 + rel;
        assert_eq!(&b[at(20)..at(28)], &[0xe0, 1, 0, 0, 0x80, 2, 0, 0]);
        assert_eq!(&b[at(28)..at(32)], &10u32.to_le_bytes());
        assert_eq!(&b[at(32)..at(42)], b"plumb_bob\0");
        assert_eq!(&b[at(44)..at(48)], &5u32.to_le_bytes());
        assert_eq!(&b[at(48)..at(56)], &(-0.059f64).to_le_bytes());
        // Then k, r, p (30 float64 without counts), two binnings and the ROI: 5 u32 and a bool.
        let k_at = at(48 + 5 * 8);
        assert_eq!(&b[k_at..k_at + 8], &503.2f64.to_le_bytes());
        assert_eq!(b.len(), k_at + 30 * 8 + 6 * 4 + 1);
        assert_eq!(*b.last().unwrap(), 1);
        // ROS 1: no alignment, no NUL, seq first: `D` count right after the string.
        let r = m.to_ros1(3);
        assert_eq!(&r[..4], &3u32.to_le_bytes());
        let d_at = 4 + 8 + 4 + 7 + 8 + 4 + 9;
        assert_eq!(&r[d_at - 9..d_at], b"plumb_bob");
        assert_eq!(&r[d_at..d_at + 4], &5u32.to_le_bytes());
        assert_eq!(r.len(), d_at + 4 + 35 * 8 + 6 * 4 + 1);
        // An absurd `d` count is refused before allocating.
        let mut bad = b.clone();
        bad[at(44)..at(48)].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(
            CameraInfoMsg::from_cdr(&bad),
            Err(MsgError::BadCount { offset, .. }) if offset == at(44)
        ));
    }

    /// sensor_msgs/LaserScan in CDR worked out by hand from the CDR rules.
    fn tiny_scan() -> LaserScanMsg {
        LaserScanMsg {
            header: Header {
                stamp: Time::new(1, 2),
                frame_id: "laser".into(),
            },
            angle_min: 1.0,
            angle_max: 2.0,
            angle_increment: 0.5,
            time_increment: 0.25,
            scan_time: 4.0,
            range_min: 0.0,
            range_max: 8.0,
            ranges: vec![1.0, -2.0],
            intensities: vec![],
        }
    }

    #[rustfmt::skip]
    const TINY_SCAN_CDR: [u8; 68] = [
        0x00, 0x01, 0x00, 0x00,             // encapsulation: CDR little-endian
        0x01, 0x00, 0x00, 0x00,             // rel 0: header.stamp.sec = 1
        0x02, 0x00, 0x00, 0x00,             // rel 4: header.stamp.nanosec = 2
        0x06, 0x00, 0x00, 0x00,             // rel 8: frame_id length 6 (5 + NUL)
        b'l', b'a', b's', b'e', b'r', 0x00, // rel 12..18: "laser\0"
        0x00, 0x00,                         // rel 18..20: padding to align angle_min to 4
        0x00, 0x00, 0x80, 0x3f,             // rel 20: angle_min 1.0
        0x00, 0x00, 0x00, 0x40,             // angle_max 2.0
        0x00, 0x00, 0x00, 0x3f,             // angle_increment 0.5
        0x00, 0x00, 0x80, 0x3e,             // time_increment 0.25
        0x00, 0x00, 0x80, 0x40,             // scan_time 4.0
        0x00, 0x00, 0x00, 0x00,             // range_min 0.0
        0x00, 0x00, 0x00, 0x41,             // range_max 8.0
        0x02, 0x00, 0x00, 0x00,             // byte 52: ranges count 2
        0x00, 0x00, 0x80, 0x3f,             // 1.0
        0x00, 0x00, 0x00, 0xc0,             // -2.0
        0x00, 0x00, 0x00, 0x00,             // intensities count 0
    ];

    #[test]
    fn tiny_laser_scan_cdr_bytes_match_hand_computed() {
        assert_eq!(tiny_scan().to_cdr(), TINY_SCAN_CDR);
        assert_eq!(LaserScanMsg::from_cdr(&TINY_SCAN_CDR).unwrap(), tiny_scan());
    }

    #[test]
    fn tiny_laser_scan_ros1_bytes_match_hand_computed() {
        let mut want = vec![7, 0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0, 5, 0, 0, 0];
        want.extend_from_slice(b"laser"); // no NUL, no padding in ROS 1
        want.extend_from_slice(&TINY_SCAN_CDR[24..]); // the rest is the same, unaligned
        assert_eq!(tiny_scan().to_ros1(7), want);
        assert_eq!(LaserScanMsg::from_ros1(&want).unwrap(), tiny_scan());
    }

    #[test]
    fn errors_name_field_and_offset() {
        let err = LaserScanMsg::from_cdr(&TINY_SCAN_CDR[..55]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "LaserScan: need 4 bytes for `ranges` count at byte 52, only 3 left"
        );
        let err = LaserScanMsg::from_cdr(&TINY_SCAN_CDR[..23]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "LaserScan: need 2 bytes for padding before `angle_min` at byte 22, only 1 left"
        );
        // An element of TFMessage is named with its index.
        let bytes = tf().to_cdr();
        let err = TfMessage::from_cdr(&bytes[..bytes.len() - 1]).unwrap_err();
        assert!(
            err.to_string()
                .contains("`transforms[2].transform.rotation`"),
            "{err}"
        );
    }

    #[test]
    fn absurd_counts_are_refused_before_allocating() {
        let mut bytes = TINY_SCAN_CDR;
        bytes[52..56].copy_from_slice(&u32::MAX.to_le_bytes());
        let err = LaserScanMsg::from_cdr(&bytes).unwrap_err();
        assert!(
            matches!(err, MsgError::BadCount { offset: 52, .. }),
            "{err}"
        );
        let mut bytes = tf().to_ros1(0);
        bytes[..4].copy_from_slice(&u32::MAX.to_le_bytes());
        let err = TfMessage::from_ros1(&bytes).unwrap_err();
        assert!(matches!(err, MsgError::BadCount { offset: 0, .. }), "{err}");
        // A string length past the end.
        let mut bytes = TINY_SCAN_CDR;
        bytes[12..16].copy_from_slice(&1000u32.to_le_bytes());
        assert!(matches!(
            LaserScanMsg::from_cdr(&bytes),
            Err(MsgError::BadCount { offset: 12, .. })
        ));
    }

    #[test]
    fn cdr_envelope_rules() {
        let mut big_endian = TINY_SCAN_CDR;
        big_endian[1] = 0x00;
        assert!(matches!(
            LaserScanMsg::from_cdr(&big_endian),
            Err(MsgError::Encapsulation { .. })
        ));
        let mut no_nul = TINY_SCAN_CDR;
        no_nul[21] = b'!';
        assert!(matches!(
            LaserScanMsg::from_cdr(&no_nul),
            Err(MsgError::MissingNul { offset: 12, .. })
        ));
        // Up to 3 bytes of end padding are accepted, 4 are not.
        let mut padded = TINY_SCAN_CDR.to_vec();
        padded.extend_from_slice(&[0, 0, 0]);
        assert_eq!(LaserScanMsg::from_cdr(&padded).unwrap(), tiny_scan());
        padded.push(0);
        assert!(matches!(
            LaserScanMsg::from_cdr(&padded),
            Err(MsgError::Trailing { left: 4, .. })
        ));
        let mut ros1 = tiny_scan().to_ros1(0);
        ros1.push(0);
        assert!(matches!(
            LaserScanMsg::from_ros1(&ros1),
            Err(MsgError::Trailing { left: 1, .. })
        ));
    }

    #[test]
    fn cdr_aligns_float64_to_8() {
        // "odom\0" ends at rel 17; child_frame_id length at rel 20, "base_link\0" to rel 34,
        // then 6 bytes of padding so pose.position.x starts at rel 40 (byte 44).
        let bytes = odom().to_cdr();
        assert_eq!(&bytes[24..28], &10u32.to_le_bytes());
        assert_eq!(&bytes[38..44], &[0; 6]);
        assert_eq!(&bytes[44..52], &1.0f64.to_le_bytes());
        assert_eq!(bytes.len(), 44 + (7 + 36 + 6 + 36) * 8);
    }

    #[test]
    fn ros1_seq_goes_to_the_top_header_only() {
        assert_eq!(
            &odom().to_ros1(0xdead_beef)[..4],
            &0xdead_beefu32.to_le_bytes()
        );
        // TFMessage: count, then each TransformStamped's header.seq = 0.
        assert_eq!(&tf().to_ros1(99)[..8], &[3, 0, 0, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn time_conversions() {
        assert_eq!(Time::from_secs_f64(1.5), Time::new(1, 500_000_000));
        assert_eq!(Time::from_secs_f64(-1.25), Time::new(-2, 750_000_000));
        assert_eq!(Time::from_secs_f64(2.999_999_999_9), Time::new(3, 0));
        assert_eq!(Time::from_secs_f64(f64::NAN), Time::default());
        assert_eq!(Time::from_secs_f64(1e20), Time::new(i32::MAX, 999_999_999));
        assert_eq!(Time::from_secs_f64(-1e20), Time::new(i32::MIN, 0));
        assert!(
            (Time::new(1_700_000_000, 250_000_000).to_secs_f64() - 1_700_000_000.25).abs() < 1e-6
        );
        assert_eq!(Time::new(3, 7).to_nanos(), 3_000_000_007);
        assert_eq!(Time::new(-1, 0).to_nanos(), 0);
        assert_eq!(Time::from_nanos(3_000_000_007), Time::new(3, 7));
        assert_eq!(Time::from_nanos(u64::MAX), Time::new(i32::MAX, 999_999_999));
    }

    // --- Definitions, checked independently of the constants -----------------------------------

    /// Splits a full definition into the root text and its `(type, text)` dependency blocks.
    fn split_definition(full: &str) -> (&str, Vec<(&str, &str)>) {
        let sep = format!("\n{}\nMSG: ", "=".repeat(80));
        let mut parts = full.split(sep.as_str());
        let root = parts.next().unwrap();
        let deps = parts
            .map(|p| p.split_once('\n').expect("MSG: line ends in a newline"))
            .collect();
        (root, deps)
    }

    /// `(type, name)` of each field and `(type, name, value)` of each constant, in file order;
    /// ROS 2 default values after the name are dropped.
    type Parsed<'a> = (Vec<(&'a str, &'a str)>, Vec<(&'a str, &'a str, &'a str)>);

    fn parse_msg(text: &str) -> Parsed<'_> {
        let (mut fields, mut constants) = (Vec::new(), Vec::new());
        for line in text.lines() {
            let line = line.split('#').next().unwrap().trim();
            if line.is_empty() {
                continue;
            }
            let (ty, rest) = line.split_once(char::is_whitespace).unwrap();
            let rest = rest.trim();
            if let Some((name, value)) = rest.split_once('=') {
                constants.push((ty, name.trim(), value.trim()));
            } else {
                fields.push((ty, rest.split_whitespace().next().unwrap()));
            }
        }
        (fields, constants)
    }

    const ROS1_BUILTINS: &[&str] = &[
        "bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64",
        "uint64", "float32", "float64", "string", "time", "duration",
    ];

    /// The full type name a field type refers to (ROS 1 rules: bare `Header` is std_msgs).
    fn resolve(ty: &str, package: &str) -> String {
        let bare = ty.split('[').next().unwrap();
        if bare == "Header" {
            "std_msgs/Header".into()
        } else if bare.contains('/') {
            bare.into()
        } else {
            format!("{package}/{bare}")
        }
    }

    /// genmsg's `compute_md5`: constants (`type name=value`) first, then fields, builtin
    /// fields as `type name` (array suffix kept), message fields as `md5 name` (array suffix
    /// dropped), one per line, no trailing newline.
    fn genmsg_md5(name: &str, texts: &HashMap<String, String>) -> String {
        use md5::{Digest, Md5};
        let package = name.split('/').next().unwrap();
        let (fields, constants) = parse_msg(&texts[name]);
        let mut lines: Vec<String> = constants
            .iter()
            .map(|(ty, n, v)| format!("{ty} {n}={v}"))
            .collect();
        for (ty, field) in fields {
            let bare = ty.split('[').next().unwrap();
            if ROS1_BUILTINS.contains(&bare) {
                lines.push(format!("{ty} {field}"));
            } else {
                let sub = genmsg_md5(&resolve(ty, package), texts);
                lines.push(format!("{sub} {field}"));
            }
        }
        Md5::digest(lines.join("\n").as_bytes())
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect()
    }

    fn check_md5<M: RosMessage>() {
        let (root, deps) = split_definition(M::ros1_definition());
        let mut texts: HashMap<String, String> = deps
            .iter()
            .map(|(n, t)| (n.to_string(), t.to_string()))
            .collect();
        texts.insert(M::ROS1_TYPE.into(), root.into());
        assert_eq!(
            genmsg_md5(M::ROS1_TYPE, &texts),
            M::ROS1_MD5,
            "{}",
            M::ROS1_TYPE
        );
    }

    #[test]
    fn ros1_md5_sums_follow_from_the_definitions() {
        check_md5::<LaserScanMsg>();
        check_md5::<ImageMsg>();
        check_md5::<CameraInfoMsg>();
        check_md5::<CompressedImageMsg>();
        check_md5::<TransformStampedMsg>();
        check_md5::<TfMessage>();
        check_md5::<OdometryMsg>();
        check_md5::<PointCloud2Msg>();
        check_md5::<MarkerMsg>();
        check_md5::<MarkerArrayMsg>();
        check_md5::<PoseStampedMsg>();
        check_md5::<PathMsg>();
    }

    /// Dependency order as the tools write it: genmsg (ROS 1) lists dependencies depth first in
    /// field order; rosbag2 (ROS 2) depth first with each type's dependencies as a sorted set.
    fn expected_order(
        root: &str,
        root_pkg: &str,
        texts: &HashMap<&str, &str>,
        ros2: bool,
    ) -> Vec<String> {
        fn deps_of(text: &str, pkg: &str, ros2: bool) -> Vec<String> {
            let (fields, _) = parse_msg(text);
            let builtins: &[&str] = if ros2 {
                &[
                    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
                    "uint16", "int32", "uint32", "int64", "uint64", "string",
                ]
            } else {
                ROS1_BUILTINS
            };
            let mut out: Vec<String> = fields
                .iter()
                .map(|(ty, _)| *ty)
                .filter(|ty| !builtins.contains(&ty.split('[').next().unwrap()))
                .map(|ty| resolve(ty, pkg))
                .collect();
            if ros2 {
                out = out
                    .into_iter()
                    .collect::<BTreeSet<_>>()
                    .into_iter()
                    .collect();
            }
            out
        }
        fn walk(
            text: &str,
            pkg: &str,
            texts: &HashMap<&str, &str>,
            ros2: bool,
            seen: &mut Vec<String>,
        ) {
            for d in deps_of(text, pkg, ros2) {
                if seen.contains(&d) {
                    continue;
                }
                seen.push(d.clone());
                let sub = texts
                    .get(d.as_str())
                    .unwrap_or_else(|| panic!("{d} missing"));
                walk(sub, d.split('/').next().unwrap(), texts, ros2, seen);
            }
        }
        let mut seen = Vec::new();
        walk(root, root_pkg, texts, ros2, &mut seen);
        seen
    }

    fn check_definitions<M: RosMessage>() {
        for (full, ros2) in [(M::ros1_definition(), false), (M::ros2_definition(), true)] {
            let (root, deps) = split_definition(full);
            let texts: HashMap<&str, &str> = deps.iter().copied().collect();
            let pkg = M::ROS1_TYPE.split('/').next().unwrap();
            let want = expected_order(root, pkg, &texts, ros2);
            let got: Vec<&str> = deps.iter().map(|(n, _)| *n).collect();
            assert_eq!(got, want, "{} (ros2: {ros2})", M::ROS1_TYPE);
            // The same dependency has the same text wherever it appears.
            for (name, text) in &deps {
                let canonical = match (*name, ros2) {
                    ("std_msgs/Header", false) => header1!(),
                    ("std_msgs/Header", true) => header2!(),
                    ("builtin_interfaces/Time", _) => time2!(),
                    ("geometry_msgs/Quaternion", false) => quaternion1!(),
                    ("geometry_msgs/Quaternion", true) => quaternion2!(),
                    ("geometry_msgs/Point", _) => point!(),
                    ("geometry_msgs/Pose", _) => pose!(),
                    ("geometry_msgs/Vector3", _) => vector3!(),
                    ("std_msgs/ColorRGBA", _) => color_rgba!(),
                    ("builtin_interfaces/Duration", _) => duration2!(),
                    ("sensor_msgs/PointField", _) => point_field!(),
                    ("visualization_msgs/Marker", false) => marker1!(),
                    ("visualization_msgs/Marker", true) => marker2!(),
                    _ => continue,
                };
                assert_eq!(*text, canonical, "{name} in {}", M::ROS1_TYPE);
            }
        }
        // ROS 2 names `pkg/msg/Type`.
        assert_eq!(M::ROS2_TYPE.replace("/msg/", "/"), M::ROS1_TYPE);
    }

    #[test]
    fn definitions_list_dependencies_in_tool_order() {
        check_definitions::<LaserScanMsg>();
        check_definitions::<ImageMsg>();
        check_definitions::<CameraInfoMsg>();
        check_definitions::<CompressedImageMsg>();
        check_definitions::<TransformStampedMsg>();
        check_definitions::<TfMessage>();
        check_definitions::<OdometryMsg>();
        check_definitions::<PointCloud2Msg>();
        check_definitions::<MarkerMsg>();
        check_definitions::<MarkerArrayMsg>();
        check_definitions::<PoseStampedMsg>();
        check_definitions::<PathMsg>();
    }

    fn cloud2() -> PointCloud2Msg {
        let fields = ["x", "y", "z"]
            .iter()
            .enumerate()
            .map(|(i, n)| PointFieldMsg {
                name: (*n).into(),
                offset: 4 * i as u32,
                datatype: PointFieldMsg::FLOAT32,
                count: 1,
            })
            .chain([PointFieldMsg {
                name: "source".into(),
                offset: 12,
                datatype: PointFieldMsg::UINT8,
                count: 1,
            }])
            .collect();
        PointCloud2Msg {
            header: header("odom"),
            height: 1,
            width: 2,
            fields,
            is_bigendian: false,
            point_step: 13,
            row_step: 26,
            data: (0..26).collect(),
            is_dense: true,
        }
    }

    /// A marker with only the fields ROS 1 has set (so both encodings round-trip it).
    fn marker(id: i32) -> MarkerMsg {
        MarkerMsg {
            header: header("odom"),
            ns: "objects".into(),
            id,
            type_: MarkerMsg::CUBE,
            action: MarkerMsg::ADD,
            pose: PoseMsg {
                position: [1.0, -2.0, 0.5],
                orientation: [0.0, 0.0, 0.382_683_4, 0.923_879_5],
            },
            scale: [0.1, 0.6, 1.0],
            color: ColorRgbaMsg {
                r: 1.0,
                g: 0.5,
                b: 0.25,
                a: 0.6,
            },
            lifetime: DurationMsg {
                sec: 2,
                nanosec: 500,
            },
            frame_locked: true,
            points: vec![[1.0, 2.0, 3.0], [-1.0, 0.0, 0.5]],
            colors: vec![ColorRgbaMsg::default()],
            text: "3: 1.10 m".into(),
            mesh_resource: String::new(),
            mesh_use_embedded_materials: true,
            ..Default::default()
        }
    }

    /// A marker with Humble's texture and mesh fields set too.
    fn marker_humble() -> MarkerMsg {
        MarkerMsg {
            texture_resource: "embedded://tex".into(),
            texture: compressed(),
            uv_coordinates: vec![
                UvCoordinateMsg { u: 0.0, v: 1.0 },
                UvCoordinateMsg { u: 0.5, v: 0.25 },
            ],
            mesh_file: MeshFileMsg {
                filename: "box.stl".into(),
                data: vec![1, 2, 3],
            },
            ..marker(9)
        }
    }

    fn path() -> PathMsg {
        PathMsg {
            header: header("odom"),
            poses: (0..3)
                .map(|i| PoseStampedMsg {
                    header: header("odom"),
                    pose: PoseMsg {
                        position: [f64::from(i), 0.5, 0.0],
                        orientation: [0.0, 0.0, 0.1 * f64::from(i), 1.0],
                    },
                })
                .collect(),
        }
    }

    #[test]
    fn map_types_round_trip_and_reject_truncation() {
        check(&cloud2());
        check(&PointCloud2Msg::default());
        check(&marker(1));
        check(&MarkerMsg::default());
        check(&MarkerArrayMsg {
            markers: vec![marker(1), marker(2)],
        });
        check(&MarkerArrayMsg::default());
        check(&path().poses[1]);
        check(&path());
        check(&PathMsg::default());
    }

    #[test]
    fn humble_only_marker_fields_travel_in_cdr_only() {
        let m = marker_humble();
        let array = MarkerArrayMsg {
            markers: vec![m.clone(), marker(2)],
        };
        assert_eq!(MarkerMsg::from_cdr(&m.to_cdr()).unwrap(), m);
        assert_eq!(MarkerArrayMsg::from_cdr(&array.to_cdr()).unwrap(), array);
        // ROS 1 drops them, and reads back their defaults.
        assert_eq!(m.to_ros1(0), marker(9).to_ros1(0));
        assert_eq!(MarkerMsg::from_ros1(&m.to_ros1(0)).unwrap(), marker(9));
        // Every strict prefix of the CDR is still an error.
        let cdr = m.to_cdr();
        for len in 0..cdr.len() {
            assert!(MarkerMsg::from_cdr(&cdr[..len]).is_err(), "{len}");
        }
    }

    #[test]
    fn point_cloud2_cdr_layout() {
        // Header "odom": stamp at rel 0..8, frame_id length at 8, "odom\0" 12..17, pad to 20.
        let bytes = cloud2().to_cdr();
        let at = |rel: usize| 4 + rel;
        assert_eq!(&bytes[at(20)..at(28)], &[1, 0, 0, 0, 2, 0, 0, 0]); // height, width
        assert_eq!(&bytes[at(28)..at(32)], &4u32.to_le_bytes()); // 4 fields
        // fields[0]: name length 2 ("x\0"), pad to 36, offset 0, datatype 7, pad, count 1.
        assert_eq!(&bytes[at(32)..at(36)], &[2, 0, 0, 0]);
        assert_eq!(&bytes[at(36)..at(38)], b"x\0");
        assert_eq!(&bytes[at(40)..at(44)], &0u32.to_le_bytes());
        assert_eq!(bytes[at(44)], PointFieldMsg::FLOAT32);
        assert_eq!(&bytes[at(48)..at(52)], &1u32.to_le_bytes());
        // The last field: is_dense, one byte, no padding after it.
        assert_eq!(*bytes.last().unwrap(), 1);
        let ros1 = cloud2().to_ros1(5);
        assert_eq!(&ros1[..4], &5u32.to_le_bytes());
        assert_eq!(*ros1.last().unwrap(), 1);
    }

    #[test]
    fn ros1_nested_headers_get_seq_zero() {
        // Path: seq, stamp (8), frame_id (4 + 4), pose count, then poses[0].header.seq = 0.
        let b = path().to_ros1(77);
        assert_eq!(&b[..4], &77u32.to_le_bytes());
        assert_eq!(&b[20..24], &3u32.to_le_bytes());
        assert_eq!(&b[24..28], &0u32.to_le_bytes());
        let b = MarkerArrayMsg {
            markers: vec![marker(1)],
        }
        .to_ros1(77);
        assert_eq!(&b[..8], &[1, 0, 0, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn element_errors_name_the_sequence() {
        let bytes = path().to_cdr();
        let err = PathMsg::from_cdr(&bytes[..bytes.len() - 1]).unwrap_err();
        assert!(
            err.to_string().contains("`poses[2].pose.orientation`"),
            "{err}"
        );
        let bytes = cloud2().to_cdr();
        let mut bad = bytes.clone();
        // fields count 4 -> absurd
        bad[32..36].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(
            PointCloud2Msg::from_cdr(&bad),
            Err(MsgError::BadCount { offset: 32, .. })
        ));
    }

    /// Each ROS 2 definition parses: every section has well-formed lines, every non-builtin
    /// field type names a `MSG:` section that is present, and no section appears twice.
    #[test]
    fn ros2_definitions_parse_and_resolve() {
        fn check2<M: RosMessage>() {
            let (root, deps) = split_definition(M::ros2_definition());
            let names: Vec<&str> = deps.iter().map(|(n, _)| *n).collect();
            let unique: BTreeSet<&str> = names.iter().copied().collect();
            assert_eq!(unique.len(), names.len(), "{}: {names:?}", M::ROS2_TYPE);
            let root_name = M::ROS1_TYPE;
            for (name, text) in std::iter::once((root_name, root)).chain(deps.iter().copied()) {
                assert!(text.ends_with('\n'), "{name}");
                assert!(!text.contains("MSG:"), "{name}");
                let pkg = name.split('/').next().unwrap();
                let (fields, constants) = parse_msg(text);
                for (ty, _, value) in constants {
                    assert!(!value.is_empty(), "{name}: constant of {ty}");
                }
                for (ty, field) in fields {
                    let bare = ty.split('[').next().unwrap();
                    if ROS2_BUILTINS.contains(&bare) {
                        continue;
                    }
                    let full = resolve(ty, pkg);
                    assert!(
                        names.contains(&full.as_str()),
                        "{}: {name}.{field} needs {full}",
                        M::ROS2_TYPE
                    );
                }
            }
        }
        check2::<PointCloud2Msg>();
        check2::<MarkerMsg>();
        check2::<MarkerArrayMsg>();
        check2::<PoseStampedMsg>();
        check2::<PathMsg>();
        check2::<OdometryMsg>();
        check2::<CameraInfoMsg>();
        // The field lists that matter to readers.
        let (root, _) = split_definition(MarkerMsg::ros2_definition());
        let (fields, _) = parse_msg(root);
        let names: Vec<&str> = fields.iter().map(|(_, n)| *n).collect();
        assert_eq!(
            names,
            [
                "header",
                "ns",
                "id",
                "type",
                "action",
                "pose",
                "scale",
                "color",
                "lifetime",
                "frame_locked",
                "points",
                "colors",
                "texture_resource",
                "texture",
                "uv_coordinates",
                "text",
                "mesh_resource",
                "mesh_file",
                "mesh_use_embedded_materials"
            ]
        );
        let (root, _) = split_definition(MarkerMsg::ros1_definition());
        let (fields, constants) = parse_msg(root);
        assert_eq!(fields.len(), 15);
        assert_eq!(constants.len(), 16);
    }

    const ROS2_BUILTINS: &[&str] = &[
        "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
        "uint32", "int64", "uint64", "string",
    ];
}
