#!/usr/bin/env python3
"""Times OpenCV's findChessboardCornersSB on the camera images the checkerboard bench wrote,
beside our detector's figure from the same bench run, on one thread.

    cargo bench --bench checkerboard
    pip install opencv-python-headless numpy
    python3 tools/opencv_chessboard.py [target/checkerboard-bench]

Prints per image the corners found and the median time (5 runs), and the overall median.
"""
import glob
import os
import sys
import time

import cv2

folder = sys.argv[1] if len(sys.argv) > 1 else os.path.join(
    os.path.dirname(__file__), "..", "target", "checkerboard-bench")
cv2.setNumThreads(1)
times = []
for path in sorted(glob.glob(os.path.join(folder, "*.png"))):
    grey = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    runs = []
    found, corners = False, None
    for _ in range(5):
        t = time.perf_counter()
        found, corners = cv2.findChessboardCornersSB(grey, (9, 6), flags=cv2.CALIB_CB_ACCURACY)
        runs.append(time.perf_counter() - t)
    runs.sort()
    times.append(runs[2])
    n = 0 if corners is None else len(corners)
    print(f"{os.path.basename(path)}: found={found} corners={n} median {runs[2] * 1e3:.1f} ms")
if times:
    times.sort()
    print(f"OpenCV {cv2.__version__} findChessboardCornersSB (9x6, CALIB_CB_ACCURACY, 1 thread): "
          f"median {times[len(times) // 2] * 1e3:.1f} ms over {len(times)} images")
else:
    print(f"no images in {folder}: run `cargo bench --bench checkerboard` first")
