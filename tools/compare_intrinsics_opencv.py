#!/usr/bin/env python3
"""Camera intrinsics from the same checkerboard photos by OpenCV and by lidarcam, side by side.

    cargo build --release
    pip install opencv-python-headless numpy
    python3 tools/compare_intrinsics_opencv.py [IMAGE...] [--board 9x6] [--square 0.025]
        [--win 5] [--lidarcam PATH] [--write-reference FILE]

Without IMAGE arguments it takes the committed fixtures, tests/fixtures/opencv/left*.png
(OpenCV's own sample photos, see the LICENSE there). OpenCV side: findChessboardCorners (default
flags), cornerSubPix (winSize 5x5, i.e. an 11x11-pixel window, 30 iterations or 0.001 px) and
calibrateCamera with CALIB_FIX_K3, the model lidarcam fits (k1 k2 p1 p2, k3 = 0). lidarcam
side: `lidarcam calibrate intrinsics --json` on the same files.

Why winSize 5 and not the tutorial's 11 (a 23x23 window): the squares of left*.jpg are 23-50 px,
and a 23x23 window reaches the neighbouring corners, so cornerSubPix pulls some corners off by
up to 6.4 px (left02, left07, left09, left13; OpenCV's own left_intrinsics.yml shows left02
at 1.18 px per-view error). The script prints that variant too, as a second OpenCV row.

Both RMS figures are the same quantity: the root mean square over all corners of all views of
the pixel distance between detected and reprojected corner, sqrt(sum d^2 / N). The script
recomputes OpenCV's from its own reprojection to make sure of that.

--write-reference FILE writes OpenCV's result as JSON (the integration test compares lidarcam
with it: tests/fixtures/opencv/opencv_reference.json).
"""
import argparse
import glob
import json
import os
import subprocess
import sys

import cv2
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def opencv_calibrate(paths, cols, rows, square, win):
    objp = np.zeros((cols * rows, 3), np.float32)
    objp[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
    obj_points, img_points, accepted, rejected = [], [], [], []
    size = None
    for path in paths:
        grey = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if grey is None:
            sys.exit(f"cannot read {path}")
        size = (grey.shape[1], grey.shape[0])
        found, corners = cv2.findChessboardCorners(grey, (cols, rows))
        if not found:
            rejected.append(os.path.basename(path))
            continue
        corners = cv2.cornerSubPix(grey, corners, (win, win), (-1, -1), criteria)
        obj_points.append(objp)
        img_points.append(corners)
        accepted.append(os.path.basename(path))
    if len(accepted) < 3:
        sys.exit(f"OpenCV accepted only {len(accepted)} views")
    rms, k, dist, rvecs, tvecs = cv2.calibrateCamera(
        obj_points, img_points, size, None, None, flags=cv2.CALIB_FIX_K3)
    sq = 0.0
    n = 0
    for o, p, r, t in zip(obj_points, img_points, rvecs, tvecs):
        proj, _ = cv2.projectPoints(o, r, t, k, dist)
        d = (proj.reshape(-1, 2) - p.reshape(-1, 2))
        sq += float((d ** 2).sum())
        n += len(d)
    rms_check = (sq / n) ** 0.5
    if abs(rms_check - rms) > 1e-3 * max(rms, 1e-9):
        sys.exit(f"OpenCV's RMS {rms} is not sqrt(sum d^2 / N) = {rms_check}")
    d = dist.ravel().tolist() + [0.0] * 5
    return {
        "opencv_version": cv2.__version__,
        "board": f"{cols}x{rows}",
        "square_m": square,
        "method": f"findChessboardCorners, cornerSubPix winSize {win}x{win}, "
                  "calibrateCamera CALIB_FIX_K3",
        "images": [os.path.basename(p) for p in paths],
        "views_used": len(accepted),
        "accepted": accepted,
        "rejected": rejected,
        "fx": float(k[0, 0]),
        "fy": float(k[1, 1]),
        "cx": float(k[0, 2]),
        "cy": float(k[1, 2]),
        "distortion": d[:5],
        "rms_px": float(rms),
        "points": n,
    }


def lidarcam_calibrate(binary, paths, board, square):
    cmd = [binary, "calibrate", "intrinsics", "--images", *paths, "--board", board,
           "--square", str(square), "--json"]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"lidarcam failed ({out.returncode}):\n{out.stderr}")
    return json.loads(out.stdout)


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("images", nargs="*")
    ap.add_argument("--board", default="9x6")
    ap.add_argument("--square", type=float, default=0.025)
    ap.add_argument("--win", type=int, default=5, help="cornerSubPix winSize (half-size)")
    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))
    ap.add_argument("--lidarcam", default=os.path.join(target, "release", "lidarcam"))
    ap.add_argument("--write-reference")
    args = ap.parse_args()
    paths = args.images or sorted(
        glob.glob(os.path.join(ROOT, "tests", "fixtures", "opencv", "left*.png")))
    if not paths:
        sys.exit("no images")
    cols, rows = (int(v) for v in args.board.lower().split("x"))
    cv = opencv_calibrate(paths, cols, rows, args.square, args.win)
    cv11 = opencv_calibrate(paths, cols, rows, args.square, 11)
    lc = lidarcam_calibrate(args.lidarcam, paths, args.board, args.square)
    print(f"{len(paths)} images, board {args.board}, OpenCV {cv['opencv_version']} "
          f"(cornerSubPix winSize {args.win}; win11: the tutorial's 11)")
    print(f"{'':12}{'views':>7}{'fx':>11}{'fy':>11}{'cx':>10}{'cy':>10}{'RMS px':>9}")
    print(f"{'OpenCV':12}{cv['views_used']:>7}{cv['fx']:>11.3f}{cv['fy']:>11.3f}"
          f"{cv['cx']:>10.3f}{cv['cy']:>10.3f}{cv['rms_px']:>9.4f}")
    print(f"{'OpenCV win11':12}{cv11['views_used']:>7}{cv11['fx']:>11.3f}{cv11['fy']:>11.3f}"
          f"{cv11['cx']:>10.3f}{cv11['cy']:>10.3f}{cv11['rms_px']:>9.4f}")
    print(f"{'lidarcam':12}{lc['images_used']:>7}{lc['fx']:>11.3f}{lc['fy']:>11.3f}"
          f"{lc['cx']:>10.3f}{lc['cy']:>10.3f}{lc['rms_px']:>9.4f}")
    dfx = 100.0 * (lc["fx"] - cv["fx"]) / cv["fx"]
    dfy = 100.0 * (lc["fy"] - cv["fy"]) / cv["fy"]
    print(f"fx difference {dfx:+.3f}%, fy difference {dfy:+.3f}%, principal point "
          f"{np.hypot(lc['cx'] - cv['cx'], lc['cy'] - cv['cy']):.2f} px apart")
    print("distortion k1 k2 p1 p2 k3:")
    print("  OpenCV   " + " ".join(f"{v:+.5f}" for v in cv["distortion"]))
    print("  lidarcam " + " ".join(f"{v:+.5f}" for v in lc["distortion"]))
    for s in lc.get("images_skipped", []):
        print(f"lidarcam skipped {s['image']}: {s['why']}")
    if cv["rejected"]:
        print("OpenCV rejected " + ", ".join(cv["rejected"]))
    ok = (lc["images_used"] >= cv["views_used"] and abs(dfx) <= 0.5
          and lc["rms_px"] <= cv["rms_px"])
    print("target (every view OpenCV uses, fx within 0.5%, RMS no worse): "
          + ("met" if ok else "NOT met"))
    if args.write_reference:
        with open(args.write_reference, "w") as f:
            json.dump(cv, f, indent=2)
            f.write("\n")
        print(f"wrote {args.write_reference}")


if __name__ == "__main__":
    main()
