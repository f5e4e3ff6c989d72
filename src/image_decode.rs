//! Decoding camera images into RGB: image files (JPEG, baseline or progressive, and PNG) and
//! the frames of ROS logs (`sensor_msgs/CompressedImage` in JPEG or PNG, raw
//! `sensor_msgs/Image` in the encodings cameras publish). Every command that reads an image
//! goes through here, so a format works everywhere or nowhere.
//!
//! JPEG and PNG are decoded by the `image` crate (its `jpeg` feature is zune-jpeg, pure Rust);
//! a grey consumer (the checkerboard of `calibrate intrinsics`) asks [`decode_bytes_grey`],
//! which has zune-jpeg keep only a JPEG's luma: no chroma IDCT, upsampling or colour
//! conversion (README "JPEG decoding" has what that saves). The raw encodings are pixel
//! shuffles too small for a crate, written here with the conversions `cv_bridge` applies to
//! them, so a log looks the same here as in ROS tools.

use std::io::Cursor;
use std::path::{Path, PathBuf};

use image::{DynamicImage, GrayImage, ImageFormat, ImageReader, RgbImage};
use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;

use crate::log::msgs::{CompressedImageMsg, ImageMsg};

/// Why an image could not be decoded. [`ImageDecodeError::reason`] names the kind, for counts.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImageDecodeError {
    #[error(
        "CompressedImage format `{0}` is not supported (jpeg and png are, also as image_transport's \"<encoding>; jpeg compressed <encoding>\")"
    )]
    UnsupportedFormat(String),
    #[error("image encoding `{0}` is not supported ({SUPPORTED_ENCODINGS} are)")]
    UnsupportedEncoding(String),
    #[error("{what} is neither JPEG nor PNG: its first bytes are {head}")]
    NotAnImage { what: String, head: String },
    #[error("corrupt {format}: {message}")]
    Corrupt {
        format: &'static str,
        message: String,
    },
    #[error(
        "{width}x{height} {encoding} image with row step {step} needs {needed} bytes, the message has {found}"
    )]
    ShortData {
        width: u32,
        height: u32,
        encoding: String,
        step: u32,
        needed: usize,
        found: usize,
    },
    #[error("{0}")]
    BadGeometry(String),
    #[error(
        "the image declares {width}x{height} pixels, more than the decoding limit of {limit} pixels (set {MAX_PIXELS_ENV} to raise it)"
    )]
    TooLarge { width: u32, height: u32, limit: u64 },
}

/// The default pixel budget of one decoded image: 64 Mpixel, eight 4K (3840x2160) frames,
/// checked against the size a header declares before anything is allocated.
pub const DEFAULT_MAX_PIXELS: u64 = 64_000_000;

/// The environment variable that sets the pixel budget (a number of pixels).
pub const MAX_PIXELS_ENV: &str = "LIDARCAM_MAX_IMAGE_PIXELS";

/// Image files larger than this are not read (a file of 64 Mpixel PNG or JPEG is far smaller).
pub const MAX_IMAGE_FILE_BYTES: u64 = 256 << 20;

/// The pixel budget: [`MAX_PIXELS_ENV`] if set to a positive number, else
/// [`DEFAULT_MAX_PIXELS`].
pub fn max_pixels() -> u64 {
    std::env::var(MAX_PIXELS_ENV)
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok())
        .filter(|&n| n > 0)
        .unwrap_or(DEFAULT_MAX_PIXELS)
}

fn check_pixels(width: u32, height: u32) -> Result<(), ImageDecodeError> {
    let limit = max_pixels();
    if u64::from(width) * u64::from(height) > limit {
        return Err(ImageDecodeError::TooLarge {
            width,
            height,
            limit,
        });
    }
    Ok(())
}

/// The raw encodings [`decode_raw`] reads.
pub const SUPPORTED_ENCODINGS: &str = "rgb8, bgr8, rgba8, bgra8, mono8, mono16, yuv422 (UYVY), yuv422_yuy2 (YUYV), bayer_rggb8, bayer_bggr8, bayer_gbrg8, bayer_grbg8";

impl ImageDecodeError {
    /// A short, stable name of the kind of failure (the key of `undecodable_reasons`).
    pub fn reason(&self) -> &'static str {
        match self {
            ImageDecodeError::UnsupportedFormat(_) => "unsupported_format",
            ImageDecodeError::UnsupportedEncoding(_) => "unsupported_encoding",
            ImageDecodeError::NotAnImage { .. } => "not_an_image",
            ImageDecodeError::Corrupt { format: "JPEG", .. } => "corrupt_jpeg",
            ImageDecodeError::Corrupt { .. } => "corrupt_png",
            ImageDecodeError::ShortData { .. } => "short_data",
            ImageDecodeError::BadGeometry(_) => "bad_geometry",
            ImageDecodeError::TooLarge { .. } => "too_large",
        }
    }
}

/// An image file that could not be read or decoded. The message holds the cause (it is not
/// also a `source`, which would print it twice in an error chain).
#[derive(Debug, thiserror::Error)]
pub enum ImageFileError {
    #[error("{path}: cannot read the image: {error}")]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}: {error}")]
    Decode {
        path: PathBuf,
        error: ImageDecodeError,
    },
}

/// The two compressed formats, told by their content.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Codec {
    Jpeg,
    Png,
}

impl Codec {
    fn sniff(data: &[u8]) -> Option<Codec> {
        if data.starts_with(&[0xFF, 0xD8, 0xFF]) {
            Some(Codec::Jpeg)
        } else if data.starts_with(b"\x89PNG\r\n\x1a\n") {
            Some(Codec::Png)
        } else {
            None
        }
    }

    fn name(self) -> &'static str {
        match self {
            Codec::Jpeg => "JPEG",
            Codec::Png => "PNG",
        }
    }

    fn format(self) -> ImageFormat {
        match self {
            Codec::Jpeg => ImageFormat::Jpeg,
            Codec::Png => ImageFormat::Png,
        }
    }
}

fn head(data: &[u8]) -> String {
    if data.is_empty() {
        return "none (it is empty)".into();
    }
    let hex: Vec<String> = data.iter().take(8).map(|b| format!("{b:02x}")).collect();
    hex.join(" ")
}

/// The content's codec; `what` names the data in the error.
fn codec_of(data: &[u8], what: &str) -> Result<Codec, ImageDecodeError> {
    Codec::sniff(data).ok_or_else(|| ImageDecodeError::NotAnImage {
        what: what.into(),
        head: head(data),
    })
}

fn corrupt(codec: Codec, e: image::ImageError) -> ImageDecodeError {
    ImageDecodeError::Corrupt {
        format: codec.name(),
        message: e.to_string().trim_end().to_string(),
    }
}

/// Decodes JPEG or PNG bytes, told by their content (not by a name that may lie).
pub fn decode_bytes(data: &[u8]) -> Result<DynamicImage, ImageDecodeError> {
    let codec = codec_of(data, "the data")?;
    decode_codec(codec, data)
}

/// Decodes after checking the size the header declares against the pixel budget, so a small
/// file declaring 20000x20000 costs nothing; the decoder's own allocation limit (`Limits`)
/// backs the check up.
fn decode_codec(codec: Codec, data: &[u8]) -> Result<DynamicImage, ImageDecodeError> {
    let (w, h) = ImageReader::with_format(Cursor::new(data), codec.format())
        .into_dimensions()
        .map_err(|e| corrupt(codec, e))?;
    check_pixels(w, h)?;
    let mut reader = ImageReader::with_format(Cursor::new(data), codec.format());
    let mut limits = image::Limits::default();
    // 8 bytes a pixel: RGBA with 16-bit channels, the widest PNG.
    limits.max_alloc = Some(max_pixels().saturating_mul(8));
    reader.limits(limits);
    reader.decode().map_err(|e| corrupt(codec, e))
}

/// Reads and decodes an image file (JPEG or PNG, whatever its extension says).
pub fn read_image_file(path: &Path) -> Result<DynamicImage, ImageFileError> {
    read_and_decode(path, decode_codec)
}

/// Reads an image file within [`MAX_IMAGE_FILE_BYTES`] and decodes it with `decode`, told by
/// its bytes; errors name the file.
fn read_and_decode<T>(
    path: &Path,
    decode: fn(Codec, &[u8]) -> Result<T, ImageDecodeError>,
) -> Result<T, ImageFileError> {
    let data = crate::input::read_bounded(path, MAX_IMAGE_FILE_BYTES).map_err(|error| {
        ImageFileError::Read {
            path: path.to_path_buf(),
            error,
        }
    })?;
    codec_of(&data, "the file")
        .and_then(|c| decode(c, &data))
        .map_err(|error| ImageFileError::Decode {
            path: path.to_path_buf(),
            error,
        })
}

/// Decodes JPEG or PNG bytes, told by their content, to grey: ITU-R BT.601 luma
/// (0.299 R + 0.587 G + 0.114 B), what a JPEG stores as its Y channel and what OpenCV's
/// `IMREAD_GRAYSCALE` and `COLOR_RGB2GRAY` give.
///
/// A colour JPEG is decoded to its Y channel alone, which skips most of the work of a colour
/// decode; PNG (and the rare CMYK JPEG) is decoded in colour and converted.
pub fn decode_bytes_grey(data: &[u8]) -> Result<GrayImage, ImageDecodeError> {
    let codec = codec_of(data, "the data")?;
    decode_codec_grey(codec, data)
}

/// Reads and decodes an image file to grey, as [`decode_bytes_grey`].
pub fn read_grey_image_file(path: &Path) -> Result<GrayImage, ImageFileError> {
    read_and_decode(path, decode_codec_grey)
}

fn decode_codec_grey(codec: Codec, data: &[u8]) -> Result<GrayImage, ImageDecodeError> {
    if codec == Codec::Jpeg
        && let Some(grey) = decode_jpeg_luma(data)?
    {
        return Ok(grey);
    }
    Ok(match decode_codec(codec, data)? {
        DynamicImage::ImageLuma8(grey) => grey,
        other => bt601_grey(&other.into_rgb8()),
    })
}

/// A JPEG's luma straight from zune-jpeg, with the options the image crate decodes with
/// (lenient on slightly broken files, no size limit). `None` where the file's colour space
/// has no luma channel to keep (CMYK, YCCK): the caller converts a colour decode instead.
fn decode_jpeg_luma(data: &[u8]) -> Result<Option<GrayImage>, ImageDecodeError> {
    let options = DecoderOptions::default()
        .set_strict_mode(false)
        .set_max_width(usize::MAX)
        .set_max_height(usize::MAX)
        .jpeg_set_out_colorspace(ColorSpace::Luma);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(data), options);
    let corrupt = |e: zune_jpeg::errors::DecodeErrors| ImageDecodeError::Corrupt {
        format: "JPEG",
        message: e.to_string().trim_end().to_string(),
    };
    decoder.decode_headers().map_err(corrupt)?;
    if let Some((w, h)) = decoder.dimensions() {
        check_pixels(w as u32, h as u32)?;
    }
    if !matches!(
        decoder.input_colorspace(),
        Some(ColorSpace::YCbCr | ColorSpace::Luma)
    ) {
        return Ok(None);
    }
    let pixels = decoder.decode().map_err(corrupt)?;
    let (w, h) = decoder.dimensions().expect("the headers were decoded");
    let n = pixels.len();
    GrayImage::from_raw(w as u32, h as u32, pixels)
        .map(Some)
        .ok_or_else(|| ImageDecodeError::Corrupt {
            format: "JPEG",
            message: format!("the decoder gave {n} luma bytes for a {w}x{h} image"),
        })
}

/// BT.601 luma of RGB pixels, rounded (the weights in thousandths).
fn bt601_grey(rgb: &RgbImage) -> GrayImage {
    GrayImage::from_fn(rgb.width(), rgb.height(), |x, y| {
        let [r, g, b] = rgb.get_pixel(x, y).0;
        let y = (299 * r as u32 + 587 * g as u32 + 114 * b as u32 + 500) / 1000;
        image::Luma([y as u8])
    })
}

/// The codec a `CompressedImage` format names: `jpeg`, `png` (usb_cam, v4l2_camera), or
/// image_transport's `"bgr8; jpeg compressed bgr8"`. `None` for an empty format: the content
/// decides.
fn claimed_codec(format: &str) -> Result<Option<Codec>, ImageDecodeError> {
    let f = format.trim().to_ascii_lowercase();
    if f.is_empty() {
        return Ok(None);
    }
    // compressed_depth_image_transport writes "16UC1; compressedDepth png": depth, not colour.
    if f.contains("compresseddepth") {
        return Err(ImageDecodeError::UnsupportedFormat(format.into()));
    }
    // "<encoding>; <codec> compressed <encoding>": the codec is the first word after ';'.
    let codec_word = match f.split_once(';') {
        Some((_, rest)) => rest.split_whitespace().next().unwrap_or(""),
        None => f.as_str(),
    };
    match codec_word {
        "jpeg" | "jpg" => Ok(Some(Codec::Jpeg)),
        "png" => Ok(Some(Codec::Png)),
        _ => Err(ImageDecodeError::UnsupportedFormat(format.into())),
    }
}

/// Checks a `CompressedImage` without decoding its pixels (the format, the content's magic
/// bytes, the headers); returns its width and height.
pub fn check_compressed(format: &str, data: &[u8]) -> Result<(u32, u32), ImageDecodeError> {
    let codec = compressed_codec(format, data)?;
    let (w, h) = ImageReader::with_format(Cursor::new(data), codec.format())
        .into_dimensions()
        .map_err(|e| corrupt(codec, e))?;
    check_pixels(w, h)?;
    Ok((w, h))
}

fn compressed_codec(format: &str, data: &[u8]) -> Result<Codec, ImageDecodeError> {
    let claimed = claimed_codec(format)?;
    // The content decides: some drivers label PNG frames "jpeg" and the other way round.
    let what = match claimed {
        Some(c) => format!("the {} data of the CompressedImage", c.name()),
        None => "the CompressedImage data (its format is empty)".into(),
    };
    codec_of(data, &what)
}

/// Decodes a `CompressedImage`'s data to RGB. JPEG colours are RGB whatever encoding the
/// format names: image_transport converts to BGR before encoding, as OpenCV's encoder expects.
pub fn decode_compressed(format: &str, data: &[u8]) -> Result<RgbImage, ImageDecodeError> {
    let codec = compressed_codec(format, data)?;
    decode_codec(codec, data).map(DynamicImage::into_rgb8)
}

/// Decodes a `sensor_msgs/CompressedImage`.
pub fn decode_compressed_msg(m: &CompressedImageMsg) -> Result<RgbImage, ImageDecodeError> {
    decode_compressed(&m.format, &m.data)
}

/// A raw `sensor_msgs/Image`'s geometry and pixels, borrowed.
#[derive(Debug, Clone, Copy)]
pub struct RawImage<'a> {
    pub width: u32,
    pub height: u32,
    pub encoding: &'a str,
    pub is_bigendian: bool,
    /// Bytes per row.
    pub step: u32,
    pub data: &'a [u8],
}

impl<'a> RawImage<'a> {
    pub fn from_msg(m: &'a ImageMsg) -> RawImage<'a> {
        RawImage {
            width: m.width,
            height: m.height,
            encoding: &m.encoding,
            is_bigendian: m.is_bigendian != 0,
            step: m.step,
            data: &m.data,
        }
    }
}

/// The raw encodings, as decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Raw {
    /// Interleaved 8-bit channels: bytes per pixel and the byte offsets of R, G, B.
    Interleaved(usize, [usize; 3]),
    Mono16,
    /// 4:2:2 YCbCr, two pixels in four bytes: offsets of Y0, U, Y1, V.
    Yuv422([usize; 4]),
    /// Bayer mosaic: the colour (0 R, 1 G, 2 B) at (x mod 2, y mod 2) = (0,0), (1,0), (0,1), (1,1).
    Bayer([usize; 4]),
}

impl Raw {
    fn parse(encoding: &str) -> Option<Raw> {
        Some(match encoding {
            "rgb8" => Raw::Interleaved(3, [0, 1, 2]),
            "bgr8" => Raw::Interleaved(3, [2, 1, 0]),
            "rgba8" => Raw::Interleaved(4, [0, 1, 2]),
            "bgra8" => Raw::Interleaved(4, [2, 1, 0]),
            "mono8" => Raw::Interleaved(1, [0, 0, 0]),
            "mono16" => Raw::Mono16,
            // ROS `yuv422` is UYVY (U Y0 V Y1); `yuv422_yuy2` is YUYV (Y0 U Y1 V).
            "yuv422" | "uyvy" => Raw::Yuv422([1, 0, 3, 2]),
            "yuv422_yuy2" | "yuyv" => Raw::Yuv422([0, 1, 2, 3]),
            "bayer_rggb8" => Raw::Bayer([0, 1, 1, 2]),
            "bayer_bggr8" => Raw::Bayer([2, 1, 1, 0]),
            "bayer_gbrg8" => Raw::Bayer([1, 2, 0, 1]),
            "bayer_grbg8" => Raw::Bayer([1, 0, 2, 1]),
            _ => return None,
        })
    }

    /// Bytes a row of `w` pixels takes.
    fn row_bytes(self, w: usize) -> usize {
        match self {
            Raw::Interleaved(n, _) => n * w,
            Raw::Mono16 | Raw::Yuv422(_) => 2 * w,
            Raw::Bayer(_) => w,
        }
    }
}

/// Checks a raw image's encoding and size without converting its pixels.
pub fn check_raw(img: &RawImage<'_>) -> Result<(), ImageDecodeError> {
    raw_layout(img).map(|_| ())
}

fn raw_layout(img: &RawImage<'_>) -> Result<Raw, ImageDecodeError> {
    let raw = Raw::parse(img.encoding)
        .ok_or_else(|| ImageDecodeError::UnsupportedEncoding(img.encoding.into()))?;
    let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
    if w == 0 || h == 0 {
        return Err(ImageDecodeError::BadGeometry(format!(
            "the {} image is empty ({}x{})",
            img.encoding, img.width, img.height
        )));
    }
    check_pixels(img.width, img.height)?;
    if matches!(raw, Raw::Yuv422(_)) && w % 2 == 1 {
        return Err(ImageDecodeError::BadGeometry(format!(
            "a {} image holds pixels in pairs, its width {w} is odd",
            img.encoding
        )));
    }
    let row = raw.row_bytes(w);
    if step < row {
        return Err(ImageDecodeError::BadGeometry(format!(
            "{}x{} {} image: row step {step} is shorter than a row ({row} bytes)",
            img.width, img.height, img.encoding
        )));
    }
    let needed = step * (h - 1) + row;
    if img.data.len() < needed {
        return Err(ImageDecodeError::ShortData {
            width: img.width,
            height: img.height,
            encoding: img.encoding.into(),
            step: img.step,
            needed,
            found: img.data.len(),
        });
    }
    Ok(raw)
}

/// Decodes a raw image to RGB, as `cv_bridge` would convert it to `rgb8`: mono16 scaled to
/// 8 bits, YUV 4:2:2 by ITU-R BT.601 (video range), Bayer by bilinear interpolation.
pub fn decode_raw(img: &RawImage<'_>) -> Result<RgbImage, ImageDecodeError> {
    let raw = raw_layout(img)?;
    let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
    let d = img.data;
    let mut out = vec![0u8; w * h * 3];
    match raw {
        Raw::Interleaved(n, [r, g, b]) => {
            for (y, row_out) in out.chunks_exact_mut(3 * w).enumerate() {
                let row = &d[y * step..y * step + n * w];
                for (px, p) in row_out.chunks_exact_mut(3).zip(row.chunks_exact(n)) {
                    px.copy_from_slice(&[p[r], p[g], p[b]]);
                }
            }
        }
        Raw::Mono16 => {
            for (y, row_out) in out.chunks_exact_mut(3 * w).enumerate() {
                let row = &d[y * step..y * step + 2 * w];
                for (px, p) in row_out.chunks_exact_mut(3).zip(row.chunks_exact(2)) {
                    let v = if img.is_bigendian {
                        u16::from_be_bytes([p[0], p[1]])
                    } else {
                        u16::from_le_bytes([p[0], p[1]])
                    };
                    // cv_bridge's 16 to 8 bit scale, 255/65535, rounded.
                    let v8 = ((v as u32 * 255 + 32767) / 65535) as u8;
                    px.copy_from_slice(&[v8; 3]);
                }
            }
        }
        Raw::Yuv422([y0, u, y1, v]) => {
            for (y, row_out) in out.chunks_exact_mut(3 * w).enumerate() {
                let row = &d[y * step..y * step + 2 * w];
                for (pair, q) in row_out.chunks_exact_mut(6).zip(row.chunks_exact(4)) {
                    pair[..3].copy_from_slice(&yuv_to_rgb(q[y0], q[u], q[v]));
                    pair[3..].copy_from_slice(&yuv_to_rgb(q[y1], q[u], q[v]));
                }
            }
        }
        Raw::Bayer(pattern) => demosaic_bilinear(d, w, h, step, pattern, &mut out),
    }
    Ok(RgbImage::from_raw(img.width, img.height, out).expect("the buffer is w*h*3"))
}

/// Decodes a `sensor_msgs/Image`.
pub fn decode_image_msg(m: &ImageMsg) -> Result<RgbImage, ImageDecodeError> {
    decode_raw(&RawImage::from_msg(m))
}

/// ITU-R BT.601, video range (Y in 16-235), the conversion OpenCV's `COLOR_YUV2RGB_UYVY` and
/// `_YUY2` (and so cv_bridge) apply.
fn yuv_to_rgb(y: u8, u: u8, v: u8) -> [u8; 3] {
    let c = 1.164 * (y as f32 - 16.0).max(0.0);
    let (d, e) = (u as f32 - 128.0, v as f32 - 128.0);
    let q = |x: f32| x.round().clamp(0.0, 255.0) as u8;
    [
        q(c + 1.596 * e),
        q(c - 0.391 * d - 0.813 * e),
        q(c + 2.018 * d),
    ]
}

/// Bilinear demosaicing: each missing colour is the mean of the 3x3 neighbours of that
/// colour (two or four of them; fewer at the border). Exact on flat and linear patches.
fn demosaic_bilinear(
    d: &[u8],
    w: usize,
    h: usize,
    step: usize,
    pattern: [usize; 4],
    out: &mut [u8],
) {
    let colour = |x: usize, y: usize| pattern[(y & 1) * 2 + (x & 1)];
    for y in 0..h {
        for x in 0..w {
            let own = colour(x, y);
            let mut sum = [0u32; 3];
            let mut n = [0u32; 3];
            for yy in y.saturating_sub(1)..=(y + 1).min(h - 1) {
                for xx in x.saturating_sub(1)..=(x + 1).min(w - 1) {
                    let c = colour(xx, yy);
                    if c != own {
                        sum[c] += d[yy * step + xx] as u32;
                        n[c] += 1;
                    }
                }
            }
            let o = 3 * (y * w + x);
            for c in 0..3 {
                out[o + c] = if c == own {
                    d[y * step + x]
                } else if let Some(mean) = (sum[c] + n[c] / 2).checked_div(n[c]) {
                    mean as u8
                } else {
                    // A 1-pixel-wide image lacks the colour altogether.
                    0
                };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{ImageEncoder, Rgb};

    const W: u32 = 64;
    const H: u32 = 48;

    /// The hand-made test picture (also what `tools/jpeg_fixtures.py` encodes).
    fn gradient() -> RgbImage {
        RgbImage::from_fn(W, H, |x, y| {
            Rgb([
                (x * 255 / (W - 1)) as u8,
                (y * 255 / (H - 1)) as u8,
                (255 - (x + y) * 255 / (W + H - 2)) as u8,
            ])
        })
    }

    fn png_of(img: &RgbImage) -> Vec<u8> {
        let mut out = Vec::new();
        image::codecs::png::PngEncoder::new(&mut out)
            .write_image(
                img.as_raw(),
                img.width(),
                img.height(),
                image::ExtendedColorType::Rgb8,
            )
            .unwrap();
        out
    }

    fn jpeg_of(img: &DynamicImage, quality: u8) -> Vec<u8> {
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
            .encode_image(img)
            .unwrap();
        out
    }

    /// Mean and largest absolute channel difference.
    fn diff(a: &RgbImage, b: &RgbImage) -> (f64, u8) {
        assert_eq!(a.dimensions(), b.dimensions());
        let d: Vec<u8> = a
            .as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(x, y)| x.abs_diff(*y))
            .collect();
        (
            d.iter().map(|&v| v as f64).sum::<f64>() / d.len() as f64,
            d.iter().copied().max().unwrap(),
        )
    }

    fn raw<'a>(encoding: &'a str, step: u32, data: &'a [u8]) -> RawImage<'a> {
        RawImage {
            width: W,
            height: H,
            encoding,
            is_bigendian: false,
            step,
            data,
        }
    }

    /// Packs `img` by hand: `bytes(rgb)` per pixel, rows padded to `pad` extra bytes.
    fn pack(img: &RgbImage, pad: usize, bytes: impl Fn([u8; 3]) -> Vec<u8>) -> (u32, Vec<u8>) {
        let mut data = Vec::new();
        let mut step = 0;
        for y in 0..img.height() {
            let start = data.len();
            for x in 0..img.width() {
                data.extend(bytes(img.get_pixel(x, y).0));
            }
            data.extend(std::iter::repeat_n(0xAB, pad));
            step = data.len() - start;
        }
        (step as u32, data)
    }

    #[test]
    fn interleaved_encodings_give_the_hand_made_pixels() {
        let img = gradient();
        type Packer = fn([u8; 3]) -> Vec<u8>;
        let cases: [(&str, Packer); 4] = [
            ("rgb8", |[r, g, b]| vec![r, g, b]),
            ("bgr8", |[r, g, b]| vec![b, g, r]),
            ("rgba8", |[r, g, b]| vec![r, g, b, 7]),
            ("bgra8", |[r, g, b]| vec![b, g, r, 7]),
        ];
        for (encoding, packer) in cases {
            let (step, data) = pack(&img, 5, packer);
            let out = decode_raw(&raw(encoding, step, &data)).unwrap();
            assert_eq!(out, img, "{encoding}");
        }
    }

    #[test]
    fn mono_encodings_give_grey_pixels() {
        let img = gradient();
        let (step, data) = pack(&img, 3, |[r, _, _]| vec![r]);
        let out = decode_raw(&raw("mono8", step, &data)).unwrap();
        for (x, y, p) in out.enumerate_pixels() {
            assert_eq!(p.0, [img.get_pixel(x, y).0[0]; 3]);
        }
        // 16 bits: v * 257 is v scaled to 16 bits, so it must come back as v; both byte orders.
        for big in [false, true] {
            let (step, data) = pack(&img, 2, |[_, g, _]| {
                let v = g as u16 * 257;
                if big {
                    v.to_be_bytes()
                } else {
                    v.to_le_bytes()
                }
                .to_vec()
            });
            let mut r = raw("mono16", step, &data);
            r.is_bigendian = big;
            let out = decode_raw(&r).unwrap();
            for (x, y, p) in out.enumerate_pixels() {
                assert_eq!(p.0, [img.get_pixel(x, y).0[1]; 3], "big endian {big}");
            }
        }
    }

    /// BT.601 video range, the inverse of `yuv_to_rgb`, computed independently.
    fn rgb_to_yuv([r, g, b]: [u8; 3]) -> [u8; 3] {
        let (r, g, b) = (r as f64, g as f64, b as f64);
        let q = |v: f64| v.round().clamp(0.0, 255.0) as u8;
        [
            q(16.0 + 0.257 * r + 0.504 * g + 0.098 * b),
            q(128.0 - 0.148 * r - 0.291 * g + 0.439 * b),
            q(128.0 + 0.439 * r - 0.368 * g - 0.071 * b),
        ]
    }

    #[test]
    fn yuv422_uyvy_and_yuyv_give_the_hand_made_colours() {
        // Both pixels of a pair share their chroma, so each pair gets one colour.
        let img = RgbImage::from_fn(W, H, |x, y| gradient().get_pixel(x & !1, y).to_owned());
        for encoding in ["yuv422", "yuv422_yuy2"] {
            let mut data = Vec::new();
            for y in 0..H {
                for x in (0..W).step_by(2) {
                    let [y0, u, v] = rgb_to_yuv(img.get_pixel(x, y).0);
                    let [y1, _, _] = rgb_to_yuv(img.get_pixel(x + 1, y).0);
                    data.extend(if encoding == "yuv422" {
                        [u, y0, v, y1]
                    } else {
                        [y0, u, y1, v]
                    });
                }
            }
            let out = decode_raw(&raw(encoding, 2 * W, &data)).unwrap();
            let (mean, max) = diff(&out, &img);
            // 8-bit Y, U and V each round by half a level: up to about 3 levels in RGB.
            assert!(max <= 3 && mean < 1.0, "{encoding}: mean {mean}, max {max}");
        }
    }

    /// The mosaic of `img` in `pattern` (the colours at (0,0), (1,0), (0,1), (1,1)).
    fn mosaic(img: &RgbImage, pattern: [usize; 4]) -> Vec<u8> {
        img.enumerate_pixels()
            .map(|(x, y, p)| p.0[pattern[((y & 1) * 2 + (x & 1)) as usize]])
            .collect()
    }

    #[test]
    fn bayer_patterns_demosaic_flat_and_linear_patches_exactly() {
        // A linear gradient: bilinear interpolation of it is exact away from the border.
        let linear = RgbImage::from_fn(W, H, |x, y| {
            Rgb([
                (10 + 3 * x + y) as u8,
                (20 + x + 3 * y) as u8,
                (250 - 2 * x - y) as u8,
            ])
        });
        let flat = RgbImage::from_pixel(W, H, Rgb([200, 90, 30]));
        for (encoding, pattern) in [
            ("bayer_rggb8", [0, 1, 1, 2]),
            ("bayer_bggr8", [2, 1, 1, 0]),
            ("bayer_gbrg8", [1, 2, 0, 1]),
            ("bayer_grbg8", [1, 0, 2, 1]),
        ] {
            let out = decode_raw(&raw(encoding, W, &mosaic(&flat, pattern))).unwrap();
            assert_eq!(out, flat, "{encoding} flat");
            let out = decode_raw(&raw(encoding, W, &mosaic(&linear, pattern))).unwrap();
            for y in 1..H - 1 {
                for x in 1..W - 1 {
                    assert_eq!(
                        out.get_pixel(x, y),
                        linear.get_pixel(x, y),
                        "{encoding} at ({x}, {y})"
                    );
                }
            }
        }
        // The pattern matters: red read as blue is far off.
        let rggb = mosaic(&flat, [0, 1, 1, 2]);
        let wrong = decode_raw(&raw("bayer_bggr8", W, &rggb)).unwrap();
        assert_eq!(wrong.get_pixel(5, 5).0, [30, 90, 200]);
    }

    #[test]
    fn raw_geometry_errors_say_what_is_wrong() {
        let data = vec![0u8; (3 * W * H) as usize];
        let e = decode_raw(&raw("rgb8", 3 * W, &data[..data.len() - 1])).unwrap_err();
        assert_eq!(e.reason(), "short_data");
        assert!(
            e.to_string()
                .contains("needs 9216 bytes, the message has 9215"),
            "{e}"
        );
        let e = decode_raw(&raw("rgb8", 3 * W - 1, &data)).unwrap_err();
        assert_eq!(e.reason(), "bad_geometry");
        let e = decode_raw(&raw("rgb16", 6 * W, &data)).unwrap_err();
        assert_eq!(e.reason(), "unsupported_encoding");
        assert!(e.to_string().contains("`rgb16`"), "{e}");
        let mut odd = raw("yuv422", 2 * W, &data);
        odd.width = W - 1;
        assert_eq!(decode_raw(&odd).unwrap_err().reason(), "bad_geometry");
        let mut empty = raw("mono8", 0, &[]);
        empty.height = 0;
        assert_eq!(decode_raw(&empty).unwrap_err().reason(), "bad_geometry");
    }

    #[test]
    fn compressed_formats_decode_png_exactly_and_jpeg_within_tolerance() {
        let img = gradient();
        let png = png_of(&img);
        let jpeg = jpeg_of(&DynamicImage::ImageRgb8(img.clone()), 95);
        for format in [
            "png",
            "rgb8; png compressed rgb8",
            "bgr8; png compressed bgr8",
            "",
        ] {
            assert_eq!(decode_compressed(format, &png).unwrap(), img, "{format}");
        }
        for format in [
            "jpeg",
            "JPEG",
            "jpg",
            "bgr8; jpeg compressed bgr8",
            "rgb8; jpeg compressed rgb8",
            "",
        ] {
            let out = decode_compressed(format, &jpeg).unwrap();
            let (mean, max) = diff(&out, &decode_compressed("png", &png).unwrap());
            assert!(mean < 2.0 && max < 24, "{format}: mean {mean}, max {max}");
        }
        assert_eq!(check_compressed("jpeg", &jpeg).unwrap(), (W, H));
        assert_eq!(check_compressed("png", &png).unwrap(), (W, H));
        // A mono camera's JPEG is grey in all three channels.
        let grey = DynamicImage::ImageLuma8(DynamicImage::ImageRgb8(img.clone()).to_luma8());
        let out = decode_compressed("mono8; jpeg compressed mono8", &jpeg_of(&grey, 95)).unwrap();
        let (mean, _) = diff(&out, &grey.to_rgb8());
        assert!(mean < 2.0, "mono JPEG mean {mean}");
    }

    #[test]
    fn jpeg_files_of_a_real_encoder_baseline_and_progressive() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
        let img = gradient();
        for (name, sof) in [
            ("gradient-baseline.jpg", 0xC0),
            ("gradient-progressive.jpg", 0xC2),
        ] {
            let bytes = std::fs::read(dir.join(name)).unwrap();
            // The fixture really is what its name says (SOF0 baseline, SOF2 progressive).
            assert!(
                bytes.windows(2).any(|w| w == [0xFF, sof]),
                "{name} has no SOF {sof:x}"
            );
            let out = read_image_file(&dir.join(name)).unwrap().into_rgb8();
            let (mean, max) = diff(&out, &img);
            // OpenCV's own decoding of these files differs from the pixels by mean 0.73, max 8.
            assert!(mean < 1.5 && max <= 12, "{name}: mean {mean}, max {max}");
            assert_eq!(decode_compressed("jpeg", &bytes).unwrap(), out);
        }
    }

    /// BT.601 luma of RGB in floating point: the independent calculation the grey path is
    /// checked against.
    fn luma_601(rgb: &RgbImage) -> Vec<f64> {
        rgb.pixels()
            .map(|p| 0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64)
            .collect()
    }

    /// Mean and largest absolute difference of grey pixels from reference values.
    fn grey_diff(grey: &GrayImage, reference: &[f64]) -> (f64, f64) {
        assert_eq!(grey.len(), reference.len());
        let d: Vec<f64> = grey
            .iter()
            .zip(reference)
            .map(|(&g, &r)| (g as f64 - r).abs())
            .collect();
        let max = d.iter().copied().fold(0.0, f64::max);
        (d.iter().sum::<f64>() / d.len() as f64, max)
    }

    /// A picture with edges and texture in every 16x16 block, so that the chroma planes
    /// (4:2:0) and the high frequencies are exercised, not only smooth ramps.
    fn textured(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let check = if (x / 7 + y / 5) % 2 == 0 { 60 } else { 0 };
            Rgb([
                (x * 190 / w + check) as u8,
                ((x * y) % 97 + y * 120 / h) as u8,
                (255 - (x + 2 * y) * 150 / (w + 2 * h) - check) as u8,
            ])
        })
    }

    #[test]
    fn grey_decode_of_a_jpeg_is_the_luma_of_its_colour_decode() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data");
        let mut files: Vec<(String, Vec<u8>)> =
            ["gradient-baseline.jpg", "gradient-progressive.jpg"]
                .iter()
                .map(|n| (n.to_string(), std::fs::read(dir.join(n)).unwrap()))
                .collect();
        let tex = DynamicImage::ImageRgb8(textured(200, 120));
        files.push(("textured q90".into(), jpeg_of(&tex, 90)));
        files.push(("textured q50".into(), jpeg_of(&tex, 50)));
        for (name, bytes) in &files {
            let colour = decode_bytes(bytes).unwrap().into_rgb8();
            let grey = decode_bytes_grey(bytes).unwrap();
            assert_eq!(grey.dimensions(), colour.dimensions(), "{name}");
            // Y is exactly the BT.601 luma of the colour decode's unrounded RGB whatever the
            // chroma (upsampled or not), so where no channel was clamped to 0 or 255 the two
            // agree within the rounding of the channels to 8 bits (half a level).
            let reference = luma_601(&colour);
            let unclamped: Vec<bool> = colour
                .pixels()
                .map(|p| p.0.iter().all(|&c| c != 0 && c != 255))
                .collect();
            let worst = grey
                .iter()
                .zip(&reference)
                .zip(&unclamped)
                .filter(|(_, keep)| **keep)
                .map(|((&g, &r), _)| (g as f64 - r).abs())
                .fold(0.0, f64::max);
            let kept = unclamped.iter().filter(|k| **k).count() as f64 / unclamped.len() as f64;
            assert!(kept > 0.9, "{name}: only {kept} of the pixels unclamped");
            assert!(
                worst <= 1.0,
                "{name}: unclamped pixels differ by up to {worst}"
            );
            // Where ringing at the texture's edges overshot a channel, clamping moves the
            // colour decode's luma by up to ~16 levels; the mean stays small.
            let (mean, _) = grey_diff(&grey, &reference);
            assert!(mean < 0.5, "{name}: mean {mean}");
        }
    }

    #[test]
    fn grey_decode_of_a_grey_jpeg_and_of_a_png() {
        // A mono camera's JPEG: its one channel, as the colour decode repeats it.
        let img = textured(90, 70);
        let grey_src = DynamicImage::ImageRgb8(img.clone()).to_luma8();
        let mono = jpeg_of(&DynamicImage::ImageLuma8(grey_src.clone()), 92);
        let colour = decode_bytes(&mono).unwrap().into_rgb8();
        let grey = decode_bytes_grey(&mono).unwrap();
        assert!(
            colour
                .pixels()
                .zip(grey.pixels())
                .all(|(c, g)| c[0] == g[0] && c[1] == g[0] && c[2] == g[0])
        );
        // PNG is lossless: its grey is BT.601 of the exact pixels, rounded.
        let grey = decode_bytes_grey(&png_of(&img)).unwrap();
        let (_, max) = grey_diff(&grey, &luma_601(&img));
        assert!(max <= 0.5 + 1e-9, "PNG grey max {max}");
        // A grey PNG is kept as it is.
        let mut png = Vec::new();
        image::codecs::png::PngEncoder::new(&mut png)
            .write_image(
                grey_src.as_raw(),
                grey_src.width(),
                grey_src.height(),
                image::ExtendedColorType::L8,
            )
            .unwrap();
        assert_eq!(decode_bytes_grey(&png).unwrap(), grey_src);
    }

    #[test]
    fn grey_decode_errors_name_their_reason_and_file() {
        let jpeg = jpeg_of(&DynamicImage::ImageRgb8(gradient()), 90);
        // Cut inside its headers (a cut in the entropy-coded data decodes leniently, the rest
        // grey, on both paths).
        let e = decode_bytes_grey(&jpeg[..40]).unwrap_err();
        assert_eq!(e.reason(), "corrupt_jpeg", "{e}");
        let e = decode_bytes_grey(b"GIF89a....").unwrap_err();
        assert_eq!(e.reason(), "not_an_image");
        let dir = std::env::temp_dir().join(format!("lidarcam-grey-decode-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cut = dir.join("cut.jpg");
        std::fs::write(&cut, &jpeg[..40]).unwrap();
        let e = read_grey_image_file(&cut).unwrap_err().to_string();
        assert!(e.contains("cut.jpg") && e.contains("corrupt JPEG"), "{e}");
        let e = read_grey_image_file(&dir.join("missing.jpg"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("missing.jpg") && e.contains("cannot read"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn compressed_errors_name_their_reason() {
        let jpeg = jpeg_of(&DynamicImage::ImageRgb8(gradient()), 90);
        let e = decode_compressed("16UC1; compressedDepth png", &png_of(&gradient())).unwrap_err();
        assert_eq!(e.reason(), "unsupported_format");
        assert_eq!(
            decode_compressed("tiff", &jpeg).unwrap_err().reason(),
            "unsupported_format"
        );
        let e = decode_compressed("jpeg", b"GIF89a....").unwrap_err();
        assert_eq!(e.reason(), "not_an_image");
        assert!(e.to_string().contains("47 49 46 38"), "{e}");
        assert_eq!(
            decode_compressed("jpeg", &[]).unwrap_err().reason(),
            "not_an_image"
        );
        // A JPEG cut inside its headers.
        let e = decode_compressed("jpeg", &jpeg[..40]).unwrap_err();
        assert_eq!(e.reason(), "corrupt_jpeg", "{e}");
        assert_eq!(
            check_compressed("jpeg", &jpeg[..40]).unwrap_err().reason(),
            "corrupt_jpeg"
        );
        let png = png_of(&gradient());
        assert_eq!(
            decode_compressed("png", &png[..png.len() / 2])
                .unwrap_err()
                .reason(),
            "corrupt_png"
        );
    }

    #[test]
    fn files_are_told_by_content_and_errors_name_the_file() {
        let dir =
            std::env::temp_dir().join(format!("lidarcam-image-decode-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // A PNG named .jpg decodes: the bytes decide.
        let misnamed = dir.join("really-a-png.jpg");
        std::fs::write(&misnamed, png_of(&gradient())).unwrap();
        assert_eq!(read_image_file(&misnamed).unwrap().into_rgb8(), gradient());
        let text = dir.join("notes.png");
        std::fs::write(&text, "hello").unwrap();
        let e = read_image_file(&text).unwrap_err().to_string();
        assert!(
            e.contains("notes.png") && e.contains("neither JPEG nor PNG"),
            "{e}"
        );
        // As the CLI prints it (the whole chain): the cause once.
        let chain = format!(
            "{:#}",
            anyhow::Error::from(read_image_file(&text).unwrap_err())
        );
        assert_eq!(chain.matches("neither JPEG nor PNG").count(), 1, "{chain}");
        let e = read_image_file(&dir.join("missing.jpg"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("missing.jpg") && e.contains("cannot read"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
