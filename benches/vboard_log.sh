#!/bin/sh
# V-board calibration from a log against the session path on the same seeds:
#   benches/vboard_log.sh [SEEDS...]      (default: 1 2 3; 15 poses each)
# For each seed: `sim vboard --out DIR --log LOG` (the same robot and board poses), then
# `calibrate vboard --data DIR` and `calibrate vboard --log LOG`, and a table of held-out RMS,
# errors against the truth and the log/session ratio of their means. Needs a release build
# (`cargo build --release`) and python3. LIDARCAM overrides the binary, POSES the pose count.
set -eu
BIN=${LIDARCAM:-${CARGO_TARGET_DIR:-target}/release/lidarcam}
RIG=$(dirname "$0")/../calib/kobuki-two-rplidar.toml
POSES=${POSES:-15}
[ $# -gt 0 ] || set -- 1 2 3
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
for seed in "$@"; do
    "$BIN" sim vboard --rig "$RIG" --poses "$POSES" --seed "$seed" \
        --out "$WORK/session-$seed" --log "$WORK/log-$seed.mcap" >/dev/null
    "$BIN" calibrate vboard --rig "$RIG" --data "$WORK/session-$seed" --json \
        --out "$WORK/out-session-$seed/rig.toml" >"$WORK/session-$seed.json"
    "$BIN" calibrate vboard --rig "$RIG" --log "$WORK/log-$seed.mcap" --json \
        --out "$WORK/out-log-$seed/rig.toml" >"$WORK/log-$seed.json"
done
python3 - "$WORK" "$@" <<'PY'
import json, sys
work, seeds = sys.argv[1], sys.argv[2:]
keys = ["heldout_rms_px", "heldout_truth_rms_px", "rotation_error_deg", "translation_error_cm"]
print(f"{'seed':>4} {'lidar':<11} {'path':<8} {'poses':>5} {'scans/pose':>10} " + " ".join(f"{k:>21}" for k in keys))
sums = {}
for seed in seeds:
    for path in ["session", "log"]:
        d = json.load(open(f"{work}/{path}-{seed}.json"))
        if path == "log":
            taken = [s["taken"] for iv in d["intervals"] for s in iv["scans"] if iv["pose"] is not None]
            scans = f"{sum(taken) / max(len(taken), 1):.1f}"
        else:
            scans = "30"
        for l in d["lidars"]:
            vals = [l.get(k) for k in keys]
            print(f"{seed:>4} {l['name']:<11} {path:<8} {l['poses_used']:>5} {scans:>10} " + " ".join(f"{v:>21.3f}" for v in vals))
            for k, v in zip(keys, vals):
                sums.setdefault((path, l["name"], k), []).append(v)
print()
print(f"{'mean over seeds':<25} " + " ".join(f"{k:>21}" for k in keys))
names = sorted({n for (_, n, _) in sums})
for n in names:
    for path in ["session", "log"]:
        print(f"{n:<11} {path:<13} " + " ".join(f"{sum(sums[(path, n, k)]) / len(sums[(path, n, k)]):>21.3f}" for k in keys))
    print(f"{n:<11} {'log/session':<13} " + " ".join(f"{sum(sums[('log', n, k)]) / max(sum(sums[('session', n, k)]), 1e-12):>21.2f}" for k in keys))
PY
