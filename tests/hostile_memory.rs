//! Bounded memory (issue 14, item 5): decompression bombs and endless inputs through every
//! command that reads them. Each command runs as a child process whose peak resident memory
//! (`ru_maxrss` from `wait4`) must stay under 1 GiB, and which must fail with the right cause,
//! not a panic. The bombs are real: without the limits each costs GiBs (a PNG decoded into a
//! 20000x20000 buffer, an MCAP chunk of 512 MiB of zeros, a 48.8 MB PCD whose LZF block
//! decompresses to 4 GiB, `/dev/zero` read to its end).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::end_to_end::tempdir;

const GIB_KB: i64 = 1 << 20;

/// Runs `lidarcam args`, returns (success, stdout + stderr, peak RSS in kB).
fn run_measured(args: &[&str]) -> (bool, String, i64) {
    let o = crate::common::Measured::spawn(args).finish(std::time::Duration::from_secs(120));
    (o.ok, format!("{}{}", o.stdout, o.stderr), o.peak_kb)
}

fn check_bounded(what: &str, args: &[&str], cause: &[&str]) -> String {
    let (ok, text, peak_kb) = run_measured(args);
    assert!(!text.contains("panicked"), "{what}: {text}");
    assert!(
        peak_kb < GIB_KB,
        "{what}: peak memory {} MiB\n{text}",
        peak_kb >> 10
    );
    assert!(!ok, "{what}: exit 0 on a bomb\n{text}");
    assert!(
        cause.iter().any(|c| text.contains(c)),
        "{what}: the cause ({cause:?}) is not named\n{text}"
    );
    eprintln!("{what}: peak {} MiB", peak_kb >> 10);
    text
}

/// A PNG (8-bit grey) declaring `w`x`h` whose pixel data is all there: every row zero, as
/// deflate with fixed Huffman codes (one literal, then runs of 258 at distance 1: 13 bits per
/// 258 bytes). 20000x20000 is 2.5 MB on disk and 1.2 GB as RGB.
fn png_bomb(w: u32, h: u32) -> Vec<u8> {
    struct Bits {
        out: Vec<u8>,
        acc: u64,
        n: u32,
    }
    impl Bits {
        fn put(&mut self, value: u32, bits: u32) {
            self.acc |= (value as u64) << self.n;
            self.n += bits;
            while self.n >= 8 {
                self.out.push(self.acc as u8);
                self.acc >>= 8;
                self.n -= 8;
            }
        }
        /// A Huffman code: sent most significant bit first.
        fn code(&mut self, code: u32, bits: u32) {
            let rev = code.reverse_bits() >> (32 - bits);
            self.put(rev, bits);
        }
    }
    let total = (u64::from(w) + 1) * u64::from(h);
    let mut b = Bits {
        out: vec![0x78, 0x01],
        acc: 0,
        n: 0,
    };
    b.put(1, 1); // final block
    b.put(1, 2); // fixed Huffman
    b.code(0x30, 8); // literal 0
    let mut left = total - 1;
    while left >= 258 {
        b.code(0b1100_0101, 8); // length 258 (code 285)
        b.code(0, 5); // distance 1
        left -= 258;
    }
    for _ in 0..left {
        b.code(0x30, 8);
    }
    b.code(0, 7); // end of block (256)
    if b.n > 0 {
        b.out.push(b.acc as u8);
    }
    // Adler-32 of `total` zeros: a = 1, b = total (mod 65521).
    let adler = (((total % 65521) as u32) << 16) | 1;
    b.out.extend_from_slice(&adler.to_be_bytes());
    let chunk = |png: &mut Vec<u8>, kind: &[u8], data: &[u8]| {
        png.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let mut crc = crc32fast::Hasher::new();
        crc.update(kind);
        crc.update(data);
        png.extend_from_slice(kind);
        png.extend_from_slice(data);
        png.extend_from_slice(&crc.finalize().to_be_bytes());
    };
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 0, 0, 0, 0]);
    chunk(&mut png, b"IHDR", &ihdr);
    chunk(&mut png, b"IDAT", &b.out);
    chunk(&mut png, b"IEND", &[]);
    png
}

struct Fixtures {
    dir: PathBuf,
    bomb_png: PathBuf,
    shot: PathBuf,
}

fn fixtures() -> &'static Fixtures {
    static F: OnceLock<Fixtures> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tempdir("hostile-memory");
        let bomb_png = dir.join("bomb.png");
        std::fs::write(&bomb_png, png_bomb(20000, 20000)).unwrap();
        let shot = dir.join("shot");
        let (ok, _, err) =
            crate::common::lidarcam(&["sim", "checkerboard", "--out", shot.to_str().unwrap()]);
        assert!(ok, "{err}");
        Fixtures {
            dir,
            bomb_png,
            shot,
        }
    })
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn the_png_bomb_is_a_real_one() {
    let _exclusive = crate::common::cpu_exclusive();
    // The fixture decodes (small version): the generator writes valid PNG, so the big one is
    // a bomb for a decoder without a limit, not merely a broken file.
    let img = lidarcam::image_decode::decode_bytes(&png_bomb(300, 200)).unwrap();
    assert_eq!((img.width(), img.height()), (300, 200));
    assert!(img.to_luma8().pixels().all(|p| p.0 == [0]));
    let big = png_bomb(20000, 20000);
    assert!(big.len() < 3 << 20, "{} bytes", big.len());
    let e = lidarcam::image_decode::decode_bytes(&big).unwrap_err();
    assert_eq!(e.reason(), "too_large");
    assert!(e.to_string().contains("20000x20000"), "{e}");
}

#[test]
fn a_png_bomb_costs_no_memory_in_any_command() {
    let _exclusive = crate::common::cpu_exclusive();
    let f = fixtures();
    let limit = ["decoding limit"];
    check_bounded(
        "contour detect",
        &["contour", "detect", "--image", s(&f.bomb_png)],
        &limit,
    );
    check_bounded(
        "contour label",
        &[
            "contour",
            "label",
            "--image",
            s(&f.bomb_png),
            "--out",
            s(&f.dir.join("label.png")),
        ],
        &limit,
    );
    check_bounded(
        "calibrate intrinsics",
        &["calibrate", "intrinsics", "--images", s(&f.bomb_png)],
        &limit,
    );
    check_bounded(
        "calibrate checkerboard",
        &[
            "calibrate",
            "checkerboard",
            "--rig",
            s(&f.shot.join("rig.toml")),
            "--cloud",
            s(&f.shot.join("cloud.pcd")),
            "--image",
            s(&f.bomb_png),
            "--out",
            s(&f.dir.join("cb-out/rig.toml")),
        ],
        &limit,
    );
}

#[test]
fn a_png_bomb_in_a_vboard_session_costs_one_pose_and_no_memory() {
    let _exclusive = crate::common::cpu_exclusive();
    let f = fixtures();
    let sim = crate::common::session(6, 41);
    let data = f.dir.join("vboard-session");
    lidarcam::session::Session::write(
        &data,
        &sim.camera,
        &sim.lidars,
        &sim.poses,
        Some(&sim.truth),
    )
    .unwrap();
    std::fs::copy(&f.bomb_png, data.join("pose_003/camera.png")).unwrap();
    let rig = Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/kobuki-two-rplidar.toml");
    let args = [
        "calibrate",
        "vboard",
        "--rig",
        s(&rig),
        "--data",
        s(&data),
        "--json",
    ];
    let (ok, text, peak_kb) = run_measured(&args);
    assert!(peak_kb < GIB_KB, "peak {} MiB\n{text}", peak_kb >> 10);
    // Five readable poses remain, four are needed: the calibration goes on.
    assert!(ok, "{text}");
    let json_start = text.find('{').unwrap();
    let v: serde_json::Value = serde_json::Deserializer::from_str(&text[json_start..])
        .into_iter()
        .next()
        .unwrap()
        .unwrap();
    crate::common::assert_pose_skipped(&v, 3, "pose_003/camera.png", "decoding limit");
    assert_eq!(v["lidars"].as_array().unwrap().len(), 2, "{v}");
}

#[test]
fn a_png_bomb_in_a_log_costs_no_memory_in_map() {
    let _exclusive = crate::common::cpu_exclusive();
    let f = fixtures();
    let (_, rig) = crate::map::drive();
    let log = f.dir.join("bomb-frame.mcap");
    let mut w = lidarcam::log::LogWriter::create(&log).unwrap();
    let msg = lidarcam::log::msgs::CompressedImageMsg {
        header: Default::default(),
        format: "png".into(),
        data: std::fs::read(&f.bomb_png).unwrap(),
    };
    w.write("/camera/image_raw/compressed", 1_000_000_000, &msg)
        .unwrap();
    w.finish().unwrap();
    check_bounded(
        "map",
        &[
            "map",
            "--rig",
            s(rig),
            "--log",
            s(&log),
            "--out",
            s(&f.dir.join("map-out")),
        ],
        &["too_large", "decoding limit", "no camera frame"],
    );
}

/// An MCAP file with one zstd chunk holding `size` zeros: a few kB on disk.
fn mcap_zstd_bomb(size: u64) -> Vec<u8> {
    let mut enc = zstd::stream::Encoder::new(Vec::new(), 1).unwrap();
    let zeros = vec![0u8; 1 << 20];
    let mut left = size;
    while left > 0 {
        let n = left.min(zeros.len() as u64) as usize;
        enc.write_all(&zeros[..n]).unwrap();
        left -= n as u64;
    }
    let compressed = enc.finish().unwrap();
    let record = |out: &mut Vec<u8>, op: u8, body: &[u8]| {
        out.push(op);
        out.extend_from_slice(&(body.len() as u64).to_le_bytes());
        out.extend_from_slice(body);
    };
    let string = |body: &mut Vec<u8>, s: &str| {
        body.extend_from_slice(&(s.len() as u32).to_le_bytes());
        body.extend_from_slice(s.as_bytes());
    };
    let mut out = b"\x89MCAP0\r\n".to_vec();
    let mut header = Vec::new();
    string(&mut header, "ros2");
    string(&mut header, "hostile test");
    record(&mut out, 0x01, &header);
    let mut chunk = Vec::new();
    chunk.extend_from_slice(&0u64.to_le_bytes());
    chunk.extend_from_slice(&1u64.to_le_bytes());
    chunk.extend_from_slice(&size.to_le_bytes());
    chunk.extend_from_slice(&0u32.to_le_bytes()); // no CRC: only the size can tell
    string(&mut chunk, "zstd");
    chunk.extend_from_slice(&(compressed.len() as u64).to_le_bytes());
    chunk.extend_from_slice(&compressed);
    record(&mut out, 0x06, &chunk);
    record(&mut out, 0x0F, &0u32.to_le_bytes());
    let mut footer = Vec::new();
    footer.extend_from_slice(&0u64.to_le_bytes());
    footer.extend_from_slice(&0u64.to_le_bytes());
    footer.extend_from_slice(&0u32.to_le_bytes());
    record(&mut out, 0x02, &footer);
    out.extend_from_slice(b"\x89MCAP0\r\n");
    out
}

#[test]
fn a_zstd_bomb_chunk_is_refused_before_it_is_decompressed() {
    let _exclusive = crate::common::cpu_exclusive();
    let f = fixtures();
    let bytes = mcap_zstd_bomb(512 << 20);
    assert!(bytes.len() < 64 << 10, "{} bytes", bytes.len());
    let log = f.dir.join("zstd-bomb.mcap");
    std::fs::write(&log, bytes).unwrap();
    let (_, text, peak_kb) = run_measured(&["log", "info", s(&log), "--json"]);
    assert!(!text.contains("panicked"), "{text}");
    assert!(peak_kb < GIB_KB, "peak {} MiB\n{text}", peak_kb >> 10);
    assert!(text.contains("limit on a decompressed chunk"), "{text}");
    eprintln!("log info on the zstd bomb: peak {} MiB", peak_kb >> 10);
}

/// A binary_compressed PCD of `points` points (x y z intensity, float) whose LZF block is
/// all back-references: 3 bytes for every 264 zero bytes, so 4 GiB of points is 48.8 MB.
fn pcd_lzf_bomb(points: u64) -> Vec<u8> {
    let uncompressed = points * 16;
    assert!(uncompressed <= u64::from(u32::MAX));
    let mut lzf = vec![0u8, 0u8]; // a literal run of one zero byte
    let mut left = uncompressed - 1;
    while left >= 264 {
        lzf.extend_from_slice(&[0xE0, 255, 0]); // length 7 + 255 + 2, distance 1
        left -= 264;
    }
    while left >= 3 {
        let n = left.min(8);
        lzf.extend_from_slice(&[((n - 2) as u8) << 5, 0]);
        left -= n;
    }
    for _ in 0..left {
        lzf.extend_from_slice(&[0, 0]);
    }
    let mut out = format!(
        "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {points}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA binary_compressed\n"
    )
    .into_bytes();
    out.extend_from_slice(&(lzf.len() as u32).to_le_bytes());
    out.extend_from_slice(&(uncompressed as u32).to_le_bytes());
    out.extend_from_slice(&lzf);
    out
}

#[test]
fn the_pcd_bomb_is_a_real_one_and_clouds_and_devices_are_bounded() {
    let _exclusive = crate::common::cpu_exclusive();
    let f = fixtures();
    // The generator is right: a small one decodes to its zero points.
    let small = lidarcam::pointcloud::pcd::parse_pcd(&pcd_lzf_bomb(1000), "small").unwrap();
    assert_eq!(small.points.len(), 1000);
    assert!(small.points.iter().all(|p| p.x == 0.0 && p.z == 0.0));

    let bomb = f.dir.join("bomb.pcd");
    std::fs::write(&bomb, pcd_lzf_bomb(u64::from(u32::MAX) / 16)).unwrap();
    let size = std::fs::metadata(&bomb).unwrap().len();
    assert!((48_000_000..50_000_000).contains(&size), "{size} bytes");
    let zero_pcd = f.dir.join("zero.pcd");
    let _ = std::fs::remove_file(&zero_pcd);
    std::os::unix::fs::symlink("/dev/zero", &zero_pcd).unwrap();
    let rig = f.shot.join("rig.toml");
    let image = f.shot.join("image.png");
    for (what, cloud, cause) in [
        ("PCD claiming 4 GiB", &bomb, "more than the limit"),
        ("/dev/zero as a cloud", &zero_pcd, "not a regular file"),
    ] {
        check_bounded(
            what,
            &[
                "calibrate",
                "checkerboard",
                "--rig",
                s(&rig),
                "--cloud",
                s(cloud),
                "--image",
                s(&image),
                "--out",
                s(&f.dir.join("cb-cloud/rig.toml")),
            ],
            &[cause],
        );
    }
    check_bounded(
        "lidar decode --input /dev/zero",
        &["lidar", "decode", "--input", "/dev/zero"],
        &["not a regular file"],
    );
}
