#!/usr/bin/env python3
"""Times OpenCV's findChessboardCornersSB on the camera images the checkerboard bench wrote,
and measures its corners against the simulator's truth, as the bench does for ours.

    cargo bench --bench checkerboard
    pip install opencv-python-headless numpy
    python3 tools/opencv_chessboard.py [target/checkerboard-bench]

Per image: corners found, RMS distance to the nearest true corner (NN.csv: i,j,u,v), median
time of 5 runs on one thread; then the medians, with and without CALIB_CB_ACCURACY.
"""
import glob
import os
import sys
import time

import cv2
import numpy as np

folder = sys.argv[1] if len(sys.argv) > 1 else os.path.join(
    os.path.dirname(__file__), "..", "target", "checkerboard-bench")
cv2.setNumThreads(1)
for name, flags in [("default flags", 0), ("CALIB_CB_ACCURACY", cv2.CALIB_CB_ACCURACY)]:
    times, errors = [], []
    for path in sorted(glob.glob(os.path.join(folder, "*.png"))):
        grey = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        runs = []
        found, corners = False, None
        for _ in range(5):
            t = time.perf_counter()
            found, corners = cv2.findChessboardCornersSB(grey, (9, 6), flags=flags)
            runs.append(time.perf_counter() - t)
        runs.sort()
        times.append(runs[2])
        rms = float("nan")
        truth_path = path[:-4] + ".csv"
        if found and os.path.exists(truth_path):
            truth = np.loadtxt(truth_path, delimiter=",")[:, 2:4]
            c = corners.reshape(-1, 2)
            d = np.sqrt(((c[:, None, :] - truth[None, :, :]) ** 2).sum(-1)).min(1)
            rms = float(np.sqrt((d ** 2).mean()))
            errors.append(rms)
        n = 0 if corners is None else len(corners)
        print(f"{name}: {os.path.basename(path)} found={found} corners={n} "
              f"RMS {rms:.4f} px, median {runs[2] * 1e3:.1f} ms")
    if times:
        times.sort()
        errors.sort()
        med_err = errors[len(errors) // 2] if errors else float("nan")
        print(f"OpenCV {cv2.__version__} findChessboardCornersSB (9x6, {name}, 1 thread): "
              f"median {times[len(times) // 2] * 1e3:.1f} ms, median RMS {med_err:.4f} px "
              f"over {len(times)} images")
    else:
        print(f"no images in {folder}: run `cargo bench --bench checkerboard` first")
        break
