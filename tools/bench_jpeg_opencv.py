#!/usr/bin/env python3
"""The OpenCV side of the JPEG decoding benchmark (outside CI; `cargo bench --bench jpeg` is
the Rust side and reads what this writes).

Writes target/jpeg-bench/{640x480,1920x1080}-{baseline,progressive}.jpg, encoded by OpenCV
(libjpeg, quality 90, 4:2:0 as cameras write them) from a photo of opencv-doc's samples when it
is installed (else a synthetic textured picture), times `cv2.imdecode` on one thread (its CPU time)
in colour (`IMREAD_COLOR`) and to grey (`IMREAD_GRAYSCALE`, libjpeg keeps only the luma, as
lidarcam's grey decode does), and writes the milliseconds per decode to
target/jpeg-bench/opencv.json: `ms` (colour) and `ms_grey`, each keyed by file.

    python3 tools/bench_jpeg_opencv.py && cargo bench --bench jpeg

`--once KEY colour|grey|none` decodes target/jpeg-bench/KEY.jpg once (`none`: reads it, decodes
nothing) and writes nothing, for instruction counts under callgrind beside the Rust side's
`--once` (benches/jpeg.rs).
"""
import gzip
import json
import os
import sys
import time

import cv2
import numpy as np

OUT = os.path.join(os.path.dirname(__file__), "..", "target", "jpeg-bench")
PHOTOS = "/usr/share/doc/opencv-doc/examples/data"
SIZES = [(640, 480), (1920, 1080)]


def source_picture():
    for name in ["fruits.jpg", "home.jpg", "building.jpg"]:
        for path in [os.path.join(PHOTOS, name), os.path.join(PHOTOS, name + ".gz")]:
            if os.path.exists(path):
                data = open(path, "rb").read()
                if path.endswith(".gz"):
                    data = gzip.decompress(data)
                img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                if img is not None:
                    return img, name
    rng = np.random.default_rng(1)
    h, w = 1080, 1920
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([(x * 255 // w), (y * 255 // h), ((x + y) // 8) % 256], axis=2)
    noise = rng.normal(0, 12, (h, w, 3))
    return np.clip(base + noise, 0, 255).astype(np.uint8), "synthetic"


def time_decode(data, flag, min_s=1.0):
    """Median thread CPU time of one decode, ms: on a shared machine, wall time mostly
    measures the other processes (the Rust side measures the same way)."""
    buf = np.frombuffer(data, np.uint8)
    times = []
    start = time.thread_time()
    while time.thread_time() - start < min_s or len(times) < 10:
        t = time.thread_time_ns()
        img = cv2.imdecode(buf, flag)
        times.append(time.thread_time_ns() - t)
    assert img is not None
    return 1e-6 * float(np.median(times))


def decode_once(key, mode):
    flags = {"colour": cv2.IMREAD_COLOR, "grey": cv2.IMREAD_GRAYSCALE, "none": None}
    if mode not in flags:
        sys.exit(f"--once KEY MODE: MODE is colour, grey or none, not `{mode}`")
    path = os.path.join(OUT, key + ".jpg")
    try:
        buf = np.frombuffer(open(path, "rb").read(), np.uint8)
    except OSError as e:
        sys.exit(f"{path}: {e} (run this script without --once first)")
    if flags[mode] is not None and cv2.imdecode(buf, flags[mode]) is None:
        sys.exit(f"{path}: OpenCV cannot decode it")


def main():
    cv2.setNumThreads(1)
    if "--once" in sys.argv:
        i = sys.argv.index("--once")
        if len(sys.argv) < i + 3:
            sys.exit("--once KEY MODE: e.g. --once 1920x1080-baseline grey")
        decode_once(sys.argv[i + 1], sys.argv[i + 2])
        return
    os.makedirs(OUT, exist_ok=True)
    picture, name = source_picture()
    results = {"opencv": cv2.__version__, "source": name, "ms": {}, "ms_grey": {}}
    for w, h in SIZES:
        img = cv2.resize(picture, (w, h), interpolation=cv2.INTER_AREA)
        for kind, progressive in [("baseline", 0), ("progressive", 1)]:
            ok, buf = cv2.imencode(
                ".jpg",
                img,
                [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_PROGRESSIVE, progressive],
            )
            assert ok
            key = f"{w}x{h}-{kind}"
            with open(os.path.join(OUT, key + ".jpg"), "wb") as f:
                f.write(buf.tobytes())
            ms = time_decode(buf.tobytes(), cv2.IMREAD_COLOR)
            ms_grey = time_decode(buf.tobytes(), cv2.IMREAD_GRAYSCALE)
            results["ms"][key] = ms
            results["ms_grey"][key] = ms_grey
            print(
                f"{key:24} {len(buf) / 1024:7.1f} KiB  OpenCV {cv2.__version__} imdecode"
                f" colour {ms:7.2f} ms, grey {ms_grey:7.2f} ms"
            )
    with open(os.path.join(OUT, "opencv.json"), "w") as f:
        json.dump(results, f, indent=1)
    print(f"source picture: {name}; wrote {OUT}", file=sys.stderr)


if __name__ == "__main__":
    main()
