//! PLY files (Stanford polygon format) holding point clouds.
//!
//! For: reading the `vertex` element of PLY files that CloudCompare, Open3D, PCL and MeshLab
//! write, in `ascii 1.0`, `binary_little_endian 1.0` and `binary_big_endian 1.0`, and writing
//! clouds they read. Not for: meshes; `face` and other elements are skipped, never returned.
//! Conventions: see the [parent module](super).
//!
//! # Header
//!
//! `ply`, then `format`, `comment`, `obj_info`, `element NAME COUNT` and `property` lines up to
//! `end_header`. Property types are `char uchar short ushort int uint float double` and their
//! aliases `int8 uint8 int16 uint16 int32 uint32 float32 float64` (plus `int64`/`uint64`,
//! which some writers use). List properties (`property list uchar int vertex_indices`) need an
//! integer length type.
//!
//! # Elements
//!
//! Elements before `vertex` are skipped: in ASCII one non-blank line per record, in binary by
//! walking their records (lists by their length prefix). Elements after `vertex` are not read
//! at all, so a face list there cannot make a cloud unreadable. A list property inside
//! `vertex` is skipped in ASCII but refused in binary (records would no longer have one size).
//!
//! # Properties
//!
//! As for PCD (see [`super::pcd`]: x/y/z, intensity, time, ring, `rgb`/`rgba`, label, with
//! the same names and the same "float = seconds, integer = nanoseconds" time rule), plus
//! `red`/`green`/`blue` (used when all three exist): integer channels are 0–255 (clamped),
//! float channels 0–1 (scaled by 255).
//!
//! # Writing
//!
//! `x y z` float (rounded to f32) and, as present, `intensity` float, `time` double
//! (seconds), `ring` ushort, `red green blue` uchar, `label` uchar (or another name, see
//! [`WriteOptions`]); one `vertex` element.
//! PCL 1.13's `pcl_ply2pcd` was checked by hand to read all three encodings to identical
//! values, and this reader reads `pcl_pcd2ply` output (which adds a `camera` element).

use std::path::Path;

use super::{
    AsciiField, CloudError, Column, Lines, PointCloud, Scalar, WriteOptions, decode_ascii,
    decode_columns, map_fields, read_file, write_file, write_float, write_float32,
};

/// How PLY data is stored after the header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyEncoding {
    Ascii,
    BinaryLittleEndian,
    BinaryBigEndian,
}

/// Reads a PLY file; see [`parse_ply`].
pub fn read_ply(path: &Path) -> Result<PointCloud, CloudError> {
    let bytes = read_file(path)?;
    parse_ply(&bytes, &path.display().to_string())
}

/// Parses PLY bytes; `name` (usually the path) is used in error messages. Returns the
/// `vertex` element as a cloud, in file order, NaN points included.
pub fn parse_ply(bytes: &[u8], name: &str) -> Result<PointCloud, CloudError> {
    let h = parse_header(bytes, name)?;
    let Some(vi) = h.elements.iter().position(|e| e.name == "vertex") else {
        return Err(CloudError::MissingHeaderLine {
            file: name.to_string(),
            line: h.end_line,
            keyword: "element vertex",
        });
    };
    let vertex = &h.elements[vi];
    if vertex.count > super::pcd::MAX_CLOUD_POINTS {
        return Err(CloudError::HeaderTooLarge {
            file: name.to_string(),
            what: "vertices",
            claimed: vertex.count,
            limit: super::pcd::MAX_CLOUD_POINTS,
        });
    }
    let targets = map_fields(
        name,
        vertex
            .props
            .iter()
            .map(|p| (p.name.as_str(), matches!(p.kind, Kind::Scalar(_)))),
    )?;
    match h.encoding {
        PlyEncoding::Ascii => {
            let mut lines = Lines::new(bytes, h.data_offset, h.end_line);
            for e in &h.elements[..vi] {
                if e.props.is_empty() {
                    continue;
                }
                for r in 0..e.count {
                    if lines.next_nonblank().is_none() {
                        return Err(CloudError::TooFewRecords {
                            file: name.to_string(),
                            line: lines.line,
                            what: format!("records of element `{}`", e.name),
                            expected: e.count,
                            found: r,
                        });
                    }
                }
            }
            let fields: Vec<AsciiField> = vertex
                .props
                .iter()
                .map(|p| match p.kind {
                    Kind::Scalar(scalar) => AsciiField::Fixed {
                        name: p.name.clone(),
                        scalar,
                        count: 1,
                    },
                    Kind::List { len, .. } => AsciiField::List {
                        name: p.name.clone(),
                        len_scalar: len,
                    },
                })
                .collect();
            decode_ascii(
                name,
                &mut lines,
                vertex.count,
                &fields,
                &targets,
                "vertices",
            )
        }
        PlyEncoding::BinaryLittleEndian | PlyEncoding::BinaryBigEndian => {
            let be = h.encoding == PlyEncoding::BinaryBigEndian;
            let mut pos = h.data_offset;
            for e in &h.elements[..vi] {
                pos = skip_binary(bytes, pos, e, be, name)?;
            }
            let mut cols = Vec::new();
            let mut offset = 0usize;
            for (i, p) in vertex.props.iter().enumerate() {
                let Kind::Scalar(scalar) = p.kind else {
                    return Err(CloudError::Header {
                        file: name.to_string(),
                        line: p.line,
                        expected: "scalar vertex properties (a list in `vertex` is read from ascii PLY only)".into(),
                        found: p.text.clone(),
                    });
                };
                if let Some(&(target, _)) = targets.iter().find(|&&(_, fi)| fi == i) {
                    cols.push(Column {
                        target,
                        scalar,
                        base: offset,
                        stride: 0,
                    });
                }
                offset += scalar.size();
            }
            let stride = offset;
            for c in &mut cols {
                c.stride = stride;
            }
            let available = (bytes.len() - pos) as u64;
            let needed = vertex.count.saturating_mul(stride as u64);
            let truncated = || CloudError::Truncated {
                file: name.to_string(),
                offset: pos as u64,
                what: format!("{} vertices of {stride} bytes", vertex.count),
                expected_bytes: needed,
                available_bytes: available,
            };
            if needed > available {
                return Err(truncated());
            }
            decode_columns(&bytes[pos..], vertex.count as usize, &cols, be).ok_or_else(truncated)
        }
    }
}

/// Writes `cloud` as a PLY file; see [`encode_ply`].
pub fn write_ply(path: &Path, cloud: &PointCloud, encoding: PlyEncoding) -> Result<(), CloudError> {
    write_ply_with(path, cloud, encoding, &WriteOptions::default())
}

/// Writes `cloud` as a PLY file with `options`; see [`encode_ply_with`].
pub fn write_ply_with(
    path: &Path,
    cloud: &PointCloud,
    encoding: PlyEncoding,
    options: &WriteOptions<'_>,
) -> Result<(), CloudError> {
    let bytes = encode_ply_with(cloud, encoding, options)?;
    write_file(path, &bytes)
}

/// Encodes `cloud` as PLY (properties as in the module docs).
///
/// Returns a `Result` because a cloud whose optional fields do not have one value per point
/// ([`PointCloud::check`]) is refused rather than written inconsistent.
pub fn encode_ply(cloud: &PointCloud, encoding: PlyEncoding) -> Result<Vec<u8>, CloudError> {
    encode_ply_with(cloud, encoding, &WriteOptions::default())
}

/// As [`encode_ply`], with the label property named by `options`.
///
/// # Panics
/// If `options.label_name` is not a usable name (see [`WriteOptions::label_name`]).
pub fn encode_ply_with(
    cloud: &PointCloud,
    encoding: PlyEncoding,
    options: &WriteOptions<'_>,
) -> Result<Vec<u8>, CloudError> {
    options.check();
    cloud.check()?;
    let mut props: Vec<(&str, &str)> = vec![("float", "x"), ("float", "y"), ("float", "z")];
    if cloud.intensity.is_some() {
        props.push(("float", "intensity"));
    }
    if cloud.time.is_some() {
        props.push(("double", "time"));
    }
    if cloud.ring.is_some() {
        props.push(("ushort", "ring"));
    }
    if cloud.rgb.is_some() {
        props.extend([("uchar", "red"), ("uchar", "green"), ("uchar", "blue")]);
    }
    if cloud.label.is_some() {
        props.push(("uchar", options.label_name));
    }
    let format = match encoding {
        PlyEncoding::Ascii => "ascii",
        PlyEncoding::BinaryLittleEndian => "binary_little_endian",
        PlyEncoding::BinaryBigEndian => "binary_big_endian",
    };
    let n = cloud.len();
    let mut header =
        format!("ply\nformat {format} 1.0\ncomment written by lidarcam\nelement vertex {n}\n");
    for (ty, name) in &props {
        header.push_str(&format!("property {ty} {name}\n"));
    }
    header.push_str("end_header\n");
    let mut out = Vec::with_capacity(header.len() + n * 32);
    out.extend_from_slice(header.as_bytes());

    let intensity = cloud.intensity.as_deref().unwrap_or(&[]);
    let time = cloud.time.as_deref().unwrap_or(&[]);
    let ring = cloud.ring.as_deref().unwrap_or(&[]);
    let rgb = cloud.rgb.as_deref().unwrap_or(&[]);
    let label = cloud.label.as_deref().unwrap_or(&[]);
    // `check` passed, so each present field has index `i`; absent ones are empty and skipped.
    match encoding {
        PlyEncoding::Ascii => {
            use std::io::Write;
            for (i, p) in cloud.points.iter().enumerate() {
                write_float32(&mut out, p.x as f32);
                out.push(b' ');
                write_float32(&mut out, p.y as f32);
                out.push(b' ');
                write_float32(&mut out, p.z as f32);
                if let Some(v) = intensity.get(i) {
                    out.push(b' ');
                    write_float32(&mut out, *v);
                }
                if let Some(v) = time.get(i) {
                    out.push(b' ');
                    write_float(&mut out, *v);
                }
                // Writing into a Vec cannot fail.
                if let Some(v) = ring.get(i) {
                    let _ = write!(out, " {v}");
                }
                if let Some([r, g, b]) = rgb.get(i) {
                    let _ = write!(out, " {r} {g} {b}");
                }
                if let Some(v) = label.get(i) {
                    let _ = write!(out, " {v}");
                }
                out.push(b'\n');
            }
        }
        PlyEncoding::BinaryLittleEndian | PlyEncoding::BinaryBigEndian => {
            let be = encoding == PlyEncoding::BinaryBigEndian;
            macro_rules! put {
                ($v:expr) => {
                    if be {
                        out.extend_from_slice(&$v.to_be_bytes())
                    } else {
                        out.extend_from_slice(&$v.to_le_bytes())
                    }
                };
            }
            for (i, p) in cloud.points.iter().enumerate() {
                put!(p.x as f32);
                put!(p.y as f32);
                put!(p.z as f32);
                if let Some(v) = intensity.get(i) {
                    put!(*v);
                }
                if let Some(v) = time.get(i) {
                    put!(*v);
                }
                if let Some(v) = ring.get(i) {
                    put!(*v);
                }
                if let Some(c) = rgb.get(i) {
                    out.extend_from_slice(c);
                }
                if let Some(v) = label.get(i) {
                    out.push(*v);
                }
            }
        }
    }
    Ok(out)
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    Scalar(Scalar),
    List { len: Scalar, item: Scalar },
}

#[derive(Debug)]
struct Property {
    name: String,
    kind: Kind,
    /// Header line, and its text, for errors.
    line: usize,
    text: String,
}

#[derive(Debug)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Property>,
}

#[derive(Debug)]
struct Header {
    encoding: PlyEncoding,
    elements: Vec<Element>,
    data_offset: usize,
    /// Line number of `end_header`.
    end_line: usize,
}

fn scalar_named(s: &str) -> Option<Scalar> {
    Some(match s {
        "char" | "int8" => Scalar::I8,
        "uchar" | "uint8" => Scalar::U8,
        "short" | "int16" => Scalar::I16,
        "ushort" | "uint16" => Scalar::U16,
        "int" | "int32" => Scalar::I32,
        "uint" | "uint32" => Scalar::U32,
        "int64" => Scalar::I64,
        "uint64" => Scalar::U64,
        "float" | "float32" => Scalar::F32,
        "double" | "float64" => Scalar::F64,
        _ => return None,
    })
}

fn parse_header(bytes: &[u8], file: &str) -> Result<Header, CloudError> {
    let err = |line: usize, expected: &str, found: &str| CloudError::Header {
        file: file.to_string(),
        line,
        expected: expected.to_string(),
        found: found.to_string(),
    };
    let mut pos = 0usize;
    let mut line = 0usize;
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        if pos >= bytes.len() {
            return Err(CloudError::MissingHeaderLine {
                file: file.to_string(),
                line,
                keyword: "end_header",
            });
        }
        let rest = &bytes[pos..];
        let len = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
        pos += (len + 1).min(rest.len());
        line += 1;
        let raw = &rest[..len];
        let text = std::str::from_utf8(raw).map(str::trim);
        if line == 1 {
            if text != Ok("ply") {
                let s = String::from_utf8_lossy(&raw[..raw.len().min(60)]).into_owned();
                return Err(CloudError::BadMagic {
                    file: file.to_string(),
                    line: 1,
                    expected: "`ply`",
                    found: s,
                });
            }
            continue;
        }
        let Ok(text) = text else {
            let s = String::from_utf8_lossy(&raw[..raw.len().min(60)]).into_owned();
            return Err(err(line, "a text header line", &s));
        };
        let toks: Vec<&str> = text.split_ascii_whitespace().collect();
        match toks.as_slice() {
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, v] if *v == "1.0" || *v == "1" => {
                if encoding.is_some() {
                    return Err(err(line, "one format line", text));
                }
                encoding = Some(match *f {
                    "ascii" => PlyEncoding::Ascii,
                    "binary_little_endian" => PlyEncoding::BinaryLittleEndian,
                    "binary_big_endian" => PlyEncoding::BinaryBigEndian,
                    _ => {
                        return Err(err(
                            line,
                            "format ascii, binary_little_endian or binary_big_endian",
                            text,
                        ));
                    }
                });
            }
            ["format", ..] => {
                return Err(err(
                    line,
                    "format ascii|binary_little_endian|binary_big_endian 1.0",
                    text,
                ));
            }
            ["element", name, count] => {
                let count = count
                    .parse::<u64>()
                    .map_err(|_| err(line, "element NAME COUNT with an integer COUNT", text))?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            ["property", rest @ ..] => {
                let Some(element) = elements.last_mut() else {
                    return Err(err(line, "an element line before its properties", text));
                };
                let kind = match rest {
                    [ty, _] => scalar_named(ty).map(Kind::Scalar),
                    ["list", len, item, _] => match (scalar_named(len), scalar_named(item)) {
                        (Some(len), Some(item)) if !len.is_float() => {
                            Some(Kind::List { len, item })
                        }
                        _ => None,
                    },
                    _ => None,
                };
                let Some(kind) = kind else {
                    return Err(err(
                        line,
                        "property TYPE NAME or property list INTEGER_TYPE TYPE NAME, with PLY types (char, uchar, short, ushort, int, uint, float, double or int8 … float64)",
                        text,
                    ));
                };
                element.props.push(Property {
                    name: rest[rest.len() - 1].to_string(),
                    kind,
                    line,
                    text: text.to_string(),
                });
            }
            ["end_header"] => break,
            _ => {
                return Err(err(
                    line,
                    "a PLY header line (format, comment, obj_info, element, property, end_header)",
                    text,
                ));
            }
        }
    }
    let Some(encoding) = encoding else {
        return Err(CloudError::MissingHeaderLine {
            file: file.to_string(),
            line,
            keyword: "format",
        });
    };
    Ok(Header {
        encoding,
        elements,
        data_offset: pos,
        end_line: line,
    })
}

/// Walks past the binary records of element `e` starting at `pos`; returns the end.
fn skip_binary(
    bytes: &[u8],
    mut pos: usize,
    e: &Element,
    be: bool,
    file: &str,
) -> Result<usize, CloudError> {
    let truncated = |pos: usize, record: u64, needed: u64| CloudError::Truncated {
        file: file.to_string(),
        offset: pos as u64,
        what: format!("record {record} of element `{}`", e.name),
        expected_bytes: needed,
        available_bytes: (bytes.len() - pos) as u64,
    };
    // Records of scalars only have one size: skip them all at once.
    if e.props.iter().all(|p| matches!(p.kind, Kind::Scalar(_))) {
        let size: u64 = e
            .props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => s.size() as u64,
                Kind::List { .. } => 0,
            })
            .sum();
        let needed = e.count.saturating_mul(size);
        if needed > (bytes.len() - pos) as u64 {
            return Err(CloudError::Truncated {
                file: file.to_string(),
                offset: pos as u64,
                what: format!(
                    "{} records of element `{}` of {size} bytes",
                    e.count, e.name
                ),
                expected_bytes: needed,
                available_bytes: (bytes.len() - pos) as u64,
            });
        }
        return Ok(pos + needed as usize);
    }
    // Each record holds at least one list length (≥ 1 byte), so this loop ends by the end of
    // the data whatever `count` claims.
    for r in 0..e.count {
        for p in &e.props {
            match p.kind {
                Kind::Scalar(s) => {
                    if bytes.len() - pos < s.size() {
                        return Err(truncated(pos, r, s.size() as u64));
                    }
                    pos += s.size();
                }
                Kind::List { len, item } => {
                    if bytes.len() - pos < len.size() {
                        return Err(truncated(pos, r, len.size() as u64));
                    }
                    let k = match len.read(&bytes[pos..], be) {
                        super::Value::U(k) => k,
                        super::Value::I(k) if k >= 0 => k as u64,
                        other => {
                            return Err(CloudError::BadRecord {
                                file: file.to_string(),
                                offset: pos as u64,
                                element: e.name.clone(),
                                record: r,
                                reason: format!(
                                    "list `{}` has length {:?}, expected a non-negative integer",
                                    p.name,
                                    other.as_f64()
                                ),
                            });
                        }
                    };
                    pos += len.size();
                    let needed = k.saturating_mul(item.size() as u64);
                    if needed > (bytes.len() - pos) as u64 {
                        return Err(truncated(pos, r, needed));
                    }
                    pos += needed as usize;
                }
            }
        }
    }
    Ok(pos)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn ascii_with_comments_colours_and_faces_after_vertices() {
        let text = "\
ply
format ascii 1.0
comment made by hand
obj_info sensor: none
element vertex 3
property float x
property float y
property float z
property float intensity
property uchar red
property uchar green
property uchar blue
element face 2
property list uchar int vertex_indices
end_header
0 0 0 1.5 255 0 0
1 0.5 -2 2.5 0 128 0
-1e-3 3 4 0 10 20 30
3 0 1 2
3 2 1 0
";
        let c = parse_ply(text.as_bytes(), "a.ply").unwrap();
        assert_eq!(
            c.points,
            vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(1.0, 0.5, -2.0),
                // A float property is read as f32, as a binary file would hold it.
                Point3::new(-1e-3f32 as f64, 3.0, 4.0)
            ]
        );
        assert_eq!(c.intensity, Some(vec![1.5, 2.5, 0.0]));
        assert_eq!(c.rgb, Some(vec![[255, 0, 0], [0, 128, 0], [10, 20, 30]]));
        assert_eq!((c.time, c.ring, c.label), (None, None, None));
    }

    #[test]
    fn ascii_skips_elements_before_vertex_and_lists_inside_it() {
        let text = "\
ply
format ascii 1.0
element camera 2
property float fx
property list uchar float k
element vertex 2
property double x
property list uchar int neighbours
property double y
property double z
property uint8 label
end_header
500 2 0.1 0.2
600 0

1 3 7 8 9 2 3 4
5 0 6 7 1
";
        let c = parse_ply(text.as_bytes(), "cam.ply").unwrap();
        assert_eq!(
            c.points,
            vec![Point3::new(1.0, 2.0, 3.0), Point3::new(5.0, 6.0, 7.0)]
        );
        assert_eq!(c.label, Some(vec![4, 1]));
    }

    /// The binary little-endian test file: 2 vertices (x y z float32, uchar colours, a skipped
    /// `confidence` short), then a face element.
    fn binary_le_colours() -> Vec<u8> {
        let mut b = b"\
ply
format binary_little_endian 1.0
comment colours as uchar
element vertex 2
property float32 x
property float32 y
property float32 z
property uchar red
property uint8 green
property uchar blue
property short confidence
element face 1
property list uchar int vertex_indices
end_header
"
        .to_vec();
        for (p, rgb, conf) in [
            ([1.0f32, 2.0, 3.0], [255u8, 128, 0], -5i16),
            ([-0.5, 0.25, 8.0], [1, 2, 3], 7),
        ] {
            for v in p {
                b.extend(v.to_le_bytes());
            }
            b.extend(rgb);
            b.extend(conf.to_le_bytes());
        }
        // The face: 3 indices.
        b.push(3);
        for i in [0i32, 1, 0] {
            b.extend(i.to_le_bytes());
        }
        b
    }

    #[test]
    fn binary_le_with_uchar_colours() {
        let c = parse_ply(&binary_le_colours(), "le.ply").unwrap();
        assert_eq!(
            c.points,
            vec![Point3::new(1.0, 2.0, 3.0), Point3::new(-0.5, 0.25, 8.0)]
        );
        assert_eq!(c.rgb, Some(vec![[255, 128, 0], [1, 2, 3]]));
        assert_eq!(c.intensity, None);
    }

    #[test]
    fn binary_be_skips_an_element_with_lists_before_vertex() {
        let mut b = b"\
ply
format binary_big_endian 1.0
element meta 2
property uchar kind
property list ushort int values
element vertex 1
property double x
property double y
property double z
property ushort ring
property double timestamp
property float diffuse_red
end_header
"
        .to_vec();
        // meta record 0: kind 1, 2 values; record 1: kind 2, 0 values.
        b.push(1);
        b.extend(2u16.to_be_bytes());
        b.extend(10i32.to_be_bytes());
        b.extend(20i32.to_be_bytes());
        b.push(2);
        b.extend(0u16.to_be_bytes());
        for v in [0.1f64, -0.2, 1e3] {
            b.extend(v.to_be_bytes());
        }
        b.extend(513u16.to_be_bytes());
        b.extend(1_700_000_000.25f64.to_be_bytes());
        b.extend(0.5f32.to_be_bytes());
        let c = parse_ply(&b, "be.ply").unwrap();
        // Doubles are kept at full precision when read.
        assert_eq!(c.points, vec![Point3::new(0.1, -0.2, 1e3)]);
        assert_eq!(c.ring, Some(vec![513]));
        assert_eq!(c.time, Some(vec![1_700_000_000.25]));
        assert_eq!(c.rgb, None, "diffuse_red alone is not a colour");
    }

    #[test]
    fn float_colours_are_scaled_from_unit_range() {
        let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nproperty float red\nproperty float green\nproperty float blue\nend_header\n0 0 0 1 0.5 0\n";
        let c = parse_ply(text.as_bytes(), "f.ply").unwrap();
        assert_eq!(c.rgb, Some(vec![[255, 128, 0]]));
    }

    fn full_cloud() -> PointCloud {
        PointCloud {
            points: vec![
                Point3::new(1.5, -2.0, 0.25),
                Point3::new(f64::NAN, f64::NAN, f64::NAN),
                Point3::new(100.0, 0.0, -7.75),
            ],
            intensity: Some(vec![0.0, 1.0, 65535.0]),
            time: Some(vec![1_700_000_000.000_001, 0.1, -0.5]),
            ring: Some(vec![0, 7, 65535]),
            rgb: Some(vec![[0, 0, 0], [255, 255, 255], [1, 2, 3]]),
            label: Some(vec![0, 1, 255]),
        }
    }

    #[test]
    fn round_trips_every_encoding_with_all_fields() {
        let c = full_cloud();
        for enc in [
            PlyEncoding::Ascii,
            PlyEncoding::BinaryLittleEndian,
            PlyEncoding::BinaryBigEndian,
        ] {
            let back = parse_ply(&encode_ply(&c, enc).unwrap(), "rt.ply").unwrap();
            assert_eq!(back.points[0], c.points[0], "{enc:?}");
            assert!(back.points[1].x.is_nan(), "{enc:?}");
            assert_eq!(back.points[2], c.points[2], "{enc:?}");
            assert_eq!(
                (
                    &back.intensity,
                    &back.time,
                    &back.ring,
                    &back.rgb,
                    &back.label
                ),
                (&c.intensity, &c.time, &c.ring, &c.rgb, &c.label),
                "{enc:?}"
            );
        }
        let bare = PointCloud::from_points(vec![Point3::new(1.0, 2.0, 3.0)]);
        let bytes = encode_ply(&bare, PlyEncoding::Ascii).unwrap();
        assert_eq!(
            String::from_utf8(bytes).unwrap(),
            "ply\nformat ascii 1.0\ncomment written by lidarcam\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n"
        );
        let bytes = encode_ply(&bare, PlyEncoding::BinaryBigEndian).unwrap();
        assert_eq!(
            &bytes[bytes.len() - 12..bytes.len() - 8],
            &1.0f32.to_be_bytes()
        );
    }

    fn err(bytes: &[u8]) -> CloudError {
        parse_ply(bytes, "bad.ply").unwrap_err()
    }

    #[test]
    fn malformed_headers() {
        match err(b"# .PCD v0.7\nVERSION 0.7\n") {
            CloudError::BadMagic { line: 1, found, .. } => assert_eq!(found, "# .PCD v0.7"),
            other => panic!("{other:?}"),
        }
        let cases: [(&str, usize, &str); 5] = [
            (
                "ply\nformat binary_middle_endian 1.0\nend_header\n",
                2,
                "format ascii, binary_little_endian",
            ),
            ("ply\nformat ascii 2.0\nend_header\n", 2, "format ascii|"),
            (
                "ply\nformat ascii 1.0\nproperty float x\nend_header\n",
                3,
                "an element line",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex 1\nproperty real x\nend_header\n",
                4,
                "property TYPE NAME",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex 1\nproperty list float int x\nend_header\n",
                4,
                "INTEGER_TYPE",
            ),
        ];
        for (text, want_line, want) in cases {
            match err(text.as_bytes()) {
                CloudError::Header { line, expected, .. } => {
                    assert_eq!(line, want_line, "{text}");
                    assert!(expected.contains(want), "{expected}");
                }
                other => panic!("{text}: {other:?}"),
            }
        }
        match err(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n") {
            CloudError::MissingHeaderLine {
                keyword: "end_header",
                line: 4,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
        match err(b"ply\nformat ascii 1.0\nelement face 0\nend_header\n") {
            CloudError::MissingHeaderLine {
                keyword: "element vertex",
                ..
            } => {}
            other => panic!("{other:?}"),
        }
        match err(b"ply\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n") {
            CloudError::MissingHeaderLine { keyword: "format", .. } => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn truncated_and_lying_data() {
        let full = binary_le_colours();
        let data_at = full.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        // Cut inside the second vertex (records are 17 bytes).
        match err(&full[..data_at + 20]) {
            CloudError::Truncated {
                offset,
                expected_bytes: 34,
                available_bytes: 20,
                what,
                ..
            } => {
                assert_eq!(offset as usize, data_at);
                assert_eq!(what, "2 vertices of 17 bytes");
            }
            other => panic!("{other:?}"),
        }
        // A vertex count the data cannot hold: the face bytes are not enough for a third.
        let mut lying = full.clone();
        let at = lying
            .windows(16)
            .position(|w| w == b"element vertex 2")
            .unwrap();
        lying[at + 15] = b'3';
        match err(&lying) {
            // 47 bytes left: two vertices and the 13-byte face.
            CloudError::Truncated {
                expected_bytes: 51,
                available_bytes: 47,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
        let text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 5 6\n";
        match err(text.as_bytes()) {
            CloudError::TooFewRecords {
                expected: 3,
                found: 2,
                line: 9,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
        let text = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 5 six\n";
        match err(text.as_bytes()) {
            CloudError::BadNumber {
                line: 9,
                point: 1,
                column: 3,
                token,
                ..
            } => assert_eq!(token, "six"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn binary_lists_refused_in_vertex_and_walked_before_it() {
        let text = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nproperty list uchar int n\nend_header\n";
        match err(text) {
            CloudError::Header { line: 7, .. } => {}
            other => panic!("{other:?}"),
        }
        // A negative list length in an element before vertex.
        let mut b = b"ply\nformat binary_little_endian 1.0\nelement meta 1\nproperty list char int v\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
        let at = b.len();
        b.push(0xFF); // -1 as char
        match err(&b) {
            CloudError::BadRecord {
                offset,
                record: 0,
                element,
                ..
            } => {
                assert_eq!((offset as usize, element.as_str()), (at, "meta"));
            }
            other => panic!("{other:?}"),
        }
        // A list length that runs past the end.
        b.pop();
        b.push(100);
        b.extend([0u8; 8]);
        match err(&b) {
            CloudError::Truncated {
                expected_bytes: 400,
                available_bytes: 8,
                ..
            } => {}
            other => panic!("{other:?}"),
        }
        // A huge claimed count of pre-vertex records is bounded by the bytes present.
        let mut b = b"ply\nformat binary_little_endian 1.0\nelement meta 18446744073709551615\nproperty list uchar int v\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
        b.extend([0u8; 1000]);
        match err(&b) {
            CloudError::Truncated { offset, .. } => assert_eq!(offset as usize, b.len()),
            other => panic!("{other:?}"),
        }
    }
}
