//! Point-cloud file I/O: read and write LiDAR clouds as PCD (PCL's format) and PLY.
//!
//! # What it is for
//!
//! Loading clouds recorded by ROS/PCL tools from Velodyne, Ouster, Livox, Hesai and similar
//! sensors, and writing clouds that PCL, CloudCompare and Open3D read back. [`PointCloud`] holds
//! the points plus the per-point fields a perception stack uses (intensity, time, ring, colour,
//! label); [`read_cloud`] and [`write_cloud`] pick the format from the file extension, and
//! [`pcd`] and [`ply`] give the byte-level entry points (`parse_*` / `encode_*`, no I/O) and the
//! choice of encoding.
//!
//! # What it is not for
//!
//! - Meshes: PLY faces and other non-vertex elements are skipped.
//! - Organised clouds: a PCD with `HEIGHT` > 1 is flattened row by row; width and height are
//!   not kept.
//! - The PCD `VIEWPOINT`: it is parsed (a garbled one is an error) but not applied; points stay
//!   in the frame they were stored in.
//! - Fields other than those of [`PointCloud`] (normals, curvature, ...): skipped.
//! - Files larger than memory: a file is read whole, then decoded.
//!
//! # Conventions
//!
//! - Points are in metres in the sensor's frame, as stored (frames and units as in the crate's
//!   `geometry` module). They are `f64` in memory and `f32` on disk when written: the writers
//!   round to `f32`, about 7.6 µm at 100 m.
//! - Time is in seconds (`f64`). Files store it as a float in seconds or as an integer in
//!   nanoseconds; the readers convert (see [`pcd::parse_pcd`] for the field names). Whether it
//!   is relative to the frame or absolute is kept as stored.
//! - NaN points (PCL's "no return") are kept by the readers; callers filter, e.g. with
//!   [`PointCloud::filter`].
//! - Field names are matched case-insensitively. Where several names map to one field the first
//!   in the documented priority wins and the others are skipped.

pub mod pcd;
pub mod ply;

use std::path::Path;

use nalgebra::Point3;

pub use pcd::PcdEncoding;
pub use ply::PlyEncoding;

/// A point cloud in the sensor's frame. Optional fields are per point when present.
///
/// Every `Some` vector has one entry per point; [`PointCloud::check`] verifies it, and the
/// writers call it first.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    pub points: Vec<Point3<f64>>,
    pub intensity: Option<Vec<f32>>,
    /// Per-point time in seconds (as stored: relative to the frame or absolute; see `read_*` docs).
    pub time: Option<Vec<f64>>,
    pub ring: Option<Vec<u16>>,
    pub rgb: Option<Vec<[u8; 3]>>,
    /// A small per-point class tag (e.g. 0 = measured LiDAR point, 1 = virtual point), written as a u8 field `label`.
    pub label: Option<Vec<u8>>,
}

/// Options of the writers ([`pcd::encode_pcd_with`], [`ply::encode_ply_with`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriteOptions<'a> {
    /// The name [`PointCloud::label`] is written under: `label` by default; e.g. `source` for a
    /// map whose label says where each point comes from. The readers take only `label` for
    /// [`PointCloud::label`]; a field under another name is skipped, as unknown fields are.
    ///
    /// Must be a non-empty run of ASCII letters, digits and `_`, not starting with a digit,
    /// and not the name of another written field (`x`, `rgb`, `red`, ...): the encoders panic
    /// otherwise, as that is a programming error, not a property of the data.
    pub label_name: &'a str,
}

impl Default for WriteOptions<'_> {
    fn default() -> Self {
        Self {
            label_name: "label",
        }
    }
}

impl WriteOptions<'_> {
    /// Panics unless `label_name` is a usable field name (see the field's docs).
    fn check(&self) {
        const TAKEN: &[&str] = &[
            "x",
            "y",
            "z",
            "intensity",
            "time",
            "ring",
            "rgb",
            "red",
            "green",
            "blue",
            "_",
        ];
        let name = self.label_name;
        let valid = !name.is_empty()
            && !name.starts_with(|c: char| c.is_ascii_digit())
            && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
            && !TAKEN.iter().any(|t| t.eq_ignore_ascii_case(name));
        assert!(valid, "invalid label field name {name:?}");
    }
}

/// One point with its optional fields, for [`PointCloud::push`] and [`PointCloud::get`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CloudPoint {
    pub position: Point3<f64>,
    pub intensity: Option<f32>,
    /// Seconds, as in [`PointCloud::time`].
    pub time: Option<f64>,
    pub ring: Option<u16>,
    pub rgb: Option<[u8; 3]>,
    pub label: Option<u8>,
}

/// Errors of point-cloud I/O. Errors about a file name it (`file`, the path or the name given
/// to `parse_*`) and say where: the header line, or the byte offset / point index in the data.
#[derive(Debug, thiserror::Error)]
pub enum CloudError {
    #[error("{file}: {action} failed: {source}")]
    Io {
        file: String,
        action: &'static str,
        #[source]
        source: std::io::Error,
    },

    #[error("{file}: unknown point-cloud extension {found:?}, expected .pcd or .ply")]
    UnknownExtension { file: String, found: String },

    /// The first line is not what the format starts with.
    #[error("{file}: line {line}: expected {expected}, found {found:?}")]
    BadMagic {
        file: String,
        line: usize,
        expected: &'static str,
        found: String,
    },

    /// A header line that cannot be understood.
    #[error("{file}: header line {line}: expected {expected}, found {found:?}")]
    Header {
        file: String,
        line: usize,
        expected: String,
        found: String,
    },

    /// A header line that must be there is not; `line` is where the header ended.
    #[error("{file}: header (ending at line {line}) has no {keyword} line")]
    MissingHeaderLine {
        file: String,
        line: usize,
        keyword: &'static str,
    },

    /// A required field (x, y or z) is absent.
    #[error("{file}: no `{field}` field; x, y and z are required")]
    MissingField { file: String, field: &'static str },

    #[error(
        "{file}: header line {line}: POINTS is {points} but WIDTH × HEIGHT is {width} × {height}"
    )]
    PointCountMismatch {
        file: String,
        line: usize,
        points: u64,
        width: u64,
        height: u64,
    },

    /// The header promises more binary data than the file holds.
    #[error(
        "{file}: data at byte {offset}: {what} needs {expected_bytes} bytes, only {available_bytes} remain"
    )]
    Truncated {
        file: String,
        offset: u64,
        /// What the bytes are for, e.g. "12 points of 16 bytes".
        what: String,
        expected_bytes: u64,
        available_bytes: u64,
    },

    /// A header claiming more points, or a compressed block larger, than a cloud may have:
    /// refused before anything is allocated or decompressed.
    #[error("{file}: the header claims {claimed} {what}, more than the limit of {limit}")]
    HeaderTooLarge {
        file: String,
        what: &'static str,
        claimed: u64,
        limit: u64,
    },

    /// ASCII data ends before the header's point count.
    #[error("{file}: ascii data ends at line {line} after {found} {what}, header says {expected}")]
    TooFewRecords {
        file: String,
        line: usize,
        what: String,
        expected: u64,
        found: u64,
    },

    /// An ASCII record with the wrong number of values.
    #[error("{file}: line {line} (point {point}): expected {expected} values, found {found}")]
    ValueCount {
        file: String,
        line: usize,
        point: usize,
        expected: usize,
        found: usize,
    },

    /// An ASCII value that does not parse as its field's type.
    #[error(
        "{file}: line {line} (point {point}), value {column} (`{field}`): expected {expected}, found {token:?}"
    )]
    BadNumber {
        file: String,
        line: usize,
        point: usize,
        /// 1-based position of the value in the line.
        column: usize,
        field: String,
        expected: &'static str,
        token: String,
    },

    /// A binary_compressed PCD whose stored sizes disagree with the header.
    #[error(
        "{file}: binary_compressed block at byte {offset}: uncompressed size is {found} bytes, header needs {expected} ({points} points × {point_bytes} bytes)"
    )]
    UncompressedSize {
        file: String,
        offset: u64,
        expected: u64,
        found: u64,
        points: u64,
        point_bytes: u64,
    },

    /// A corrupt LZF stream; `offset` is the file offset of the bad control byte (of the
    /// block's start when the stream decodes to the wrong size).
    #[error("{file}: LZF data at byte {offset}: {source}")]
    Lzf {
        file: String,
        offset: u64,
        #[source]
        source: LzfError,
    },

    /// Binary PLY data that cannot be walked (a list with a negative or float count).
    #[error("{file}: byte {offset}, element `{element}` record {record}: {reason}")]
    BadRecord {
        file: String,
        offset: u64,
        element: String,
        record: u64,
        reason: String,
    },

    /// A per-point field whose length is not the number of points.
    #[error("field `{field}` has {found} values, expected {expected} (one per point)")]
    FieldLength {
        field: &'static str,
        expected: usize,
        found: usize,
    },

    /// Two clouds with different optional fields (see [`PointCloud::append`]).
    #[error("field `{field}` is present in {present_in} but not in the other cloud")]
    FieldMismatch {
        field: &'static str,
        present_in: &'static str,
    },

    /// The cloud is too large for the format (binary_compressed stores u32 sizes).
    #[error("{what} is {bytes} bytes, the format allows at most {max}")]
    TooLarge {
        what: &'static str,
        bytes: u64,
        max: u64,
    },
}

/// What is wrong in an LZF stream. Offsets are within the compressed stream.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LzfError {
    #[error("stream byte {at}: needs {needed} more bytes, the stream has {available}")]
    InputTruncated {
        at: usize,
        needed: usize,
        available: usize,
    },
    #[error(
        "stream byte {at}: back reference {distance} bytes back, only {produced} bytes decoded so far"
    )]
    BackrefBeforeStart {
        at: usize,
        distance: usize,
        produced: usize,
    },
    #[error("stream byte {at}: output would grow to {would_be} bytes, expected {expected}")]
    OutputOverflow {
        at: usize,
        would_be: usize,
        expected: usize,
    },
    #[error("stream decodes to {found} bytes, expected {expected}")]
    SizeMismatch { expected: usize, found: usize },
}

impl PointCloud {
    /// An empty cloud with no optional fields.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty cloud with room for `n` points (optional fields are added when first set).
    pub fn with_capacity(n: usize) -> Self {
        Self {
            points: Vec::with_capacity(n),
            ..Self::default()
        }
    }

    /// A cloud of bare points.
    pub fn from_points(points: Vec<Point3<f64>>) -> Self {
        Self {
            points,
            ..Self::default()
        }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Appends one point. On an empty cloud the point's `Some` fields decide which optional
    /// fields the cloud has; after that every point must have the same ones
    /// ([`CloudError::FieldMismatch`] otherwise, and the cloud is left unchanged).
    pub fn push(&mut self, p: &CloudPoint) -> Result<(), CloudError> {
        if self.is_empty() {
            self.intensity = p.intensity.map(|_| Vec::new());
            self.time = p.time.map(|_| Vec::new());
            self.ring = p.ring.map(|_| Vec::new());
            self.rgb = p.rgb.map(|_| Vec::new());
            self.label = p.label.map(|_| Vec::new());
        }
        // Check every field before touching any, so a refused point leaves no partial row.
        let pairs = [
            ("intensity", self.intensity.is_some(), p.intensity.is_some()),
            ("time", self.time.is_some(), p.time.is_some()),
            ("ring", self.ring.is_some(), p.ring.is_some()),
            ("rgb", self.rgb.is_some(), p.rgb.is_some()),
            ("label", self.label.is_some(), p.label.is_some()),
        ];
        for (field, in_cloud, in_point) in pairs {
            if in_cloud != in_point {
                let present_in = if in_cloud { "the cloud" } else { "the point" };
                return Err(CloudError::FieldMismatch { field, present_in });
            }
        }
        self.points.push(p.position);
        push_opt(&mut self.intensity, p.intensity);
        push_opt(&mut self.time, p.time);
        push_opt(&mut self.ring, p.ring);
        push_opt(&mut self.rgb, p.rgb);
        push_opt(&mut self.label, p.label);
        Ok(())
    }

    /// Point `i` with its fields, or `None` past the end (or for a cloud that fails
    /// [`check`](Self::check) at `i`).
    pub fn get(&self, i: usize) -> Option<CloudPoint> {
        fn at<T: Copy>(v: &Option<Vec<T>>, i: usize) -> Option<Option<T>> {
            match v {
                None => Some(None),
                Some(v) => v.get(i).map(|&x| Some(x)),
            }
        }
        Some(CloudPoint {
            position: *self.points.get(i)?,
            intensity: at(&self.intensity, i)?,
            time: at(&self.time, i)?,
            ring: at(&self.ring, i)?,
            rgb: at(&self.rgb, i)?,
            label: at(&self.label, i)?,
        })
    }

    /// Checks that every optional field has one value per point.
    pub fn check(&self) -> Result<(), CloudError> {
        let expected = self.points.len();
        let lens = [
            ("intensity", self.intensity.as_ref().map(Vec::len)),
            ("time", self.time.as_ref().map(Vec::len)),
            ("ring", self.ring.as_ref().map(Vec::len)),
            ("rgb", self.rgb.as_ref().map(Vec::len)),
            ("label", self.label.as_ref().map(Vec::len)),
        ];
        for (field, len) in lens {
            if let Some(found) = len
                && found != expected
            {
                return Err(CloudError::FieldLength {
                    field,
                    expected,
                    found,
                });
            }
        }
        Ok(())
    }

    /// Appends `other`'s points.
    ///
    /// Both clouds must have the same optional fields, else [`CloudError::FieldMismatch`]
    /// and `self` is unchanged: silently dropping a field (or inventing values for it) would
    /// hide a mix-up of sources. The one exception is an empty `self` (no points), which takes
    /// `other`'s fields, so that accumulating into `PointCloud::new()` works. Appending an
    /// empty `other` is a no-op whatever its fields.
    pub fn append(&mut self, other: &PointCloud) -> Result<(), CloudError> {
        self.check()?;
        other.check()?;
        if other.is_empty() {
            return Ok(());
        }
        if self.is_empty() {
            *self = other.clone();
            return Ok(());
        }
        let pairs = [
            (
                "intensity",
                self.intensity.is_some(),
                other.intensity.is_some(),
            ),
            ("time", self.time.is_some(), other.time.is_some()),
            ("ring", self.ring.is_some(), other.ring.is_some()),
            ("rgb", self.rgb.is_some(), other.rgb.is_some()),
            ("label", self.label.is_some(), other.label.is_some()),
        ];
        for (field, mine, theirs) in pairs {
            if mine != theirs {
                let present_in = if mine { "self" } else { "other" };
                return Err(CloudError::FieldMismatch { field, present_in });
            }
        }
        self.points.extend_from_slice(&other.points);
        extend_opt(&mut self.intensity, &other.intensity);
        extend_opt(&mut self.time, &other.time);
        extend_opt(&mut self.ring, &other.ring);
        extend_opt(&mut self.rgb, &other.rgb);
        extend_opt(&mut self.label, &other.label);
        Ok(())
    }

    /// The points whose time lies in `[start_s, start_s + duration_s)`, with their fields.
    ///
    /// Without a time field the whole cloud is returned (there is nothing to select on). Points
    /// whose time is NaN are never inside a window.
    pub fn time_window(&self, start_s: f64, duration_s: f64) -> PointCloud {
        let Some(time) = &self.time else {
            return self.clone();
        };
        let end_s = start_s + duration_s;
        self.filter(|i| time.get(i).is_some_and(|&t| t >= start_s && t < end_s))
    }

    /// The points `i` for which `keep(i)` is true, with their fields, in order. For example
    /// `cloud.filter(|i| cloud.points[i].x.is_finite())` drops PCL's NaN "no return" points.
    pub fn filter(&self, mut keep: impl FnMut(usize) -> bool) -> PointCloud {
        let idx: Vec<usize> = (0..self.points.len()).filter(|&i| keep(i)).collect();
        fn pick<T: Copy>(v: &Option<Vec<T>>, idx: &[usize]) -> Option<Vec<T>> {
            // `get` rather than indexing: a cloud that fails `check` must not panic here.
            v.as_ref()
                .map(|v| idx.iter().filter_map(|&i| v.get(i).copied()).collect())
        }
        PointCloud {
            points: idx.iter().map(|&i| self.points[i]).collect(),
            intensity: pick(&self.intensity, &idx),
            time: pick(&self.time, &idx),
            ring: pick(&self.ring, &idx),
            rgb: pick(&self.rgb, &idx),
            label: pick(&self.label, &idx),
        }
    }
}

fn push_opt<T>(v: &mut Option<Vec<T>>, x: Option<T>) {
    if let (Some(v), Some(x)) = (v, x) {
        v.push(x);
    }
}

fn extend_opt<T: Copy>(v: &mut Option<Vec<T>>, other: &Option<Vec<T>>) {
    if let (Some(v), Some(o)) = (v, other) {
        v.extend_from_slice(o);
    }
}

/// One field of packed point records, as a ROS `sensor_msgs/PointField` describes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PackedField<'a> {
    pub name: &'a str,
    /// Byte offset within a record.
    pub offset: u32,
    /// PointField's datatype: 1 INT8, 2 UINT8, 3 INT16, 4 UINT16, 5 INT32, 6 UINT32,
    /// 7 FLOAT32, 8 FLOAT64.
    pub datatype: u8,
    pub count: u32,
}

/// Decodes `points` packed records of `point_step` bytes (a `PointCloud2`'s data, rows one
/// after another) with the fields the names in the module docs map, as the PCD reader does:
/// the same field names, the same time rules (livox_ros_driver2's f64 nanoseconds included).
/// `name` names the source in errors (a topic and stamp). Fields of an unknown datatype, or
/// that end past the record, are skipped; x, y and z must be there.
pub fn from_packed(
    name: &str,
    fields: &[PackedField<'_>],
    data: &[u8],
    point_step: usize,
    points: usize,
    big_endian: bool,
) -> Result<PointCloud, CloudError> {
    let scalar = |f: &PackedField<'_>| -> Option<Scalar> {
        let s = match f.datatype {
            1 => Scalar::I8,
            2 => Scalar::U8,
            3 => Scalar::I16,
            4 => Scalar::U16,
            5 => Scalar::I32,
            6 => Scalar::U32,
            7 => Scalar::F32,
            8 => Scalar::F64,
            _ => return None,
        };
        (f.count >= 1 && f.offset as usize + s.size() <= point_step).then_some(s)
    };
    let targets = map_fields(name, fields.iter().map(|f| (f.name, scalar(f).is_some())))?;
    if points as u64 > pcd::MAX_CLOUD_POINTS {
        return Err(CloudError::HeaderTooLarge {
            file: name.to_string(),
            what: "points",
            claimed: points as u64,
            limit: pcd::MAX_CLOUD_POINTS,
        });
    }
    let needed = points.checked_mul(point_step);
    if needed.is_none_or(|n| n > data.len()) {
        return Err(CloudError::Truncated {
            file: name.to_string(),
            offset: 0,
            what: format!("{points} points of {point_step} bytes"),
            expected_bytes: needed.map_or(u64::MAX, |n| n as u64),
            available_bytes: data.len() as u64,
        });
    }
    let cols: Vec<Column> = targets
        .iter()
        .filter_map(|&(target, i)| {
            let f = &fields[i];
            Some(Column {
                target,
                scalar: scalar(f)?,
                base: f.offset as usize,
                stride: point_step,
            })
        })
        .collect();
    decode_columns(data, points, &cols, big_endian).ok_or(CloudError::Truncated {
        file: name.to_string(),
        offset: 0,
        what: format!("{points} points of {point_step} bytes"),
        expected_bytes: (points * point_step) as u64,
        available_bytes: data.len() as u64,
    })
}

/// Reads a `.pcd` or `.ply` file (extension matched case-insensitively); see
/// [`pcd::parse_pcd`] and [`ply::parse_ply`] for what is accepted.
pub fn read_cloud(path: &Path) -> Result<PointCloud, CloudError> {
    match Format::of(path)? {
        Format::Pcd => pcd::read_pcd(path),
        Format::Ply => ply::read_ply(path),
    }
}

/// Writes a `.pcd` (binary) or `.ply` (binary little-endian) file, by extension.
pub fn write_cloud(path: &Path, cloud: &PointCloud) -> Result<(), CloudError> {
    match Format::of(path)? {
        Format::Pcd => pcd::write_pcd(path, cloud, PcdEncoding::Binary),
        Format::Ply => ply::write_ply(path, cloud, PlyEncoding::BinaryLittleEndian),
    }
}

enum Format {
    Pcd,
    Ply,
}

impl Format {
    fn of(path: &Path) -> Result<Format, CloudError> {
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase());
        match ext.as_deref() {
            Some("pcd") => Ok(Format::Pcd),
            Some("ply") => Ok(Format::Ply),
            other => Err(CloudError::UnknownExtension {
                file: path.display().to_string(),
                found: other.map(|e| format!(".{e}")).unwrap_or_default(),
            }),
        }
    }
}

/// The largest cloud file read (a regular file; a device or FIFO is read up to
/// [`crate::input::MAX_STREAM_BYTES`]).
pub const MAX_CLOUD_FILE_BYTES: u64 = 4 << 30;

fn read_file(path: &Path) -> Result<Vec<u8>, CloudError> {
    crate::input::read_bounded(path, MAX_CLOUD_FILE_BYTES).map_err(|source| CloudError::Io {
        file: path.display().to_string(),
        action: "reading",
        source,
    })
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), CloudError> {
    crate::output_file::write_atomic(path, bytes).map_err(|source| CloudError::Io {
        file: path.display().to_string(),
        action: "writing",
        source,
    })
}

// ---------------------------------------------------------------------------------------------
// Shared by the PCD and PLY decoders: scalar types, field-name mapping, column decoding.

/// A scalar type on disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

/// A value read from disk, before conversion to a [`PointCloud`] field.
#[derive(Debug, Clone, Copy)]
enum Value {
    I(i64),
    U(u64),
    F(f64),
}

impl Scalar {
    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::I64 | Scalar::U64 | Scalar::F64 => 8,
        }
    }

    fn is_float(self) -> bool {
        matches!(self, Scalar::F32 | Scalar::F64)
    }

    /// Name for error messages.
    fn describe(self) -> &'static str {
        match self {
            Scalar::I8 => "an int8",
            Scalar::U8 => "a uint8",
            Scalar::I16 => "an int16",
            Scalar::U16 => "a uint16",
            Scalar::I32 => "an int32",
            Scalar::U32 => "a uint32",
            Scalar::I64 => "an int64",
            Scalar::U64 => "a uint64",
            Scalar::F32 => "a float32",
            Scalar::F64 => "a float64",
        }
    }

    /// Reads one value from the start of `b`, which holds at least `self.size()` bytes.
    #[inline]
    fn read(self, b: &[u8], big_endian: bool) -> Value {
        macro_rules! get {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                if big_endian {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }
            }};
        }
        match self {
            Scalar::I8 => Value::I(b[0] as i8 as i64),
            Scalar::U8 => Value::U(b[0] as u64),
            Scalar::I16 => Value::I(get!(i16, 2) as i64),
            Scalar::U16 => Value::U(get!(u16, 2) as u64),
            Scalar::I32 => Value::I(get!(i32, 4) as i64),
            Scalar::U32 => Value::U(get!(u32, 4) as u64),
            Scalar::I64 => Value::I(get!(i64, 8)),
            Scalar::U64 => Value::U(get!(u64, 8)),
            Scalar::F32 => Value::F(get!(f32, 4) as f64),
            Scalar::F64 => Value::F(get!(f64, 8)),
        }
    }

    /// The raw 32 bits of a 4-byte value (for PCL's packed `rgb` float, whose bits must not go
    /// through an f32 → f64 conversion: that may quieten a signalling NaN and flip a colour
    /// bit). Other sizes give their integer value.
    #[inline]
    fn read_bits32(self, b: &[u8], big_endian: bool) -> u32 {
        if self.size() == 4 {
            let a = [b[0], b[1], b[2], b[3]];
            if big_endian {
                u32::from_be_bytes(a)
            } else {
                u32::from_le_bytes(a)
            }
        } else {
            self.read(b, big_endian).as_u32_bits()
        }
    }

    /// Parses an ASCII token as this type, range-checked.
    fn parse(self, token: &str) -> Option<Value> {
        match self {
            // An F4 value parses as f32 so that ASCII and binary files of the same cloud read
            // back identically ("0.1" is the f32 nearest 0.1, as it would be on disk).
            Scalar::F32 => token.parse::<f32>().ok().map(|v| Value::F(v as f64)),
            Scalar::F64 => token.parse::<f64>().ok().map(Value::F),
            Scalar::I8 | Scalar::I16 | Scalar::I32 | Scalar::I64 => {
                let v: i64 = token.parse().ok()?;
                let bits = 8 * self.size() as u32;
                let (lo, hi) = if bits == 64 {
                    (i64::MIN, i64::MAX)
                } else {
                    (-(1i64 << (bits - 1)), (1i64 << (bits - 1)) - 1)
                };
                (lo..=hi).contains(&v).then_some(Value::I(v))
            }
            Scalar::U8 | Scalar::U16 | Scalar::U32 | Scalar::U64 => {
                let v: u64 = token.parse().ok()?;
                let bits = 8 * self.size() as u32;
                (bits == 64 || v < (1u64 << bits)).then_some(Value::U(v))
            }
        }
    }

    /// The raw bits for an ASCII `rgb`/`rgba` token: modern PCL writes the packed float's bits
    /// as an unsigned integer (because many colours are NaN as floats), older PCL the float.
    fn parse_bits32(self, token: &str) -> Option<u32> {
        if let Ok(bits) = token.parse::<u32>() {
            return Some(bits);
        }
        match self.parse(token)? {
            Value::F(f) if self == Scalar::F32 => Some((f as f32).to_bits()),
            v => Some(v.as_u32_bits()),
        }
    }
}

impl Value {
    #[inline]
    fn as_f64(self) -> f64 {
        match self {
            Value::I(v) => v as f64,
            Value::U(v) => v as f64,
            Value::F(v) => v,
        }
    }

    /// Seconds: floats are seconds already, integers are nanoseconds. The integer is split
    /// into whole seconds and a remainder so that absolute u64 nanosecond stamps keep all the
    /// precision an f64 of seconds can hold.
    #[inline]
    fn as_seconds(self) -> f64 {
        let ns: i128 = match self {
            Value::F(v) => return v,
            Value::I(v) => v as i128,
            Value::U(v) => v as i128,
        };
        let (s, rem) = (ns.div_euclid(1_000_000_000), ns.rem_euclid(1_000_000_000));
        // Division (correctly rounded) rather than `* 1e-9`, so 50_000_000 ns is exactly 0.05.
        s as f64 + rem as f64 / 1e9
    }

    /// Nanoseconds, whatever the type (a float too), as seconds.
    #[inline]
    fn nanos_as_seconds(self) -> f64 {
        match self {
            Value::F(v) => {
                // Whole seconds first, so an absolute stamp keeps its sub-second part.
                let s = (v / 1e9).floor();
                s + (v - s * 1e9) / 1e9
            }
            other => other.as_seconds(),
        }
    }

    /// Saturating conversion (out-of-range values clamp, NaN gives 0): a ring or label that
    /// does not fit is a file problem the caller can see as 0 or the maximum, not a panic.
    #[inline]
    fn as_u16_sat(self) -> u16 {
        match self {
            Value::I(v) => v.clamp(0, u16::MAX as i64) as u16,
            Value::U(v) => v.min(u16::MAX as u64) as u16,
            Value::F(v) => v as u16,
        }
    }

    #[inline]
    fn as_u8_sat(self) -> u8 {
        match self {
            Value::I(v) => v.clamp(0, u8::MAX as i64) as u8,
            Value::U(v) => v.min(u8::MAX as u64) as u8,
            Value::F(v) => v as u8,
        }
    }

    /// A colour channel: integers are 0–255 (clamped); floats are 0–1, as PLY writers that
    /// store float colours use.
    #[inline]
    fn as_colour(self) -> u8 {
        match self {
            Value::F(v) => (v * 255.0).round() as u8,
            v => v.as_u8_sat(),
        }
    }

    #[inline]
    fn as_u32_bits(self) -> u32 {
        match self {
            Value::I(v) => v as u32,
            Value::U(v) => v as u32,
            Value::F(v) => (v as f32).to_bits(),
        }
    }
}

/// Unpacks PCL's 0x00RRGGBB (alpha in the top byte is ignored).
#[inline]
fn unpack_rgb(bits: u32) -> [u8; 3] {
    [(bits >> 16) as u8, (bits >> 8) as u8, bits as u8]
}

#[inline]
fn pack_rgb([r, g, b]: [u8; 3]) -> u32 {
    ((r as u32) << 16) | ((g as u32) << 8) | b as u32
}

/// Which [`PointCloud`] field a file field fills.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Target {
    X,
    Y,
    Z,
    Intensity,
    Time,
    /// A float time in nanoseconds (livox_ros_driver2's f64 `timestamp`).
    TimeNanos,
    Ring,
    /// Packed 0x00RRGGBB (`rgb` float bits or `rgba` u32).
    Rgb,
    Red,
    Green,
    Blue,
    Label,
}

/// Accepted names per target, in priority order (the first present wins).
const NAMES: &[(Target, &[&str])] = &[
    (Target::X, &["x"]),
    (Target::Y, &["y"]),
    (Target::Z, &["z"]),
    (
        Target::Intensity,
        &["intensity", "reflectivity", "i", "scalar_intensity"],
    ),
    (Target::Time, &["time", "t", "offset_time", "timestamp"]),
    (Target::Ring, &["ring", "line"]),
    (Target::Rgb, &["rgb", "rgba"]),
    (Target::Red, &["red"]),
    (Target::Green, &["green"]),
    (Target::Blue, &["blue"]),
    (Target::Label, &["label"]),
];

/// Picks, for each target, the file field that fills it. `eligible(i)` says whether field `i`
/// can be used (PLY list properties cannot). Returns `(target, field index)` pairs; x, y and z
/// are required. Red, green and blue are used only if all three exist and there is no packed
/// colour.
fn map_fields<'a>(
    file: &str,
    names: impl Iterator<Item = (&'a str, bool)> + Clone,
) -> Result<Vec<(Target, usize)>, CloudError> {
    let mut out = Vec::new();
    for &(target, accepted) in NAMES {
        let found = accepted.iter().find_map(|want| {
            names
                .clone()
                .position(|(name, eligible)| eligible && name.eq_ignore_ascii_case(want))
        });
        if let Some(i) = found {
            out.push((target, i));
        }
    }
    for (target, field) in [(Target::X, "x"), (Target::Y, "y"), (Target::Z, "z")] {
        if !out.iter().any(|&(t, _)| t == target) {
            return Err(CloudError::MissingField {
                file: file.to_string(),
                field,
            });
        }
    }
    // livox_ros_driver2 (fields `tag` and `line` beside it) writes its f64 `timestamp` in
    // nanoseconds, against the float-is-seconds rule.
    let livox = ["tag", "line"].iter().all(|want| {
        names
            .clone()
            .any(|(name, _)| name.eq_ignore_ascii_case(want))
    });
    for (target, i) in out.iter_mut() {
        if *target == Target::Time
            && livox
            && names
                .clone()
                .nth(*i)
                .is_some_and(|(name, _)| name.eq_ignore_ascii_case("timestamp"))
        {
            *target = Target::TimeNanos;
        }
    }
    let has = |t: Target| out.iter().any(|&(o, _)| o == t);
    if has(Target::Rgb) || !(has(Target::Red) && has(Target::Green) && has(Target::Blue)) {
        out.retain(|&(t, _)| !matches!(t, Target::Red | Target::Green | Target::Blue));
    }
    Ok(out)
}

/// An empty cloud with the optional fields that `targets` fill, each with room for `n`.
fn cloud_for(targets: impl Iterator<Item = Target>, n: usize) -> PointCloud {
    let mut c = PointCloud::with_capacity(n);
    for t in targets {
        match t {
            Target::Intensity => c.intensity = Some(Vec::with_capacity(n)),
            Target::Time | Target::TimeNanos => c.time = Some(Vec::with_capacity(n)),
            Target::Ring => c.ring = Some(Vec::with_capacity(n)),
            Target::Rgb | Target::Red => c.rgb = Some(Vec::with_capacity(n)),
            Target::Label => c.label = Some(Vec::with_capacity(n)),
            Target::X | Target::Y | Target::Z | Target::Green | Target::Blue => {}
        }
    }
    c
}

/// A field in a binary block: value `i` starts at byte `base + i * stride`.
#[derive(Debug, Clone, Copy)]
struct Column {
    target: Target,
    scalar: Scalar,
    base: usize,
    stride: usize,
}

/// Decodes `n` points from fixed-stride binary data.
///
/// Returns `None` if a column would read past `data` (callers check the size first and report
/// it with context; this is the backstop that keeps a bug from becoming a panic).
///
/// One pass per field rather than per point: each inner loop has one conversion and one
/// destination, which keeps it branch-predictable. 1M points of x/y/z/intensity/time/ring
/// (26 MB binary PCD) decode in about 16 ms on one core of the 2-core dev machine.
fn decode_columns(data: &[u8], n: usize, cols: &[Column], big_endian: bool) -> Option<PointCloud> {
    for c in cols {
        if n > 0 {
            let end = c
                .base
                .checked_add((n - 1).checked_mul(c.stride)?)?
                .checked_add(c.scalar.size())?;
            if end > data.len() {
                return None;
            }
        }
    }
    let col = |t: Target| cols.iter().find(|c| c.target == t).copied();
    let (cx, cy, cz) = (col(Target::X)?, col(Target::Y)?, col(Target::Z)?);
    let mut cloud = cloud_for(cols.iter().map(|c| c.target), n);
    let at = |c: &Column, i: usize| &data[c.base + i * c.stride..];
    cloud.points.extend((0..n).map(|i| {
        Point3::new(
            cx.scalar.read(at(&cx, i), big_endian).as_f64(),
            cy.scalar.read(at(&cy, i), big_endian).as_f64(),
            cz.scalar.read(at(&cz, i), big_endian).as_f64(),
        )
    }));
    let values = |c: Column| (0..n).map(move |i| c.scalar.read(at(&c, i), big_endian));
    for c in cols {
        match c.target {
            Target::X | Target::Y | Target::Z => {}
            Target::Intensity => {
                if let Some(v) = &mut cloud.intensity {
                    v.extend(values(*c).map(|x| x.as_f64() as f32));
                }
            }
            Target::Time => {
                if let Some(v) = &mut cloud.time {
                    v.extend(values(*c).map(Value::as_seconds));
                }
            }
            Target::TimeNanos => {
                if let Some(v) = &mut cloud.time {
                    v.extend(values(*c).map(Value::nanos_as_seconds));
                }
            }
            Target::Ring => {
                if let Some(v) = &mut cloud.ring {
                    v.extend(values(*c).map(Value::as_u16_sat));
                }
            }
            Target::Label => {
                if let Some(v) = &mut cloud.label {
                    v.extend(values(*c).map(Value::as_u8_sat));
                }
            }
            Target::Rgb => {
                if let Some(v) = &mut cloud.rgb {
                    v.extend(
                        (0..n).map(|i| unpack_rgb(c.scalar.read_bits32(at(c, i), big_endian))),
                    );
                }
            }
            Target::Red => {
                let (g, b) = (col(Target::Green)?, col(Target::Blue)?);
                if let Some(v) = &mut cloud.rgb {
                    v.extend((0..n).map(|i| {
                        [
                            c.scalar.read(at(c, i), big_endian).as_colour(),
                            g.scalar.read(at(&g, i), big_endian).as_colour(),
                            b.scalar.read(at(&b, i), big_endian).as_colour(),
                        ]
                    }));
                }
            }
            Target::Green | Target::Blue => {}
        }
    }
    Some(cloud)
}

/// How an ASCII record lays out one field.
#[derive(Debug, Clone)]
enum AsciiField {
    /// `count` values of one type (PCD COUNT, or a PLY scalar with count 1).
    Fixed {
        name: String,
        scalar: Scalar,
        count: usize,
    },
    /// A PLY list: a count, then that many items.
    List { name: String, len_scalar: Scalar },
}

/// Lines of ASCII data, numbered as in the file, skipping blank lines.
struct Lines<'a> {
    data: &'a [u8],
    pos: usize,
    /// Number of the last line returned (1-based, counting header lines).
    line: usize,
}

impl<'a> Lines<'a> {
    fn new(data: &'a [u8], pos: usize, lines_before: usize) -> Self {
        Self {
            data,
            pos,
            line: lines_before,
        }
    }

    /// The next line that is not blank, without its end-of-line.
    fn next_nonblank(&mut self) -> Option<&'a [u8]> {
        while self.pos < self.data.len() {
            let rest = &self.data[self.pos..];
            let len = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
            self.pos += (len + 1).min(rest.len());
            self.line += 1;
            let line = &rest[..len];
            if line.iter().any(|b| !b.is_ascii_whitespace()) {
                return Some(line);
            }
        }
        None
    }
}

/// Splits a line into whitespace-separated tokens, reusing `out` (no allocation per point).
fn tokens<'a>(line: &'a [u8], out: &mut Vec<&'a [u8]>) {
    out.clear();
    out.extend(
        line.split(|b| b.is_ascii_whitespace())
            .filter(|t| !t.is_empty()),
    );
}

/// Decodes `n` ASCII records, one per non-blank line, from `lines`.
///
/// `fields` is the record layout and `targets` the `(target, field index)` map from
/// [`map_fields`]; a mapped field with COUNT > 1 contributes its first value. `what` names the
/// records for errors ("points" / "vertices").
fn decode_ascii(
    file: &str,
    lines: &mut Lines<'_>,
    n: u64,
    fields: &[AsciiField],
    targets: &[(Target, usize)],
    what: &'static str,
) -> Result<PointCloud, CloudError> {
    // Per field: which target it fills, if any.
    let mut target_of: Vec<Option<Target>> = vec![None; fields.len()];
    for &(t, i) in targets {
        target_of[i] = Some(t);
    }
    // Bound the allocation by the data present: a record needs at least "0 0 0\n".
    let remaining = lines.data.len().saturating_sub(lines.pos);
    let cap = usize::try_from(n).unwrap_or(usize::MAX).min(remaining / 6);
    let mut cloud = cloud_for(targets.iter().map(|&(t, _)| t), cap);
    let separate_colours = targets.iter().any(|&(t, _)| t == Target::Red);
    let mut toks: Vec<&[u8]> = Vec::new();
    for point in 0..n {
        let point_idx = point as usize;
        let Some(line) = lines.next_nonblank() else {
            return Err(CloudError::TooFewRecords {
                file: file.to_string(),
                line: lines.line,
                what: what.to_string(),
                expected: n,
                found: point,
            });
        };
        tokens(line, &mut toks);
        let mut xyz = [0.0f64; 3];
        let mut colour = [0u8; 3];
        let mut k = 0; // next token
        for (f, field) in fields.iter().enumerate() {
            let (name, scalar, count) = match field {
                AsciiField::Fixed {
                    name,
                    scalar,
                    count,
                } => (name, *scalar, *count),
                AsciiField::List { name, len_scalar } => {
                    let tok = toks.get(k).ok_or_else(|| CloudError::ValueCount {
                        file: file.to_string(),
                        line: lines.line,
                        point: point_idx,
                        expected: k + 1,
                        found: toks.len(),
                    })?;
                    let len = parse_token(file, lines.line, point_idx, k, name, *len_scalar, tok)?;
                    let len = match len {
                        Value::U(v) => v as usize,
                        Value::I(v) if v >= 0 => v as usize,
                        _ => {
                            return Err(bad_number(
                                file,
                                lines.line,
                                point_idx,
                                k,
                                name,
                                "a non-negative integer list length",
                                tok,
                            ));
                        }
                    };
                    // List items are skipped, never mapped: only their number matters.
                    k = k.saturating_add(1).saturating_add(len);
                    if k > toks.len() {
                        return Err(CloudError::ValueCount {
                            file: file.to_string(),
                            line: lines.line,
                            point: point_idx,
                            expected: k,
                            found: toks.len(),
                        });
                    }
                    continue;
                }
            };
            if k + count > toks.len() {
                return Err(CloudError::ValueCount {
                    file: file.to_string(),
                    line: lines.line,
                    point: point_idx,
                    expected: k + count,
                    found: toks.len(),
                });
            }
            if let Some(t) = target_of[f] {
                let tok = toks[k];
                if t == Target::Rgb {
                    let bits = std::str::from_utf8(tok)
                        .ok()
                        .and_then(|s| scalar.parse_bits32(s))
                        .ok_or_else(|| {
                            bad_number(
                                file,
                                lines.line,
                                point_idx,
                                k,
                                name,
                                "a packed rgb value",
                                tok,
                            )
                        })?;
                    if let Some(v) = &mut cloud.rgb {
                        v.push(unpack_rgb(bits));
                    }
                } else {
                    let v = parse_token(file, lines.line, point_idx, k, name, scalar, tok)?;
                    match t {
                        Target::X => xyz[0] = v.as_f64(),
                        Target::Y => xyz[1] = v.as_f64(),
                        Target::Z => xyz[2] = v.as_f64(),
                        Target::Intensity => {
                            push_opt(&mut cloud.intensity, Some(v.as_f64() as f32))
                        }
                        Target::Time => push_opt(&mut cloud.time, Some(v.as_seconds())),
                        Target::TimeNanos => push_opt(&mut cloud.time, Some(v.nanos_as_seconds())),
                        Target::Ring => push_opt(&mut cloud.ring, Some(v.as_u16_sat())),
                        Target::Label => push_opt(&mut cloud.label, Some(v.as_u8_sat())),
                        Target::Red => colour[0] = v.as_colour(),
                        Target::Green => colour[1] = v.as_colour(),
                        Target::Blue => colour[2] = v.as_colour(),
                        Target::Rgb => {}
                    }
                }
            } else {
                // Unmapped values are still checked: a garbled token anywhere in a record
                // means the columns may be misaligned.
                for (j, tok) in toks[k..k + count].iter().enumerate() {
                    parse_token(file, lines.line, point_idx, k + j, name, scalar, tok)?;
                }
            }
            k += count;
        }
        if k != toks.len() {
            return Err(CloudError::ValueCount {
                file: file.to_string(),
                line: lines.line,
                point: point_idx,
                expected: k,
                found: toks.len(),
            });
        }
        cloud.points.push(Point3::new(xyz[0], xyz[1], xyz[2]));
        if separate_colours {
            push_opt(&mut cloud.rgb, Some(colour));
        }
    }
    Ok(cloud)
}

fn parse_token(
    file: &str,
    line: usize,
    point: usize,
    k: usize,
    name: &str,
    scalar: Scalar,
    tok: &[u8],
) -> Result<Value, CloudError> {
    std::str::from_utf8(tok)
        .ok()
        .and_then(|s| scalar.parse(s))
        .ok_or_else(|| bad_number(file, line, point, k, name, scalar.describe(), tok))
}

fn bad_number(
    file: &str,
    line: usize,
    point: usize,
    k: usize,
    name: &str,
    expected: &'static str,
    tok: &[u8],
) -> CloudError {
    CloudError::BadNumber {
        file: file.to_string(),
        line,
        point,
        column: k + 1,
        field: name.to_string(),
        expected,
        token: String::from_utf8_lossy(tok).into_owned(),
    }
}

/// Formats a float for ASCII output: shortest text that reads back to the same value, and
/// `nan` in lower case because PCL's ASCII reader recognises only that spelling.
fn write_float(out: &mut Vec<u8>, v: f64) {
    use std::io::Write;
    if v.is_nan() {
        out.extend_from_slice(b"nan");
    } else {
        // Writing into a Vec cannot fail.
        let _ = write!(out, "{v}");
    }
}

fn write_float32(out: &mut Vec<u8>, v: f32) {
    use std::io::Write;
    if v.is_nan() {
        out.extend_from_slice(b"nan");
    } else {
        let _ = write!(out, "{v}");
    }
}

#[cfg(test)]
mod tests {
    /// livox_ros_driver2's PointXYZRTLT record as a PointCloud2 packs it (26 bytes: x y z
    /// intensity f32, tag u8, line u8, timestamp f64 ns), and a velodyne one with a padding
    /// gap, read back; a short buffer and a missing z are refused naming the source.
    #[test]
    fn packed_records_decode_like_the_drivers_write_them() {
        let f = |name, offset, datatype| PackedField {
            name,
            offset,
            datatype,
            count: 1,
        };
        let livox = [
            f("x", 0, 7),
            f("y", 4, 7),
            f("z", 8, 7),
            f("intensity", 12, 7),
            f("tag", 16, 2),
            f("line", 17, 2),
            f("timestamp", 18, 8),
        ];
        let mut data = Vec::new();
        for k in 0..3u8 {
            for v in [1.0f32 + k as f32, 2.0, 3.0, 40.0 + k as f32] {
                data.extend_from_slice(&v.to_le_bytes());
            }
            data.extend_from_slice(&[0x10, k]);
            data.extend_from_slice(&(1.7e18 + k as f64 * 1e6).to_le_bytes());
        }
        let c = from_packed("/livox/lidar", &livox, &data, 26, 3, false).unwrap();
        assert_eq!(c.len(), 3);
        assert_eq!(c.points[2], Point3::new(3.0, 2.0, 3.0));
        assert_eq!(c.intensity.as_ref().unwrap()[1], 41.0);
        assert_eq!(c.ring.as_ref().unwrap(), &vec![0, 1, 2]);
        let t = c.time.as_ref().unwrap();
        assert!(
            (t[0] - 1.7e9).abs() < 1e-6 && ((t[2] - t[0]) - 2e-3).abs() < 1e-6,
            "{t:?}"
        );
        // Velodyne: x y z, 4 bytes of padding, intensity, ring u16, time f32 seconds.
        let velodyne = [
            f("x", 0, 7),
            f("y", 4, 7),
            f("z", 8, 7),
            f("intensity", 16, 7),
            f("ring", 20, 4),
            f("time", 24, 7),
        ];
        let mut v = vec![0u8; 32];
        v[0..4].copy_from_slice(&5.0f32.to_le_bytes());
        v[20..22].copy_from_slice(&7u16.to_le_bytes());
        v[24..28].copy_from_slice(&0.025f32.to_le_bytes());
        let c = from_packed("/velodyne_points", &velodyne, &v, 32, 1, false).unwrap();
        assert_eq!((c.points[0].x, c.ring.as_ref().unwrap()[0]), (5.0, 7));
        assert!((c.time.as_ref().unwrap()[0] - 0.025).abs() < 1e-7);
        // Two records claimed, one there.
        let err = from_packed("/velodyne_points", &velodyne, &v, 32, 2, false).unwrap_err();
        assert!(
            matches!(err, CloudError::Truncated { .. })
                && err.to_string().contains("/velodyne_points"),
            "{err}"
        );
        let err = from_packed("/x", &velodyne[..2], &v, 32, 1, false).unwrap_err();
        assert!(
            matches!(err, CloudError::MissingField { field: "z", .. }),
            "{err}"
        );
    }

    use super::*;

    fn sample() -> PointCloud {
        PointCloud {
            points: vec![
                Point3::new(1.0, 2.0, 3.0),
                Point3::new(4.0, 5.0, 6.0),
                Point3::new(7.0, 8.0, 9.0),
                Point3::new(10.0, 11.0, 12.0),
            ],
            intensity: Some(vec![0.5, 1.5, 2.5, 3.5]),
            time: Some(vec![0.0, 0.05, f64::NAN, 0.1]),
            ring: Some(vec![0, 1, 2, 3]),
            rgb: Some(vec![[1, 2, 3], [4, 5, 6], [7, 8, 9], [10, 11, 12]]),
            label: Some(vec![0, 1, 0, 1]),
        }
    }

    #[test]
    fn time_window_selects_half_open_interval_and_skips_nan() {
        let c = sample();
        let w = c.time_window(0.05, 0.05);
        // 0.05 is in, 0.1 = 0.05 + 0.05 is out, NaN never in.
        assert_eq!(w.points, vec![Point3::new(4.0, 5.0, 6.0)]);
        assert_eq!(w.intensity, Some(vec![1.5]));
        assert_eq!(w.time, Some(vec![0.05]));
        assert_eq!(w.ring, Some(vec![1]));
        assert_eq!(w.rgb, Some(vec![[4, 5, 6]]));
        assert_eq!(w.label, Some(vec![1]));

        let w = c.time_window(0.0, 1.0);
        assert_eq!(w.ring, Some(vec![0, 1, 3]));
        assert!(c.time_window(5.0, 1.0).is_empty());
        // An empty window (duration 0) holds nothing, even at an exact time.
        assert!(c.time_window(0.0, 0.0).is_empty());
    }

    #[test]
    fn time_window_without_time_is_whole_cloud() {
        let mut c = sample();
        c.time = None;
        assert_eq!(c.time_window(100.0, 0.0), c);
    }

    #[test]
    fn check_reports_field_and_lengths() {
        let mut c = sample();
        c.check().unwrap();
        c.ring = Some(vec![1, 2]);
        match c.check() {
            Err(CloudError::FieldLength {
                field: "ring",
                expected: 4,
                found: 2,
            }) => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn append_matches_fields_or_refuses() {
        let mut a = sample();
        let b = sample();
        a.append(&b).unwrap();
        assert_eq!(a.len(), 8);
        assert_eq!(a.ring, Some(vec![0, 1, 2, 3, 0, 1, 2, 3]));
        assert_eq!(a.points[5], Point3::new(4.0, 5.0, 6.0));

        let mut c = sample();
        c.label = None;
        let before = a.clone();
        match a.append(&c) {
            Err(CloudError::FieldMismatch {
                field: "label",
                present_in: "self",
            }) => {}
            other => panic!("{other:?}"),
        }
        // (Debug, not ==: the sample holds a NaN time.)
        assert_eq!(
            format!("{a:?}"),
            format!("{before:?}"),
            "refused append leaves self unchanged"
        );

        // An empty cloud takes the other's fields; an empty other is a no-op.
        let mut acc = PointCloud::new();
        acc.append(&c).unwrap();
        assert_eq!(format!("{acc:?}"), format!("{c:?}"));
        acc.append(&PointCloud::new()).unwrap();
        assert_eq!(acc.len(), 4);
    }

    #[test]
    fn push_and_get_keep_one_layout() {
        let mut c = PointCloud::new();
        let p = CloudPoint {
            position: Point3::new(1.0, 2.0, 3.0),
            intensity: Some(7.0),
            label: Some(1),
            ..CloudPoint::default()
        };
        c.push(&p).unwrap();
        c.push(&p).unwrap();
        assert_eq!(c.intensity, Some(vec![7.0, 7.0]));
        assert_eq!(c.label, Some(vec![1, 1]));
        assert_eq!(c.time, None);
        let bare = CloudPoint::default();
        match c.push(&bare) {
            Err(CloudError::FieldMismatch {
                field: "intensity",
                present_in: "the cloud",
            }) => {}
            other => panic!("{other:?}"),
        }
        assert_eq!(c.len(), 2);
        assert_eq!(c.get(1), Some(p));
        assert_eq!(c.get(2), None);
    }

    #[test]
    fn filter_drops_nan_points() {
        let mut c = sample();
        c.points[2].x = f64::NAN;
        let f = c.filter(|i| c.points[i].x.is_finite());
        assert_eq!(f.len(), 3);
        assert_eq!(f.label, Some(vec![0, 1, 1]));
    }

    #[test]
    fn extension_picks_format_case_insensitively() {
        let dir = std::env::temp_dir().join(format!("lidarcam-pc-ext-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut c = sample();
        c.time = Some(vec![0.0, 0.05, 0.07, 0.1]);
        for name in ["a.PCD", "b.Ply"] {
            let path = dir.join(name);
            write_cloud(&path, &c).unwrap();
            assert_eq!(read_cloud(&path).unwrap(), c, "{name}");
        }
        let bad = dir.join("c.xyz");
        let err = read_cloud(&bad).unwrap_err();
        assert!(
            matches!(&err, CloudError::UnknownExtension { found, .. } if found == ".xyz"),
            "{err:?}"
        );
        assert!(err.to_string().contains("c.xyz"), "{err}");
        let missing = read_cloud(&dir.join("missing.pcd")).unwrap_err();
        assert!(matches!(missing, CloudError::Io { .. }), "{missing:?}");
        assert!(missing.to_string().contains("missing.pcd"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn ascii_tokens_parse_with_range_checks() {
        assert!(matches!(Scalar::U8.parse("255"), Some(Value::U(255))));
        assert!(Scalar::U8.parse("256").is_none());
        assert!(Scalar::I8.parse("-129").is_none());
        assert!(matches!(
            Scalar::I16.parse("-32768"),
            Some(Value::I(-32768))
        ));
        assert!(Scalar::U32.parse("1.5").is_none());
        assert!(matches!(Scalar::F32.parse("nan"), Some(Value::F(v)) if v.is_nan()));
    }

    #[test]
    fn integer_nanoseconds_become_seconds_without_losing_the_remainder() {
        let s = Value::U(1_700_000_000_123_456_789).as_seconds();
        // f64 resolution at 1.7e9 s is 0.24 µs; the naive `ns as f64 / 1e9` is off by up to that too,
        // so check the sub-microsecond part survives within one ulp.
        assert!(((s - 1.7e9) - 0.123_456_789).abs() <= 2.4e-7, "{s}");
        assert_eq!(Value::U(50_000_000).as_seconds(), 0.05);
        assert_eq!(Value::U(1_500_000_000).as_seconds(), 1.5);
        assert!((Value::I(-1).as_seconds() + 1e-9).abs() < 1e-15);
        assert_eq!(Value::F(0.25).as_seconds(), 0.25);
    }

    #[test]
    fn label_written_under_another_name() {
        let mut cloud = PointCloud::from_points(vec![Point3::new(1.0, 2.0, 3.0)]);
        cloud.label = Some(vec![7]);
        let opts = WriteOptions {
            label_name: "source",
        };
        let ply = ply::encode_ply_with(&cloud, PlyEncoding::BinaryLittleEndian, &opts).unwrap();
        let text = String::from_utf8_lossy(&ply);
        assert!(text.contains("property uchar source\n"), "{text}");
        assert!(!text.contains("label"));
        assert_eq!(*ply.last().unwrap(), 7);
        let pcd = pcd::encode_pcd_with(&cloud, PcdEncoding::Ascii, &opts).unwrap();
        let text = String::from_utf8_lossy(&pcd);
        assert!(text.contains("FIELDS x y z source\n"), "{text}");
        // The readers know only `label`: another name is skipped like any unknown field.
        let back = ply::parse_ply(&ply, "t.ply").unwrap();
        assert_eq!(back.points, cloud.points);
        assert_eq!(back.label, None);
        // The default is the plain writers' output.
        assert_eq!(
            ply::encode_ply_with(&cloud, PlyEncoding::Ascii, &WriteOptions::default()).unwrap(),
            ply::encode_ply(&cloud, PlyEncoding::Ascii).unwrap()
        );
    }

    #[test]
    #[should_panic(expected = "invalid label field name")]
    fn label_name_must_not_clash() {
        let mut cloud = PointCloud::from_points(vec![Point3::new(1.0, 2.0, 3.0)]);
        cloud.label = Some(vec![7]);
        let opts = WriteOptions { label_name: "rgb" };
        let _ = pcd::encode_pcd_with(&cloud, PcdEncoding::Binary, &opts);
    }
}
