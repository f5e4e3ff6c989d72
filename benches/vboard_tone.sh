#!/bin/sh
# The V-board session through a camera that is not linear (README "A camera that is not
# linear"):   benches/vboard_tone.sh [SEEDS...]   (default: 7301 1 2 3 4; 15 poses each)
# For each seed, the same poses rendered by `sim vboard --camera linear` and
# `--camera realistic` (auto exposure, vignetting, the sRGB curve, noise after it), and the
# realistic images saved as JPEG at quality 85 (python3 with OpenCV, as a camera driver's
# compressed frames); each calibrated with the rig as shipped (`tone_curve = "srgb"`) and with
# `tone_curve = "linear"`. Prints per seed and case the poses used and held-out RMS per LiDAR,
# the errors against the truth, then the medians over the seeds. Needs a release build
# (`cargo build --release`), python3 and OpenCV (`pip install opencv-python-headless`).
# LIDARCAM overrides the binary.
set -eu
BIN=${LIDARCAM:-${CARGO_TARGET_DIR:-target}/release/lidarcam}
RIG=$(dirname "$0")/../calib/kobuki-two-rplidar.toml
[ $# -gt 0 ] || set -- 7301 1 2 3 4
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
# The shipped rig (sRGB) with its camera's tone curve set to linear.
sed 's/^tone_curve = "srgb"$/tone_curve = "linear"/' "$RIG" >"$WORK/rig-linear.toml"
grep -q '^tone_curve = "linear"' "$WORK/rig-linear.toml"
for seed in "$@"; do
    "$BIN" sim vboard --rig "$RIG" --seed "$seed" --camera linear --out "$WORK/linear-$seed" >/dev/null
    "$BIN" sim vboard --rig "$RIG" --seed "$seed" --camera realistic --out "$WORK/realistic-$seed" >/dev/null
    cp -r "$WORK/realistic-$seed" "$WORK/jpeg85-$seed"
    python3 - "$WORK/jpeg85-$seed" <<'EOF'
import glob, sys
import cv2
for f in glob.glob(sys.argv[1] + "/pose_*/camera.png"):
    ok, buf = cv2.imencode(".jpg", cv2.imread(f), [cv2.IMWRITE_JPEG_QUALITY, 85])
    open(f, "wb").write(buf.tobytes())  # the session reads images by their bytes
EOF
    for images in linear realistic jpeg85; do
        for rig in linear srgb; do
            r=$RIG
            [ $rig = linear ] && r=$WORK/rig-linear.toml
            if "$BIN" calibrate vboard --rig "$r" --data "$WORK/$images-$seed" --json \
                --out "$WORK/out-$images-$rig-$seed/rig.toml" >"$WORK/$images-$rig-$seed.json" 2>"$WORK/err"; then
                :
            else
                echo "{\"error\": \"$(head -1 "$WORK/err")\"}" >"$WORK/$images-$rig-$seed.json"
            fi
        done
    done
done
python3 - "$WORK" "$@" <<'EOF'
import json, statistics, sys
work, seeds = sys.argv[1], sys.argv[2:]
rows = {}
print(f"{'images':<10} {'rig curve':<9} {'seed':>5}  {'low poses':>9} {'held px':>7} {'rot':>6} {'cm':>5}  {'high poses':>10} {'held px':>7} {'rot':>6} {'cm':>5}")
for images in ["linear", "realistic", "jpeg85"]:
    for rig in ["linear", "srgb"]:
        for seed in seeds:
            v = json.load(open(f"{work}/{images}-{rig}-{seed}.json"))
            curve = rig
            if "error" in v:
                print(f"{images:<10} {curve:<9} {seed:>5}  failed: {v['error']}")
                continue
            cells = []
            for name in ["lidar_low", "lidar_high"]:
                l = next(x for x in v["lidars"] if x["name"] == name)
                r = (l["poses_used"], l["heldout_rms_px"], l["rotation_error_deg"], l["translation_error_cm"])
                rows.setdefault((images, curve, name), []).append(r)
                cells.append(f"{r[0]:>9} {r[1]:>7.2f} {r[2]:>6.3f} {r[3]:>5.2f}")
            print(f"{images:<10} {curve:<9} {seed:>5}  " + "  ".join(cells))
print()
print("medians over the seeds (poses used: the fewest)")
print(f"{'images':<10} {'rig curve':<9}  {'LiDAR':<10} {'poses':>5} {'held px':>7} {'rot deg':>7} {'trans cm':>8}")
for (images, curve, name), rs in rows.items():
    m = lambda k: statistics.median(r[k] for r in rs)
    print(f"{images:<10} {curve:<9}  {name:<10} {min(r[0] for r in rs):>5} {m(1):>7.2f} {m(2):>7.3f} {m(3):>8.2f}   ({len(rs)} seeds)")
EOF
