//! PCD files (Point Cloud Library's format, v0.7; v0.5/v0.6 headers where harmless).
//!
//! For: reading clouds that PCL, ROS `pcl_ros`/`pcl_conversions` and LiDAR drivers write, in
//! all three encodings (`ascii`, `binary`, `binary_compressed`), and writing clouds PCL reads.
//! Not for: keeping organisation (WIDTH × HEIGHT is flattened), applying VIEWPOINT, or fields
//! other than those of [`PointCloud`] (skipped). Conventions: see the [parent module](super).
//!
//! # Header
//!
//! Lines `VERSION`, `FIELDS` (or v0.5's `COLUMNS`), `SIZE`, `TYPE`, `COUNT`, `WIDTH`,
//! `HEIGHT`, `VIEWPOINT`, `POINTS`, `DATA`; `#` comments and blank lines are skipped. Each line
//! may appear once, in any order, and `DATA` ends the header. With `VERSION 0.7` the lines
//! `FIELDS`, `SIZE`, `TYPE`, `WIDTH` and `POINTS` are required; `COUNT` defaults to 1 and
//! `HEIGHT` to 1. With an older or no `VERSION` (PCL also assumes v0.6 then), `SIZE`/`TYPE`
//! default to 4/`F` and `POINTS` to WIDTH × HEIGHT, as PCL does. Types are `I`/`U` with size 1,
//! 2, 4 or 8 and `F` with 4 or 8.
//!
//! # Fields
//!
//! `_` fields are padding; fields with COUNT > 1 are skipped, or contribute their first value
//! if their name is one below; unknown fields are skipped. Names, in priority order:
//!
//! - `x`, `y`, `z` (required);
//! - intensity: `intensity`, `reflectivity` (Ouster/Livox u8/u16), `i`, `scalar_intensity`;
//! - time: `time` (Velodyne, f32 seconds since the frame start), `t` (Ouster, u32 ns since
//!   the frame start), `offset_time` (Livox, u32 ns), `timestamp` (f64 seconds, or u64 ns when
//!   integer; usually absolute). The rule for all of them: **float types are seconds, integer
//!   types are nanoseconds**, converted to seconds; except livox_ros_driver2's layout
//!   (fields `tag` and `line` present), whose f64 `timestamp` is nanoseconds and read as such.
//! - ring: `ring` (u8/u16), `line` (Livox u8);
//! - colour: `rgb` (F 4, PCL's packed float: its bits as u32 are 0x00RRGGBB) or `rgba` (U 4,
//!   0xAARRGGBB; alpha dropped);
//! - `label` (u8 or PCL's u32, clamped to 0–255).
//!
//! Integer ring/label values out of range clamp; NaN points are kept.
//!
//! # binary_compressed
//!
//! After the header: u32 compressed size, u32 uncompressed size (little-endian), then one LZF
//! block that decompresses to the fields laid out one after another (all x, then all y, ...),
//! `_` fields left out, as PCL writes. A file whose uncompressed size matches the layout with
//! the `_` fields included is read that way too.
//!
//! The LZF codec is hand-written (below) rather than a dependency. `cargo search lzf` could
//! not be run here (the registry mirror answers 404 to searches); the crate's docs.rs pages
//! show `lzf` 0.2 as a wrapper of the C liblzf (with a build script), 0.3 as a Rust rewrite,
//! and 1.0 marked "DEPRECATED!"; `lzf-rust` 0.1 is new and unused. The format is a hundred
//! lines, and owning them lets a corrupt stream become an error with its offset, and keeps the
//! output allocation bounded by the compressed bytes present. A file compressed by PCL 1.13
//! (liblzf) is one of the tests; by hand, the C liblzf (Debian's liblzf1) decoded this
//! compressor's output and PCL 1.13's `pcl_convert_pcd_ascii_binary` read this module's
//! files in all three encodings to identical values.
//!
//! # Writing
//!
//! v0.7 with `x y z` (F 4) and, as present, `intensity` (F 4), `time` (F 8, seconds), `ring`
//! (U 2), `rgb` (F 4, packed 0x00RRGGBB, alpha 0) and `label` (U 1; or another name, see
//! [`WriteOptions`]); WIDTH = POINTS, HEIGHT 1,
//! identity VIEWPOINT. Coordinates are rounded to f32. In ASCII, `rgb` is written as the
//! packed bits' unsigned integer and declared `TYPE U`, as PCL's own ASCII writer does, and
//! NaN as `nan`.

use std::path::Path;

use super::{
    AsciiField, CloudError, Column, Lines, LzfError, PointCloud, Scalar, WriteOptions,
    decode_ascii, decode_columns, map_fields, pack_rgb, read_file, write_file, write_float,
    write_float32,
};

/// How PCD data is stored after the header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PcdEncoding {
    /// One point per line, values as text.
    Ascii,
    /// Packed little-endian records, one per point (PCL's default).
    Binary,
    /// Fields one after another, LZF-compressed (PCL's `binary_compressed`).
    BinaryCompressed,
}

/// The most points a cloud file may claim (16 million, several seconds of the densest
/// spinning LiDARs; as decoded, up to about 700 MB). More is refused before anything is
/// allocated.
pub const MAX_CLOUD_POINTS: u64 = 16_000_000;

/// The most a PCD `binary_compressed` block may decompress to.
pub const MAX_DECOMPRESSED_CLOUD_BYTES: u64 = 256 << 20;

/// Reads a PCD file; see [`parse_pcd`].
pub fn read_pcd(path: &Path) -> Result<PointCloud, CloudError> {
    let bytes = read_file(path)?;
    parse_pcd(&bytes, &path.display().to_string())
}

/// Parses PCD bytes; `name` (usually the path) is used in error messages. See the module
/// docs for the accepted header and field names. Points come back in file order, NaN
/// included.
pub fn parse_pcd(bytes: &[u8], name: &str) -> Result<PointCloud, CloudError> {
    let h = parse_header(bytes, name)?;
    if h.points > MAX_CLOUD_POINTS {
        return Err(CloudError::HeaderTooLarge {
            file: name.to_string(),
            what: "points",
            claimed: h.points,
            limit: MAX_CLOUD_POINTS,
        });
    }
    let targets = map_fields(name, h.fields.iter().map(|f| (f.name.as_str(), true)))?;
    let available = (bytes.len() - h.data_offset) as u64;
    let truncated = |offset: usize, what: String, expected_bytes: u64, available_bytes: u64| {
        CloudError::Truncated {
            file: name.to_string(),
            offset: offset as u64,
            what,
            expected_bytes,
            available_bytes,
        }
    };
    match h.encoding {
        PcdEncoding::Ascii => {
            let fields: Vec<AsciiField> = h
                .fields
                .iter()
                .map(|f| AsciiField::Fixed {
                    name: f.name.clone(),
                    scalar: f.scalar,
                    count: f.count,
                })
                .collect();
            let mut lines = Lines::new(bytes, h.data_offset, h.data_line);
            decode_ascii(name, &mut lines, h.points, &fields, &targets, "points")
        }
        PcdEncoding::Binary => {
            let step: u64 = h.fields.iter().map(Field::bytes).sum();
            let needed = h.points.saturating_mul(step);
            if needed > available {
                return Err(truncated(
                    h.data_offset,
                    format!("{} points of {step} bytes", h.points),
                    needed,
                    available,
                ));
            }
            // Fits in memory, so fits in usize.
            let n = h.points as usize;
            let mut cols = Vec::new();
            let mut offset = 0usize;
            for (i, f) in h.fields.iter().enumerate() {
                if let Some(&(target, _)) = targets.iter().find(|&&(_, fi)| fi == i) {
                    cols.push(Column {
                        target,
                        scalar: f.scalar,
                        base: offset,
                        stride: step as usize,
                    });
                }
                offset += f.bytes() as usize;
            }
            decode_columns(&bytes[h.data_offset..], n, &cols, false).ok_or_else(|| {
                truncated(h.data_offset, "the point records".into(), needed, available)
            })
        }
        PcdEncoding::BinaryCompressed => {
            let at = h.data_offset;
            if available < 8 {
                return Err(truncated(
                    at,
                    "the binary_compressed sizes (2 × u32)".into(),
                    8,
                    available,
                ));
            }
            let u32_at =
                |o: usize| u32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
            let (compressed, uncompressed) = (u32_at(at) as u64, u32_at(at + 4) as u64);
            // LZF expands up to 88 times: a small file could otherwise decompress to 4 GiB.
            if uncompressed > MAX_DECOMPRESSED_CLOUD_BYTES {
                return Err(CloudError::HeaderTooLarge {
                    file: name.to_string(),
                    what: "bytes uncompressed in its binary_compressed block",
                    claimed: uncompressed,
                    limit: MAX_DECOMPRESSED_CLOUD_BYTES,
                });
            }
            if compressed > available - 8 {
                return Err(truncated(
                    at + 8,
                    "the LZF block".into(),
                    compressed,
                    available - 8,
                ));
            }
            let dense: u64 = h
                .fields
                .iter()
                .filter(|f| !f.is_pad())
                .map(Field::bytes)
                .sum();
            let padded: u64 = h.fields.iter().map(Field::bytes).sum();
            let with_pad = if uncompressed == h.points.saturating_mul(dense) {
                false
            } else if padded != dense && uncompressed == h.points.saturating_mul(padded) {
                true
            } else {
                return Err(CloudError::UncompressedSize {
                    file: name.to_string(),
                    offset: at as u64,
                    expected: h.points.saturating_mul(dense),
                    found: uncompressed,
                    points: h.points,
                    point_bytes: dense,
                });
            };
            let block = &bytes[at + 8..at + 8 + compressed as usize];
            let data =
                lzf_decompress(block, uncompressed as usize).map_err(|source| CloudError::Lzf {
                    file: name.to_string(),
                    offset: (at + 8 + source.at()) as u64,
                    source,
                })?;
            // The block decoded to exactly points × bytes-per-point, so this fits.
            let n = h.points as usize;
            let mut cols = Vec::new();
            let mut base = 0usize;
            for (i, f) in h.fields.iter().enumerate() {
                if f.is_pad() && !with_pad {
                    continue;
                }
                if let Some(&(target, _)) = targets.iter().find(|&&(_, fi)| fi == i) {
                    cols.push(Column {
                        target,
                        scalar: f.scalar,
                        base,
                        stride: f.bytes() as usize,
                    });
                }
                base += n * f.bytes() as usize;
            }
            decode_columns(&data, n, &cols, false).ok_or_else(|| {
                truncated(
                    at + 8,
                    "the decompressed fields".into(),
                    uncompressed,
                    data.len() as u64,
                )
            })
        }
    }
}

/// Writes `cloud` as a PCD file; see [`encode_pcd`].
pub fn write_pcd(path: &Path, cloud: &PointCloud, encoding: PcdEncoding) -> Result<(), CloudError> {
    write_pcd_with(path, cloud, encoding, &WriteOptions::default())
}

/// Writes `cloud` as a PCD file with `options`; see [`encode_pcd_with`].
pub fn write_pcd_with(
    path: &Path,
    cloud: &PointCloud,
    encoding: PcdEncoding,
    options: &WriteOptions<'_>,
) -> Result<(), CloudError> {
    let bytes = encode_pcd_with(cloud, encoding, options)?;
    write_file(path, &bytes)
}

/// Encodes `cloud` as PCD v0.7 (fields as in the module docs).
///
/// Returns a `Result`, not bare bytes: a cloud whose optional fields do not have one value per
/// point ([`PointCloud::check`]) is refused, and `binary_compressed` stores its sizes as u32,
/// so more than 4 GiB of point data is [`CloudError::TooLarge`].
pub fn encode_pcd(cloud: &PointCloud, encoding: PcdEncoding) -> Result<Vec<u8>, CloudError> {
    encode_pcd_with(cloud, encoding, &WriteOptions::default())
}

/// As [`encode_pcd`], with the label field named by `options`.
///
/// # Panics
/// If `options.label_name` is not a usable name (see [`WriteOptions::label_name`]).
pub fn encode_pcd_with(
    cloud: &PointCloud,
    encoding: PcdEncoding,
    options: &WriteOptions<'_>,
) -> Result<Vec<u8>, CloudError> {
    options.check();
    cloud.check()?;
    let fields = OutField::present(cloud);
    let n = cloud.len();
    let step: usize = fields.iter().map(|f| f.size()).sum();
    let mut out = Vec::with_capacity(512 + n * step);
    let list = |f: &dyn Fn(&OutField) -> String| fields.iter().map(f).collect::<Vec<_>>().join(" ");
    let data = match encoding {
        PcdEncoding::Ascii => "ascii",
        PcdEncoding::Binary => "binary",
        PcdEncoding::BinaryCompressed => "binary_compressed",
    };
    let header = format!(
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {}\nSIZE {}\nTYPE {}\nCOUNT {}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n",
        list(&|f| f.name(options.label_name).to_string()),
        list(&|f| f.size().to_string()),
        list(&|f| f.pcd_type(encoding).to_string()),
        list(&|_| "1".to_string()),
    );
    out.extend_from_slice(header.as_bytes());
    match encoding {
        PcdEncoding::Ascii => {
            for i in 0..n {
                for (j, f) in fields.iter().enumerate() {
                    if j > 0 {
                        out.push(b' ');
                    }
                    f.put_ascii(&mut out, cloud, i);
                }
                out.push(b'\n');
            }
        }
        PcdEncoding::Binary => {
            for i in 0..n {
                for f in &fields {
                    f.put_le(&mut out, cloud, i);
                }
            }
        }
        PcdEncoding::BinaryCompressed => {
            let mut soa = Vec::with_capacity(n * step);
            for f in &fields {
                for i in 0..n {
                    f.put_le(&mut soa, cloud, i);
                }
            }
            let packed = lzf_compress(&soa);
            for (what, len) in [
                ("uncompressed point data", soa.len()),
                ("compressed point data", packed.len()),
            ] {
                if u32::try_from(len).is_err() {
                    return Err(CloudError::TooLarge {
                        what,
                        bytes: len as u64,
                        max: u32::MAX as u64,
                    });
                }
            }
            out.extend_from_slice(&(packed.len() as u32).to_le_bytes());
            out.extend_from_slice(&(soa.len() as u32).to_le_bytes());
            out.extend_from_slice(&packed);
        }
    }
    Ok(out)
}

/// A field of a written PCD file.
#[derive(Debug, Clone, Copy)]
enum OutField {
    X,
    Y,
    Z,
    Intensity,
    Time,
    Ring,
    Rgb,
    Label,
}

impl OutField {
    fn present(c: &PointCloud) -> Vec<OutField> {
        let mut v = vec![OutField::X, OutField::Y, OutField::Z];
        let optional = [
            (c.intensity.is_some(), OutField::Intensity),
            (c.time.is_some(), OutField::Time),
            (c.ring.is_some(), OutField::Ring),
            (c.rgb.is_some(), OutField::Rgb),
            (c.label.is_some(), OutField::Label),
        ];
        v.extend(optional.iter().filter(|(p, _)| *p).map(|&(_, f)| f));
        v
    }

    fn name(self, label: &str) -> &str {
        match self {
            OutField::X => "x",
            OutField::Y => "y",
            OutField::Z => "z",
            OutField::Intensity => "intensity",
            OutField::Time => "time",
            OutField::Ring => "ring",
            OutField::Rgb => "rgb",
            OutField::Label => label,
        }
    }

    fn size(self) -> usize {
        match self {
            OutField::Time => 8,
            OutField::Ring => 2,
            OutField::Label => 1,
            _ => 4,
        }
    }

    fn pcd_type(self, encoding: PcdEncoding) -> char {
        match self {
            OutField::Ring | OutField::Label => 'U',
            // In ASCII the packed colour is written as an integer, and declared U as PCL's own
            // ASCII writer does: PCL 1.13 parses an F field's token as a float, so "65280"
            // under TYPE F would read back as the float 65280.0, not those bits.
            OutField::Rgb if encoding == PcdEncoding::Ascii => 'U',
            _ => 'F',
        }
    }

    // `present` lists only fields that are `Some`, and `encode_pcd` ran `check`, so the
    // indexing below stays in bounds.
    fn put_le(self, out: &mut Vec<u8>, c: &PointCloud, i: usize) {
        match self {
            OutField::X => out.extend_from_slice(&(c.points[i].x as f32).to_le_bytes()),
            OutField::Y => out.extend_from_slice(&(c.points[i].y as f32).to_le_bytes()),
            OutField::Z => out.extend_from_slice(&(c.points[i].z as f32).to_le_bytes()),
            OutField::Intensity => out.extend_from_slice(&field(&c.intensity)[i].to_le_bytes()),
            OutField::Time => out.extend_from_slice(&field(&c.time)[i].to_le_bytes()),
            OutField::Ring => out.extend_from_slice(&field(&c.ring)[i].to_le_bytes()),
            OutField::Rgb => out.extend_from_slice(&pack_rgb(field(&c.rgb)[i]).to_le_bytes()),
            OutField::Label => out.push(field(&c.label)[i]),
        }
    }

    fn put_ascii(self, out: &mut Vec<u8>, c: &PointCloud, i: usize) {
        use std::io::Write;
        match self {
            OutField::X => write_float32(out, c.points[i].x as f32),
            OutField::Y => write_float32(out, c.points[i].y as f32),
            OutField::Z => write_float32(out, c.points[i].z as f32),
            OutField::Intensity => write_float32(out, field(&c.intensity)[i]),
            OutField::Time => write_float(out, field(&c.time)[i]),
            // Writing into a Vec cannot fail.
            OutField::Ring => {
                let _ = write!(out, "{}", field(&c.ring)[i]);
            }
            OutField::Rgb => {
                let _ = write!(out, "{}", pack_rgb(field(&c.rgb)[i]));
            }
            OutField::Label => {
                let _ = write!(out, "{}", field(&c.label)[i]);
            }
        }
    }
}

fn field<T>(v: &Option<Vec<T>>) -> &[T] {
    v.as_deref().unwrap_or(&[])
}

/// One parsed FIELDS entry.
#[derive(Debug, Clone)]
struct Field {
    name: String,
    scalar: Scalar,
    count: usize,
}

impl Field {
    fn bytes(&self) -> u64 {
        (self.scalar.size() * self.count) as u64
    }

    fn is_pad(&self) -> bool {
        self.name == "_"
    }
}

#[derive(Debug)]
struct Header {
    fields: Vec<Field>,
    points: u64,
    encoding: PcdEncoding,
    /// Byte offset of the first data byte.
    data_offset: usize,
    /// Line number of the DATA line.
    data_line: usize,
}

/// One header line's arguments and its line number.
struct Seen<'a> {
    args: Vec<&'a str>,
    line: usize,
}

/// Largest accepted COUNT of one field.
const MAX_COUNT: usize = 1 << 24;

fn parse_header<'a>(bytes: &'a [u8], file: &str) -> Result<Header, CloudError> {
    const KEYWORDS: [&str; 11] = [
        "VERSION",
        "FIELDS",
        "COLUMNS",
        "SIZE",
        "TYPE",
        "COUNT",
        "WIDTH",
        "HEIGHT",
        "VIEWPOINT",
        "POINTS",
        "DATA",
    ];
    let header_err = |line: usize, expected: String, found: &str| CloudError::Header {
        file: file.to_string(),
        line,
        expected,
        found: found.to_string(),
    };
    let mut seen: Vec<(&'static str, Seen<'a>)> = Vec::new();
    let mut pos = 0usize;
    let mut line = 0usize;
    let data_offset = loop {
        if pos >= bytes.len() {
            return Err(CloudError::MissingHeaderLine {
                file: file.to_string(),
                line,
                keyword: "DATA",
            });
        }
        let rest = &bytes[pos..];
        let len = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
        pos += (len + 1).min(rest.len());
        line += 1;
        let raw = &rest[..len];
        let Ok(text) = std::str::from_utf8(raw) else {
            return Err(if seen.is_empty() {
                bad_magic(file, line, raw)
            } else {
                header_err(line, "a text header line".into(), &snippet(raw))
            });
        };
        let text = text.trim();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let mut toks = text.split_ascii_whitespace();
        let kw = toks.next().unwrap_or_default();
        let Some(&kw) = KEYWORDS.iter().find(|&&k| k == kw) else {
            return Err(if seen.is_empty() {
                bad_magic(file, line, raw)
            } else {
                header_err(
                    line,
                    "a PCD header keyword (FIELDS, SIZE, TYPE, COUNT, WIDTH, HEIGHT, VIEWPOINT, POINTS, DATA)".into(),
                    text,
                )
            });
        };
        let kw = if kw == "COLUMNS" { "FIELDS" } else { kw };
        if let Some((_, first)) = seen.iter().find(|(k, _)| *k == kw) {
            return Err(header_err(
                line,
                format!("one {kw} line (the first is line {})", first.line),
                text,
            ));
        }
        seen.push((
            kw,
            Seen {
                args: toks.collect(),
                line,
            },
        ));
        if kw == "DATA" {
            break pos;
        }
    };
    let get = |k: &str| seen.iter().find(|(kw, _)| *kw == k).map(|(_, s)| s);
    let missing = |keyword: &'static str| CloudError::MissingHeaderLine {
        file: file.to_string(),
        line,
        keyword,
    };
    let one_number = |s: &Seen<'_>, what: &str| -> Result<u64, CloudError> {
        match s.args.as_slice() {
            [v] => v
                .parse::<u64>()
                .map_err(|_| header_err(s.line, format!("{what} as one non-negative integer"), v)),
            _ => Err(header_err(
                s.line,
                format!("{what} as one non-negative integer"),
                &s.args.join(" "),
            )),
        }
    };

    let v07 = match get("VERSION") {
        None => false,
        Some(s) => match s.args.as_slice() {
            ["0.7" | ".7"] => true,
            ["0.6" | ".6" | "0.5" | ".5"] => false,
            _ => {
                return Err(header_err(
                    s.line,
                    "VERSION 0.7 (or 0.6, 0.5)".into(),
                    &s.args.join(" "),
                ));
            }
        },
    };

    let fields_line = get("FIELDS").ok_or_else(|| missing("FIELDS"))?;
    let names = &fields_line.args;
    if names.is_empty() {
        return Err(header_err(
            fields_line.line,
            "at least one field name".into(),
            "",
        ));
    }
    let nf = names.len();
    let per_field = |s: &Seen<'_>, kw: &str| -> Result<(), CloudError> {
        if s.args.len() == nf {
            Ok(())
        } else {
            Err(header_err(
                s.line,
                format!(
                    "{nf} {kw} values, one per field of FIELDS (line {})",
                    fields_line.line
                ),
                &s.args.join(" "),
            ))
        }
    };

    let (sizes, size_line) = match get("SIZE") {
        Some(s) => {
            per_field(s, "SIZE")?;
            let mut v = Vec::with_capacity(nf);
            for a in &s.args {
                v.push(
                    a.parse::<usize>()
                        .map_err(|_| header_err(s.line, "SIZE values 1, 2, 4 or 8".into(), a))?,
                );
            }
            (v, s.line)
        }
        None if v07 => return Err(missing("SIZE")),
        None => (vec![4; nf], fields_line.line),
    };
    let (types, type_line) = match get("TYPE") {
        Some(s) => {
            per_field(s, "TYPE")?;
            let mut v = Vec::with_capacity(nf);
            for a in &s.args {
                match *a {
                    "I" | "U" | "F" | "i" | "u" | "f" => {
                        v.push(a.as_bytes()[0].to_ascii_uppercase())
                    }
                    _ => return Err(header_err(s.line, "TYPE values I, U or F".into(), a)),
                }
            }
            (v, s.line)
        }
        None if v07 => return Err(missing("TYPE")),
        None => (vec![b'F'; nf], fields_line.line),
    };
    let counts = match get("COUNT") {
        Some(s) => {
            per_field(s, "COUNT")?;
            let mut v = Vec::with_capacity(nf);
            for a in &s.args {
                // The cap keeps size × count and the record size far from overflow; no real
                // field (even a 308-bin histogram) comes near it.
                match a.parse::<usize>() {
                    Ok(c) if (1..=MAX_COUNT).contains(&c) => v.push(c),
                    _ => {
                        return Err(header_err(
                            s.line,
                            format!("COUNT values from 1 to {MAX_COUNT}"),
                            a,
                        ));
                    }
                }
            }
            v
        }
        None => vec![1; nf],
    };
    let mut fields = Vec::with_capacity(nf);
    for i in 0..nf {
        let scalar = match (types[i], sizes[i]) {
            (b'I', 1) => Scalar::I8,
            (b'I', 2) => Scalar::I16,
            (b'I', 4) => Scalar::I32,
            (b'I', 8) => Scalar::I64,
            (b'U', 1) => Scalar::U8,
            (b'U', 2) => Scalar::U16,
            (b'U', 4) => Scalar::U32,
            (b'U', 8) => Scalar::U64,
            (b'F', 4) => Scalar::F32,
            (b'F', 8) => Scalar::F64,
            (t, s) => {
                let expected = if t == b'F' { "4 or 8" } else { "1, 2, 4 or 8" };
                return Err(header_err(
                    type_line.max(size_line),
                    format!(
                        "SIZE {expected} for TYPE {} (field `{}`)",
                        t as char, names[i]
                    ),
                    &format!("SIZE {s}"),
                ));
            }
        };
        fields.push(Field {
            name: names[i].to_string(),
            scalar,
            count: counts[i],
        });
    }

    if let Some(s) = get("VIEWPOINT") {
        let ok = s.args.len() == 7 && s.args.iter().all(|a| a.parse::<f64>().is_ok());
        if !ok {
            return Err(header_err(
                s.line,
                "VIEWPOINT tx ty tz qw qx qy qz (7 numbers)".into(),
                &s.args.join(" "),
            ));
        }
    }

    let width = get("WIDTH").map(|s| one_number(s, "WIDTH")).transpose()?;
    let height = get("HEIGHT").map(|s| one_number(s, "HEIGHT")).transpose()?;
    let points_line = get("POINTS");
    let points = points_line.map(|s| one_number(s, "POINTS")).transpose()?;
    if v07 && width.is_none() {
        return Err(missing("WIDTH"));
    }
    let points = match (points, width) {
        (Some(p), _) => p,
        (None, _) if v07 => return Err(missing("POINTS")),
        (None, Some(w)) => w.saturating_mul(height.unwrap_or(1)),
        (None, None) => return Err(missing("POINTS")),
    };
    if let (Some(w), Some(pl)) = (width, points_line) {
        let h = height.unwrap_or(1);
        if w.checked_mul(h) != Some(points) {
            return Err(CloudError::PointCountMismatch {
                file: file.to_string(),
                line: pl.line,
                points,
                width: w,
                height: h,
            });
        }
    }

    let data = get("DATA").ok_or_else(|| missing("DATA"))?;
    let encoding = match data.args.as_slice() {
        [d] if d.eq_ignore_ascii_case("ascii") => PcdEncoding::Ascii,
        [d] if d.eq_ignore_ascii_case("binary") => PcdEncoding::Binary,
        [d] if d.eq_ignore_ascii_case("binary_compressed") => PcdEncoding::BinaryCompressed,
        _ => {
            return Err(header_err(
                data.line,
                "DATA ascii, binary or binary_compressed".into(),
                &data.args.join(" "),
            ));
        }
    };
    Ok(Header {
        fields,
        points,
        encoding,
        data_offset,
        data_line: data.line,
    })
}

fn bad_magic(file: &str, line: usize, raw: &[u8]) -> CloudError {
    CloudError::BadMagic {
        file: file.to_string(),
        line,
        expected: "a PCD header (`# .PCD` comment, VERSION or FIELDS line)",
        found: snippet(raw),
    }
}

/// The start of a line, for messages: a binary file has no line breaks to stop at.
fn snippet(raw: &[u8]) -> String {
    let s = String::from_utf8_lossy(&raw[..raw.len().min(60)]).into_owned();
    if raw.len() > 60 { s + "…" } else { s }
}

// ---------------------------------------------------------------------------------------------
// LZF (liblzf's raw format, as PCL's pcl::lzfCompress / lzfDecompress use it).
//
// A stream is a sequence of tokens, each starting with a control byte `c`:
// - `c < 32`: a literal run; the next `c + 1` bytes are copied.
// - else: a back reference. `len = c >> 5`; if it is 7, the next byte is added. Then
//   `distance = ((c & 0x1f) << 8) + next byte + 1`, and `len + 2` bytes are copied from
//   `distance` bytes back in the output (they may overlap what is being written).

/// Longest literal run in one token.
const LZF_MAX_LITERAL: usize = 32;
/// Farthest back reference, in bytes.
const LZF_MAX_DISTANCE: usize = 1 << 13;
/// Longest back reference: 7 + 255 + 2.
const LZF_MAX_MATCH: usize = 264;
/// Best-case expansion of a stream: a 3-byte token yields at most 264 bytes. Bounds the
/// output allocation by the bytes actually in the file, whatever size the header claims.
const LZF_MAX_EXPANSION: usize = LZF_MAX_MATCH / 3;

impl LzfError {
    /// Offset in the compressed stream where the problem was found.
    fn at(&self) -> usize {
        match *self {
            LzfError::InputTruncated { at, .. }
            | LzfError::BackrefBeforeStart { at, .. }
            | LzfError::OutputOverflow { at, .. } => at,
            LzfError::SizeMismatch { .. } => 0,
        }
    }
}

/// Decompresses a liblzf stream that must produce exactly `expected_len` bytes.
fn lzf_decompress(input: &[u8], expected_len: usize) -> Result<Vec<u8>, LzfError> {
    let mut out: Vec<u8> =
        Vec::with_capacity(expected_len.min(input.len().saturating_mul(LZF_MAX_EXPANSION)));
    let mut ip = 0usize;
    while ip < input.len() {
        let at = ip;
        let ctrl = input[ip] as usize;
        ip += 1;
        let truncated = |needed: usize, ip: usize| LzfError::InputTruncated {
            at,
            needed,
            available: input.len() - ip,
        };
        let overflow = |len: usize, produced: usize| LzfError::OutputOverflow {
            at,
            would_be: produced + len,
            expected: expected_len,
        };
        if ctrl < 32 {
            let run = ctrl + 1;
            if input.len() - ip < run {
                return Err(truncated(run, ip));
            }
            if out.len() + run > expected_len {
                return Err(overflow(run, out.len()));
            }
            out.extend_from_slice(&input[ip..ip + run]);
            ip += run;
        } else {
            let mut len = ctrl >> 5;
            let need = if len == 7 { 2 } else { 1 };
            if input.len() - ip < need {
                return Err(truncated(need, ip));
            }
            if len == 7 {
                len += input[ip] as usize;
                ip += 1;
            }
            len += 2;
            let distance = ((ctrl & 0x1f) << 8) + input[ip] as usize + 1;
            ip += 1;
            if distance > out.len() {
                return Err(LzfError::BackrefBeforeStart {
                    at,
                    distance,
                    produced: out.len(),
                });
            }
            if out.len() + len > expected_len {
                return Err(overflow(len, out.len()));
            }
            // Copy in chunks no longer than what lies between the source and the end: an
            // overlapping reference (distance < len) repeats a pattern, and each chunk then
            // reads only bytes already written.
            let mut src = out.len() - distance;
            let mut left = len;
            while left > 0 {
                let chunk = left.min(out.len() - src);
                out.extend_from_within(src..src + chunk);
                src += chunk;
                left -= chunk;
            }
        }
    }
    if out.len() != expected_len {
        return Err(LzfError::SizeMismatch {
            expected: expected_len,
            found: out.len(),
        });
    }
    Ok(out)
}

/// Compresses into a liblzf stream: greedy matching with a hash table of 3-byte prefixes, like
/// liblzf's "fast" mode (it may compress a little less than liblzf, but any liblzf decoder,
/// PCL's included, reads it).
fn lzf_compress(input: &[u8]) -> Vec<u8> {
    const HASH_BITS: u32 = 14;
    let hash = |b: &[u8]| {
        let v = (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32;
        (v.wrapping_mul(2_654_435_761) >> (32 - HASH_BITS)) as usize
    };
    let n = input.len();
    let mut out = Vec::with_capacity(n + n / LZF_MAX_LITERAL + 1);
    // Last position of each hashed prefix; usize::MAX = none yet.
    let mut table = vec![usize::MAX; 1 << HASH_BITS];
    let mut literal_start = 0;
    let mut i = 0;
    while i + 2 < n {
        let h = hash(&input[i..]);
        let candidate = table[h];
        table[h] = i;
        if candidate != usize::MAX {
            let distance = i - candidate;
            if distance <= LZF_MAX_DISTANCE && input[candidate..candidate + 3] == input[i..i + 3] {
                let max = (n - i).min(LZF_MAX_MATCH);
                let mut len = 3;
                while len < max && input[candidate + len] == input[i + len] {
                    len += 1;
                }
                emit_literals(&mut out, &input[literal_start..i]);
                let (l, off) = (len - 2, distance - 1);
                if l < 7 {
                    out.push(((l << 5) | (off >> 8)) as u8);
                } else {
                    out.push(((7 << 5) | (off >> 8)) as u8);
                    out.push((l - 7) as u8);
                }
                out.push((off & 0xff) as u8);
                // Index the positions inside the match so that later data can refer to them.
                let end = i + len;
                for j in i + 1..end.min(n.saturating_sub(2)) {
                    table[hash(&input[j..])] = j;
                }
                i = end;
                literal_start = i;
                continue;
            }
        }
        i += 1;
    }
    emit_literals(&mut out, &input[literal_start..]);
    out
}

fn emit_literals(out: &mut Vec<u8>, lit: &[u8]) {
    for chunk in lit.chunks(LZF_MAX_LITERAL) {
        out.push((chunk.len() - 1) as u8);
        out.extend_from_slice(chunk);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    fn f32s(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    fn with_data(header: &str, data: &[u8]) -> Vec<u8> {
        let mut b = header.as_bytes().to_vec();
        b.extend_from_slice(data);
        b
    }

    #[test]
    fn ascii_with_intensity_and_nan_point() {
        let text = "\
# .PCD v0.7 - Point Cloud Data file format
VERSION 0.7
FIELDS x y z intensity
SIZE 4 4 4 4
TYPE F F F F
COUNT 1 1 1 1
WIDTH 3
HEIGHT 1
VIEWPOINT 0 0 0 1 0 0 0
POINTS 3
DATA ascii
1.5 -2.25 3 10
nan nan nan 0

0.125 0 -1e2 255.5
";
        let c = parse_pcd(text.as_bytes(), "a.pcd").unwrap();
        assert_eq!(c.len(), 3);
        assert_eq!(c.points[0], Point3::new(1.5, -2.25, 3.0));
        assert!(c.points[1].x.is_nan() && c.points[1].y.is_nan() && c.points[1].z.is_nan());
        assert_eq!(c.points[2], Point3::new(0.125, 0.0, -100.0));
        assert_eq!(c.intensity, Some(vec![10.0, 0.0, 255.5]));
        assert_eq!((c.time, c.ring, c.rgb, c.label), (None, None, None, None));
    }

    #[test]
    fn binary_with_padding_and_count_3_field() {
        // x y z, 4 padding bytes, intensity, ring U2, a 3-float `normal`, label U4 (PCL's u32).
        let header = "\
VERSION 0.7
FIELDS x y z _ intensity ring normal label
SIZE 4 4 4 1 4 2 4 4
TYPE F F F U F U F U
COUNT 1 1 1 4 1 1 3 1
WIDTH 2
HEIGHT 1
POINTS 2
DATA binary
";
        let mut data = Vec::new();
        for (p, i, r, l) in [
            ([1.0f32, 2.0, 3.0], 7.5f32, 5u16, 1u32),
            ([-4.0, 0.5, 6.0], 0.25, 63, 300),
        ] {
            data.extend(f32s(&p));
            data.extend([0xAA; 4]);
            data.extend(i.to_le_bytes());
            data.extend(r.to_le_bytes());
            data.extend(f32s(&[9.0, 9.0, 9.0]));
            data.extend(l.to_le_bytes());
        }
        assert_eq!(data.len(), 2 * 38);
        let c = parse_pcd(&with_data(header, &data), "pad.pcd").unwrap();
        assert_eq!(
            c.points,
            vec![Point3::new(1.0, 2.0, 3.0), Point3::new(-4.0, 0.5, 6.0)]
        );
        assert_eq!(c.intensity, Some(vec![7.5, 0.25]));
        assert_eq!(c.ring, Some(vec![5, 63]));
        // 300 does not fit a u8 label: clamped.
        assert_eq!(c.label, Some(vec![1, 255]));
    }

    #[test]
    fn count_gt_1_on_a_known_field_takes_the_first_value() {
        let text = "\
FIELDS x y z intensity
SIZE 4 4 4 4
TYPE F F F F
COUNT 1 1 1 2
POINTS 1
DATA ascii
1 2 3 40 50
";
        let c = parse_pcd(text.as_bytes(), "c.pcd").unwrap();
        assert_eq!(c.intensity, Some(vec![40.0]));
    }

    #[test]
    fn livox_fields_offset_time_and_line() {
        let header = "\
# .PCD v0.7 - Point Cloud Data file format
VERSION 0.7
FIELDS x y z reflectivity tag line offset_time
SIZE 4 4 4 1 1 1 4
TYPE F F F U U U U
COUNT 1 1 1 1 1 1 1
WIDTH 2
HEIGHT 1
VIEWPOINT 0 0 0 1 0 0 0
POINTS 2
DATA binary
";
        let mut data = Vec::new();
        for (p, refl, tag, line, t) in [
            ([10.0f32, 0.0, 1.0], 200u8, 0x10u8, 3u8, 0u32),
            ([0.0, -10.0, 2.0], 15, 0, 5, 99_999_000),
        ] {
            data.extend(f32s(&p));
            data.extend([refl, tag, line]);
            data.extend(t.to_le_bytes());
        }
        let c = parse_pcd(&with_data(header, &data), "livox.pcd").unwrap();
        assert_eq!(c.points[1], Point3::new(0.0, -10.0, 2.0));
        assert_eq!(c.intensity, Some(vec![200.0, 15.0]));
        assert_eq!(c.ring, Some(vec![3, 5]));
        // u32 ns → s: 99 999 000 ns = 0.099999 s.
        assert_eq!(c.time, Some(vec![0.0, 0.099_999]));
    }

    #[test]
    fn ouster_t_wins_over_timestamp_and_u64_timestamp_is_nanoseconds() {
        let header = "\
VERSION 0.7
FIELDS x y z intensity t reflectivity ring timestamp
SIZE 4 4 4 4 4 2 2 8
TYPE F F F F U U U U
COUNT 1 1 1 1 1 1 1 1
WIDTH 1
HEIGHT 1
POINTS 1
DATA binary
";
        let mut data = f32s(&[1.0, 2.0, 3.0, 123.0]);
        data.extend(2_500_000u32.to_le_bytes());
        data.extend(77u16.to_le_bytes());
        data.extend(127u16.to_le_bytes());
        data.extend(1_700_000_000_500_000_000u64.to_le_bytes());
        let c = parse_pcd(&with_data(header, &data), "ouster.pcd").unwrap();
        // `intensity` wins over `reflectivity`, `t` over `timestamp`.
        assert_eq!(c.intensity, Some(vec![123.0]));
        assert_eq!(c.time, Some(vec![0.0025]));
        assert_eq!(c.ring, Some(vec![127]));

        let only_stamp = header.replace(" t reflectivity", " tt reflectivity");
        let c = parse_pcd(&with_data(&only_stamp, &data), "ouster.pcd").unwrap();
        assert_eq!(c.time, Some(vec![1_700_000_000.5]));
    }

    #[test]
    fn packed_rgb_float_and_rgba_u32() {
        // rgb as PCL's float: bits 0x00FF8001 are a tiny denormal float. rgba as u32 with alpha.
        let header = "\
VERSION 0.7
FIELDS x y z rgb
SIZE 4 4 4 4
TYPE F F F F
WIDTH 1
HEIGHT 1
POINTS 1
DATA binary
";
        let mut data = f32s(&[0.0, 0.0, 0.0]);
        data.extend(0x00FF_8001u32.to_le_bytes());
        let c = parse_pcd(&with_data(header, &data), "rgb.pcd").unwrap();
        assert_eq!(c.rgb, Some(vec![[0xFF, 0x80, 0x01]]));

        // With alpha 0xFF and red ≥ 0x80 the float is a NaN; its bits must survive.
        let header = header
            .replace("FIELDS x y z rgb", "FIELDS x y z rgba")
            .replace("TYPE F F F F", "TYPE F F F U");
        let mut data = f32s(&[0.0, 0.0, 0.0]);
        data.extend(0xFFA0_0B0Cu32.to_le_bytes());
        let c = parse_pcd(&with_data(&header, &data), "rgba.pcd").unwrap();
        assert_eq!(c.rgb, Some(vec![[0xA0, 0x0B, 0x0C]]));

        // ASCII: current PCL writes the bits as an integer, older PCL as the float.
        let text = "\
FIELDS x y z rgb
SIZE 4 4 4 4
TYPE F F F F
POINTS 2
DATA ascii
0 0 0 4278256128
0 0 0 2.34184089e-38
";
        let c = parse_pcd(text.as_bytes(), "rgb.pcd").unwrap();
        let old_bits = 2.341_840_9e-38f32.to_bits();
        assert_eq!(
            c.rgb,
            Some(vec![[0x01, 0x02, 0x00], super::super::unpack_rgb(old_bits)])
        );
        assert_eq!(4_278_256_128u32, 0xFF01_0200);
    }

    /// The compressed layout of 2 points (x y z): all x, all y, all z.
    fn soa_2_points() -> Vec<u8> {
        f32s(&[1.0, -1.0, 2.0, 0.5, 3.0, 100.0])
    }

    const XYZ_COMPRESSED_HEADER: &str = "\
VERSION 0.7
FIELDS x y z
SIZE 4 4 4
TYPE F F F
COUNT 1 1 1
WIDTH 2
HEIGHT 1
VIEWPOINT 0 0 0 1 0 0 0
POINTS 2
DATA binary_compressed
";

    fn compressed_file(header: &str, stream: &[u8], uncompressed: u32) -> Vec<u8> {
        let mut b = header.as_bytes().to_vec();
        b.extend((stream.len() as u32).to_le_bytes());
        b.extend(uncompressed.to_le_bytes());
        b.extend_from_slice(stream);
        b
    }

    #[test]
    fn binary_compressed_from_a_literal_only_stream() {
        // 24 bytes as one literal run: control byte 23 (= 24 - 1), then the bytes.
        let mut stream = vec![23u8];
        stream.extend(soa_2_points());
        let c = parse_pcd(
            &compressed_file(XYZ_COMPRESSED_HEADER, &stream, 24),
            "lit.pcd",
        )
        .unwrap();
        assert_eq!(
            c.points,
            vec![Point3::new(1.0, 2.0, 3.0), Point3::new(-1.0, 0.5, 100.0)]
        );
    }

    #[test]
    fn binary_compressed_with_hand_made_back_references() {
        // 4 points (1, 2, 0): x block = four 1.0f32, y = four 2.0f32, z = four 0.0f32.
        let header = XYZ_COMPRESSED_HEADER
            .replace("WIDTH 2", "WIDTH 4")
            .replace("POINTS 2", "POINTS 4");
        let one = 1.0f32.to_le_bytes(); // 00 00 80 3f
        let two = 2.0f32.to_le_bytes(); // 00 00 00 40
        let mut stream = Vec::new();
        // x: literal 4 bytes, then copy 12 bytes from 4 back (overlapping: repeats 1.0).
        // len 12 → len - 2 = 10 ≥ 7 → control (7 << 5) | ((4 - 1) >> 8) = 0xE0, extra 10 - 7 = 3,
        // then (4 - 1) & 0xff = 3.
        stream.extend([3u8]);
        stream.extend(one);
        stream.extend([0xE0, 3, 3]);
        // y: literal 4 bytes of 2.0, then a short reference: 12 bytes from 4 back again, but
        // split as 5 + 7 to use the short form: len 5 → (5 - 2) << 5 = 0x60, offset 3.
        stream.extend([3u8]);
        stream.extend(two);
        stream.extend([0x60, 3]);
        stream.extend([(7 - 2) << 5, 3]); // 0xA0, 7 bytes
        // z: literal one zero byte, then copy 15 from 1 back.
        // len 15 → 13 ≥ 7 → 0xE0, extra 6, offset 0.
        stream.extend([0u8, 0]);
        stream.extend([0xE0, 6, 0]);
        let c = parse_pcd(&compressed_file(&header, &stream, 48), "ref.pcd").unwrap();
        assert_eq!(c.points, vec![Point3::new(1.0, 2.0, 0.0); 4]);
    }

    /// 16 Velodyne-like points, written as ASCII here and converted to binary_compressed by
    /// PCL 1.13.0 itself (Debian `pcl-tools`):
    /// `pcl_convert_pcd_ascii_binary velo_ascii.pcd velo_lzf.pcd 2`. The bytes after the DATA
    /// line are below (PCL pads the file to 4096 bytes with zeros; 64 of them are kept). The
    /// stream is liblzf's, with short and extended references up to 296 bytes back.
    #[test]
    fn reads_binary_compressed_written_by_pcl() {
        const ASCII: &str = "\
# .PCD v0.7 - Point Cloud Data file format
VERSION 0.7
FIELDS x y z intensity ring time
SIZE 4 4 4 4 2 4
TYPE F F F F U F
COUNT 1 1 1 1 1 1
WIDTH 16
HEIGHT 1
VIEWPOINT 0 0 0 1 0 0 0
POINTS 16
DATA ascii
";
        const PCL_DATA: [u8; 149] = [
            0x8d, 0x00, 0x00, 0x00, 0x60, 0x01, 0x00, 0x00, 0x06, 0x00, 0x00, 0x80, 0x3f, 0x00,
            0x00, 0xc0, 0x20, 0x03, 0x04, 0x00, 0x40, 0x00, 0x00, 0x20, 0x20, 0x03, 0xe0, 0x27,
            0x0f, 0x02, 0x00, 0xc0, 0x00, 0xe0, 0x15, 0x03, 0x20, 0x53, 0xe0, 0x14, 0x03, 0xe0,
            0x06, 0x00, 0x02, 0x80, 0x3e, 0x00, 0xe0, 0x04, 0x03, 0x00, 0x00, 0x40, 0x9b, 0xe0,
            0x02, 0x03, 0x00, 0x40, 0x20, 0x0b, 0xe0, 0x03, 0x03, 0x40, 0x00, 0x04, 0x20, 0x41,
            0x00, 0x00, 0xa0, 0x20, 0x03, 0x40, 0x00, 0xe0, 0x27, 0x0b, 0x04, 0x01, 0x00, 0x02,
            0x00, 0x03, 0x20, 0x38, 0xe0, 0x0f, 0x07, 0x60, 0x00, 0x00, 0x3b, 0x20, 0x93, 0x20,
            0x03, 0x00, 0xc0, 0x20, 0x03, 0x01, 0x00, 0x3c, 0x21, 0x27, 0x20, 0x03, 0x00, 0x40,
            0x20, 0x03, 0x00, 0x60, 0x20, 0x03, 0x00, 0x80, 0x20, 0x03, 0x00, 0x90, 0x20, 0x03,
            0x00, 0xa0, 0x20, 0x03, 0x00, 0xb0, 0x20, 0x03, 0x00, 0xc0, 0x20, 0x03, 0x00, 0xd0,
            0x20, 0x03, 0x00, 0xe0, 0x20, 0x03, 0x01, 0xf0, 0x3c,
        ];
        // The generator's values: x = 1 + 0.5 (i mod 4), y = ∓2, z = 0.25 ⌊i / 4⌋,
        // intensity = 10 (i mod 3), ring = i mod 4, time = i / 512 s (exact in f32).
        let mut text = ASCII.to_string();
        for i in 0..16 {
            let (x, y, z) = (
                1.0 + 0.5 * (i % 4) as f64,
                if i < 8 { -2.0 } else { 2.0 },
                0.25 * (i / 4) as f64,
            );
            text += &format!(
                "{x} {y} {z} {} {} {}\n",
                10 * (i % 3),
                i % 4,
                i as f64 / 512.0
            );
        }
        let header = ASCII.replace("DATA ascii", "DATA binary_compressed");
        let mut file = with_data(&header, &PCL_DATA);
        file.extend([0u8; 64]);
        let from_pcl = parse_pcd(&file, "velo_lzf.pcd").unwrap();
        let from_text = parse_pcd(text.as_bytes(), "velo_ascii.pcd").unwrap();
        assert_eq!(from_pcl, from_text);
        assert_eq!(from_pcl.points[13], Point3::new(1.5, 2.0, 0.75));
        assert_eq!(from_pcl.intensity.as_ref().unwrap()[13], 10.0);
        assert_eq!(from_pcl.ring.as_ref().unwrap()[13], 1);
        assert_eq!(from_pcl.time.as_ref().unwrap()[13], 13.0 / 512.0);
        // And our compressor's output for the same cloud reads back the same.
        let ours = encode_pcd(&from_pcl, PcdEncoding::BinaryCompressed).unwrap();
        let back = parse_pcd(&ours, "ours.pcd").unwrap();
        assert_eq!(back.points, from_pcl.points);
        assert_eq!(back.time, from_pcl.time);
    }

    #[test]
    fn binary_compressed_skips_padding_fields_like_pcl() {
        // PCL leaves `_` fields out of the compressed layout.
        let header = "\
VERSION 0.7
FIELDS x _ y z
SIZE 4 4 4 4
TYPE F F F F
COUNT 1 1 1 1
WIDTH 2
HEIGHT 1
POINTS 2
DATA binary_compressed
";
        let mut stream = vec![23u8];
        stream.extend(soa_2_points());
        let c = parse_pcd(&compressed_file(header, &stream, 24), "pad.pcd").unwrap();
        assert_eq!(c.points[1], Point3::new(-1.0, 0.5, 100.0));
        // Another writer might include the padding block: 32 bytes, with 8 in second place.
        let mut soa = f32s(&[1.0, -1.0]);
        soa.extend([0u8; 8]);
        soa.extend(f32s(&[2.0, 0.5, 3.0, 100.0]));
        let mut stream = vec![31u8];
        stream.extend(soa);
        let c = parse_pcd(&compressed_file(header, &stream, 32), "pad.pcd").unwrap();
        assert_eq!(c.points[1], Point3::new(-1.0, 0.5, 100.0));
    }

    fn full_cloud(n: usize) -> PointCloud {
        // Deterministic values, exactly representable in f32 where the format stores f32.
        let mut c = PointCloud::new();
        for i in 0..n {
            let k = i as f64;
            c.points.push(Point3::new(
                k * 0.25 - 3.0,
                (i % 17) as f64 * 0.5,
                -(k * 0.125),
            ));
        }
        c.intensity = Some((0..n).map(|i| (i % 256) as f32 * 0.5).collect());
        c.time = Some((0..n).map(|i| i as f64 * 1e-5 + 1_700_000_000.0).collect());
        c.ring = Some((0..n).map(|i| (i % 128) as u16).collect());
        c.rgb = Some(
            (0..n)
                .map(|i| [i as u8, (i >> 3) as u8, 255 - i as u8])
                .collect(),
        );
        c.label = Some((0..n).map(|i| (i % 2) as u8).collect());
        c
    }

    #[test]
    fn round_trips_every_encoding_with_all_fields() {
        let mut c = full_cloud(1000);
        c.points[7] = Point3::new(f64::NAN, f64::NAN, f64::NAN);
        c.rgb.as_mut().unwrap()[3] = [0xFF, 0xFF, 0xFF];
        for enc in [
            PcdEncoding::Ascii,
            PcdEncoding::Binary,
            PcdEncoding::BinaryCompressed,
        ] {
            let bytes = encode_pcd(&c, enc).unwrap();
            let back = parse_pcd(&bytes, "rt.pcd").unwrap();
            assert_eq!(back.len(), c.len(), "{enc:?}");
            for (i, (a, b)) in c.points.iter().zip(&back.points).enumerate() {
                if i == 7 {
                    assert!(b.x.is_nan() && b.y.is_nan() && b.z.is_nan());
                } else {
                    assert_eq!(a, b, "{enc:?} point {i}");
                }
            }
            assert_eq!(back.intensity, c.intensity, "{enc:?}");
            assert_eq!(back.time, c.time, "{enc:?}");
            assert_eq!(back.ring, c.ring, "{enc:?}");
            assert_eq!(back.rgb, c.rgb, "{enc:?}");
            assert_eq!(back.label, c.label, "{enc:?}");
        }
        // The compressed file is smaller than the binary one (the fields repeat a lot).
        let bin = encode_pcd(&c, PcdEncoding::Binary).unwrap().len();
        let lzf = encode_pcd(&c, PcdEncoding::BinaryCompressed).unwrap().len();
        assert!(lzf < bin * 3 / 4, "{lzf} vs {bin}");
    }

    #[test]
    fn written_header_is_pcl_v07() {
        let mut c = full_cloud(2);
        c.points = vec![Point3::new(1.0, 2.0, 3.0), Point3::new(0.1, 0.0, 0.0)];
        let bytes = encode_pcd(&c, PcdEncoding::Ascii).unwrap();
        let text = String::from_utf8(bytes).unwrap();
        let expected = "\
# .PCD v0.7 - Point Cloud Data file format
VERSION 0.7
FIELDS x y z intensity time ring rgb label
SIZE 4 4 4 4 8 2 4 1
TYPE F F F F F U U U
COUNT 1 1 1 1 1 1 1 1
WIDTH 2
HEIGHT 1
VIEWPOINT 0 0 0 1 0 0 0
POINTS 2
DATA ascii
1 2 3 0 1700000000 0 255 0
0.1 0 0 0.5 1700000000.00001 1 65790 1
";
        assert_eq!(text, expected);
        // 0.1 is stored as f32: it reads back as 0.1f32, not 0.1f64.
        let back = parse_pcd(text.as_bytes(), "h.pcd").unwrap();
        assert_eq!(back.points[1].x, 0.1f32 as f64);

        let bin = encode_pcd(&c, PcdEncoding::Binary).unwrap();
        let data_at = bin.windows(12).position(|w| w == b"DATA binary\n").unwrap() + 12;
        assert_eq!(bin.len() - data_at, 2 * 31);
        assert_eq!(&bin[data_at..data_at + 4], &1.0f32.to_le_bytes());
    }

    #[test]
    fn empty_cloud_round_trips() {
        let c = PointCloud::new();
        for enc in [
            PcdEncoding::Ascii,
            PcdEncoding::Binary,
            PcdEncoding::BinaryCompressed,
        ] {
            assert_eq!(
                parse_pcd(&encode_pcd(&c, enc).unwrap(), "e.pcd").unwrap(),
                c
            );
        }
    }

    #[test]
    fn old_headers_default_like_pcl() {
        // v0.5: COLUMNS, no SIZE/TYPE (float 4), no WIDTH (POINTS).
        let text = "VERSION .5\nCOLUMNS x y z\nPOINTS 1\nDATA ascii\n1 2 3\n";
        let c = parse_pcd(text.as_bytes(), "old.pcd").unwrap();
        assert_eq!(c.points, vec![Point3::new(1.0, 2.0, 3.0)]);
        // v0.6 without POINTS: WIDTH × HEIGHT.
        let text = "VERSION 0.6\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\nWIDTH 1\nHEIGHT 2\nDATA ascii\n1 2 3\n4 5 6\n";
        assert_eq!(parse_pcd(text.as_bytes(), "old.pcd").unwrap().len(), 2);
    }

    fn err(bytes: &[u8]) -> CloudError {
        parse_pcd(bytes, "bad.pcd").unwrap_err()
    }

    const XYZ_BINARY: &str = "\
VERSION 0.7
FIELDS x y z
SIZE 4 4 4
TYPE F F F
WIDTH 3
HEIGHT 1
POINTS 3
DATA binary
";

    #[test]
    fn truncated_binary_reports_bytes() {
        let e = err(&with_data(XYZ_BINARY, &[0u8; 30]));
        match &e {
            CloudError::Truncated {
                offset,
                expected_bytes: 36,
                available_bytes: 30,
                what,
                ..
            } => {
                assert_eq!(*offset as usize, XYZ_BINARY.len());
                assert_eq!(what, "3 points of 12 bytes");
            }
            other => panic!("{other:?}"),
        }
        let msg = e.to_string();
        assert!(
            msg.contains("bad.pcd") && msg.contains("36") && msg.contains("30"),
            "{msg}"
        );
    }

    #[test]
    fn absurd_point_count_fails_without_allocating() {
        // Past the point budget: refused from the header alone.
        let huge = XYZ_BINARY
            .replace("WIDTH 3", "WIDTH 4000000000")
            .replace("POINTS 3", "POINTS 4000000000");
        match err(&with_data(&huge, &[0u8; 36])) {
            CloudError::HeaderTooLarge {
                claimed: 4_000_000_000,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
        // Within the budget but more than the file holds: refused before allocating.
        let h = XYZ_BINARY
            .replace("WIDTH 3", "WIDTH 15000000")
            .replace("POINTS 3", "POINTS 15000000");
        match err(&with_data(&h, &[0u8; 36])) {
            CloudError::Truncated {
                expected_bytes: 180_000_000,
                available_bytes: 36,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
        // The same lie in an ASCII file: the capacity is bounded by the text present.
        let h = h.replace("DATA binary", "DATA ascii");
        match err(&with_data(&h, b"1 2 3\n")) {
            CloudError::TooFewRecords {
                line: 9,
                expected: 15_000_000,
                found: 1,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn lying_points_count() {
        let h = XYZ_BINARY.replace("POINTS 3", "POINTS 4");
        match err(&with_data(&h, &[0u8; 48])) {
            CloudError::PointCountMismatch {
                line: 7,
                points: 4,
                width: 3,
                height: 1,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn ascii_bad_token_and_short_line_name_the_line() {
        let head = "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 3\nDATA ascii\n";
        let e = err(format!("{head}1 2 3\n4 5 6\n7 abc 9\n").as_bytes());
        match &e {
            CloudError::BadNumber {
                line: 8,
                point: 2,
                column: 2,
                field,
                token,
                expected: "a float32",
                ..
            } => assert_eq!((field.as_str(), token.as_str()), ("y", "abc")),
            other => panic!("{other:?}"),
        }
        let msg = e.to_string();
        assert!(
            msg.contains("bad.pcd: line 8") && msg.contains("\"abc\""),
            "{msg}"
        );

        match err(format!("{head}1 2 3\n4 5\n7 8 9\n").as_bytes()) {
            CloudError::ValueCount {
                line: 7,
                point: 1,
                expected: 3,
                found: 2,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
        match err(format!("{head}1 2 3 4\n").as_bytes()) {
            CloudError::ValueCount {
                line: 6,
                expected: 3,
                found: 4,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
        // A u8 field holding 256.
        let head = "FIELDS x y z ring\nSIZE 4 4 4 1\nTYPE F F F U\nPOINTS 1\nDATA ascii\n";
        match err(format!("{head}1 2 3 256\n").as_bytes()) {
            CloudError::BadNumber {
                line: 6,
                column: 4,
                expected: "a uint8",
                ..
            } => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn bad_magic_and_garbled_headers() {
        match err(b"ply\nformat ascii 1.0\n") {
            CloudError::BadMagic { line: 1, found, .. } => assert_eq!(found, "ply"),
            other => panic!("{other:?}"),
        }
        match err(&[0xFF, 0xD8, 0xFF, 0xE0, 0, 0x10]) {
            CloudError::BadMagic { line: 1, .. } => {}
            other => panic!("{other:?}"),
        }
        let base = XYZ_BINARY.to_string();
        let cases: [(String, usize, &str); 8] = [
            (base.replace("DATA binary", "DATA zip"), 8, "DATA ascii"),
            (
                base.replace("TYPE F F F", "TYPE F F F F"),
                4,
                "3 TYPE values",
            ),
            (
                base.replace("SIZE 4 4 4", "SIZE 4 2 4"),
                4,
                "SIZE 4 or 8 for TYPE F (field `y`)",
            ),
            (base.replace("SIZE 4 4 4", "SIZE 4 4 x"), 3, "SIZE values"),
            (base.replace("WIDTH 3", "WIDTH three"), 5, "WIDTH as one"),
            (
                base.replace("TYPE F F F", "TYPE F F F\nCOUNT 1 1 18446744073709551615"),
                5,
                "COUNT values from 1",
            ),
            (
                base.replace("HEIGHT 1", "HEIGHT 1\nWIDTH 3"),
                7,
                "one WIDTH line (the first is line 5)",
            ),
            (
                base.replace("HEIGHT 1", "HEIGHT 1\nCOLOUR 3"),
                7,
                "a PCD header keyword",
            ),
        ];
        for (text, want_line, want) in cases {
            match err(&with_data(&text, &[0u8; 36])) {
                CloudError::Header { line, expected, .. } => {
                    assert_eq!(line, want_line, "{text}");
                    assert!(expected.contains(want), "{expected} / {want}");
                }
                other => panic!("{text}: {other:?}"),
            }
        }
        match err(base.replace("POINTS 3\n", "").as_bytes()) {
            CloudError::MissingHeaderLine {
                keyword: "POINTS", ..
            } => {}
            other => panic!("{other:?}"),
        }
        match err(base.replace("DATA binary\n", "").as_bytes()) {
            CloudError::MissingHeaderLine {
                keyword: "DATA",
                line: 7,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
        match err(&with_data(
            &base.replace("FIELDS x y z", "FIELDS x y q"),
            &[0; 36],
        )) {
            CloudError::MissingField { field: "z", .. } => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn corrupt_compressed_data_is_reported() {
        let h = XYZ_COMPRESSED_HEADER;
        let lzf = |e: CloudError| match e {
            CloudError::Lzf { offset, source, .. } => (offset as usize - h.len() - 8, source),
            other => panic!("{other:?}"),
        };
        // A back reference before the start: copy 3 bytes from 1 back with nothing written.
        let (at, e) = lzf(err(&compressed_file(h, &[0x20, 0x00], 24)));
        assert_eq!(at, 0);
        assert_eq!(
            e,
            LzfError::BackrefBeforeStart {
                at: 0,
                distance: 1,
                produced: 0
            }
        );
        // Output overflow: 24 literal bytes then 3 more.
        let mut s = vec![23u8];
        s.extend(soa_2_points());
        s.extend([0x20, 0x00]);
        let (at, e) = lzf(err(&compressed_file(h, &s, 24)));
        assert_eq!(
            (at, e),
            (
                25,
                LzfError::OutputOverflow {
                    at: 25,
                    would_be: 27,
                    expected: 24
                }
            )
        );
        // Too short: 8 literal bytes only.
        let (_, e) = lzf(err(&compressed_file(h, &[7, 1, 2, 3, 4, 5, 6, 7, 8], 24)));
        assert_eq!(
            e,
            LzfError::SizeMismatch {
                expected: 24,
                found: 8
            }
        );
        // A literal run cut off by the end of the block.
        let (at, e) = lzf(err(&compressed_file(h, &[23, 1, 2, 3], 24)));
        assert_eq!(
            (at, e),
            (
                0,
                LzfError::InputTruncated {
                    at: 0,
                    needed: 24,
                    available: 3
                }
            )
        );
        // A header uncompressed size that disagrees with POINTS.
        match err(&compressed_file(h, &[0], 4_000_000_000)) {
            CloudError::HeaderTooLarge {
                claimed: 4_000_000_000,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
        match err(&compressed_file(h, &[0], 200_000_000)) {
            CloudError::UncompressedSize {
                expected: 24,
                found: 200_000_000,
                points: 2,
                point_bytes: 12,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
        // A compressed size beyond the end of the file.
        let mut f = compressed_file(h, &[0; 10], 24);
        let n = f.len();
        f.truncate(n - 5);
        match err(&f) {
            CloudError::Truncated {
                expected_bytes: 10,
                available_bytes: 5,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn lzf_round_trips_awkward_inputs() {
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut rand = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let random: Vec<u8> = (0..20_000).map(|_| rand() as u8).collect();
        let mut far = random[..9000].to_vec();
        far.extend_from_slice(&random[..9000]); // repeats 9000 back: beyond the 8192 window
        let mut near = random[..5000].to_vec();
        near.extend_from_slice(&random[..5000]); // repeats 5000 back: inside it
        let inputs: Vec<Vec<u8>> = vec![
            vec![],
            vec![7],
            vec![7, 7],
            vec![7, 7, 7],
            vec![0; 1000], // long overlapping runs
            (0..1000u32).flat_map(|i| (i % 7).to_le_bytes()).collect(), // short periods
            random.clone(), // incompressible
            far,
            near.clone(),
            random[..33].to_vec(), // a literal run just over 32
        ];
        for (k, input) in inputs.iter().enumerate() {
            let packed = lzf_compress(input);
            assert_eq!(
                &lzf_decompress(&packed, input.len()).unwrap(),
                input,
                "input {k}"
            );
            // Incompressible data costs about one control byte per 32 literals.
            assert!(
                packed.len() <= input.len() + input.len() / 16 + 1,
                "input {k}"
            );
        }
        assert!(lzf_compress(&vec![0; 1000]).len() < 20);
        assert!(lzf_compress(&near).len() < 5000 * 33 / 32 + 100);
    }

    #[test]
    fn lzf_decodes_what_liblzf_emits() {
        // "abcabcabcabc" as liblzf writes it: literal "abc", then copy 9 from 3 back
        // (len 9 → 9 - 2 = 7 → extended: 0xE0, 0, offset 2).
        let stream = [2, b'a', b'b', b'c', 0xE0, 0, 2];
        assert_eq!(lzf_decompress(&stream, 12).unwrap(), b"abcabcabcabc");
        // A distance above 255 uses the control byte's low bits: 300 back → 299 = 0x12B.
        let mut data: Vec<u8> = (0..300u32).map(|i| (i * 7 % 251) as u8).collect();
        let mut stream = Vec::new();
        for chunk in data.chunks(32) {
            stream.push(chunk.len() as u8 - 1);
            stream.extend_from_slice(chunk);
        }
        stream.extend([((4 - 2) << 5) | 0x01, 0x2B]);
        data.extend_from_within(0..4);
        assert_eq!(lzf_decompress(&stream, 304).unwrap(), data);
    }
}
