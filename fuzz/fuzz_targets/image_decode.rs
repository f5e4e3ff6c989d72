//! Any bytes as an image, through every way lidarcam decodes one: an image file's bytes (JPEG
//! or PNG, told by content) in colour and in grey, a `CompressedImage` under each format
//! string drivers write, and a raw `sensor_msgs/Image` of each encoding with the geometry the
//! input's first bytes give. No panic; every image decoded keeps within the pixel budget and
//! has the size its header declares; bytes that decode in colour decode in grey too, to the
//! same size; a raw image decodes only when its data holds every row it claims.
#![no_main]
use libfuzzer_sys::fuzz_target;
use lidarcam::image_decode::{
    MAX_PIXELS_ENV, RawImage, check_compressed, check_raw, decode_bytes, decode_bytes_grey,
    decode_compressed, decode_raw, max_pixels,
};

/// A small budget keeps each run fast: inputs that declare more are refused before decoding.
const BUDGET: u64 = 1 << 20;

const FORMATS: [&str; 6] = [
    "jpeg",
    "png",
    "bgr8; jpeg compressed bgr8",
    "rgb8; png compressed rgb8",
    "",
    "tiff",
];
const ENCODINGS: [&str; 13] = [
    "rgb8",
    "bgr8",
    "rgba8",
    "bgra8",
    "mono8",
    "mono16",
    "yuv422",
    "yuv422_yuy2",
    "bayer_rggb8",
    "bayer_bggr8",
    "bayer_gbrg8",
    "bayer_grbg8",
    "32FC1",
];

fuzz_target!(
    init: {
        // SAFETY: set once, before any thread of the target reads the environment.
        unsafe { std::env::set_var(MAX_PIXELS_ENV, BUDGET.to_string()) };
    },
    |data: &[u8]| {
    assert_eq!(max_pixels(), BUDGET);
    let within = |w: u32, h: u32| u64::from(w) * u64::from(h) <= BUDGET;

    let colour = decode_bytes(data);
    let grey = decode_bytes_grey(data);
    if let Ok(c) = &colour {
        assert!(within(c.width(), c.height()));
    }
    if let (Ok(c), Ok(g)) = (&colour, &grey) {
        assert_eq!((c.width(), c.height()), g.dimensions());
    }
    // Grey does less of the work (a JPEG's luma alone), so it may decode bytes whose colour
    // part is damaged; the other way round would mean the grey path refuses a good image.
    assert!(!colour.is_ok() || grey.is_ok(), "colour decodes, grey does not");

    for format in FORMATS {
        if let Ok(img) = decode_compressed(format, data) {
            assert!(within(img.width(), img.height()));
            // The header check agrees with what the decoder made.
            assert_eq!(check_compressed(format, data).ok(), Some(img.dimensions()));
        }
    }

    // Raw: width, height and step from the first 6 bytes, the encoding from the 7th.
    if data.len() >= 7 {
        let width = u32::from(u16::from_le_bytes([data[0], data[1]]));
        let height = u32::from(u16::from_le_bytes([data[2], data[3]]));
        let step = u32::from(u16::from_le_bytes([data[4], data[5]]));
        let encoding = ENCODINGS[data[6] as usize % ENCODINGS.len()];
        let raw = RawImage {
            width,
            height,
            encoding,
            is_bigendian: data[6] & 0x80 != 0,
            step,
            data: &data[7..],
        };
        let checked = check_raw(&raw);
        let decoded = decode_raw(&raw);
        assert_eq!(checked.is_ok(), decoded.is_ok(), "check_raw and decode_raw disagree");
        if let Ok(img) = decoded {
            assert_eq!(img.dimensions(), (width, height));
            assert!(within(width, height));
            assert!(u64::from(step) * u64::from(height - 1) < raw.data.len() as u64);
        }
    }
});
