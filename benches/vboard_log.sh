#!/bin/sh
# V-board calibration from a log against the session path on the same seeds:
#   benches/vboard_log.sh [SEEDS...]      (default: 1 2 3; 15 poses each)
# For each seed: `sim vboard --out DIR --log LOG` (the same robot and board poses), then
# `calibrate vboard --data DIR` (the session: 30 scans a pose), `calibrate vboard --log LOG`
# (every scan of each still interval, up to 30), and `calibrate vboard --data` on a copy of the
# session cut to the scans the log took at each pose (the first K of the session's scans: the
# same data volume, pose by pose). Prints a table of held-out RMS, errors against the truth and
# the ratios of their means (log / session, log / session cut). Needs a release build
# (`cargo build --release`) and python3. LIDARCAM overrides the binary, POSES the pose count;
# KEEP=DIR keeps the simulated sessions and logs in DIR and reuses those already there (the
# simulator is deterministic per seed).
set -eu
BIN=${LIDARCAM:-${CARGO_TARGET_DIR:-target}/release/lidarcam}
RIG=$(dirname "$0")/../calib/kobuki-two-rplidar.toml
POSES=${POSES:-15}
[ $# -gt 0 ] || set -- 1 2 3
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
SIMS=${KEEP:-$WORK}
mkdir -p "$SIMS"
for seed in "$@"; do
    if [ ! -f "$SIMS/log-$POSES-$seed.mcap" ] || [ ! -d "$SIMS/session-$POSES-$seed" ]; then
        rm -rf "$SIMS/session-$POSES-$seed"
        "$BIN" sim vboard --rig "$RIG" --poses "$POSES" --seed "$seed" \
            --out "$SIMS/session-$POSES-$seed" --log "$SIMS/log-$POSES-$seed.mcap" >/dev/null
    fi
    "$BIN" calibrate vboard --rig "$RIG" --data "$SIMS/session-$POSES-$seed" --json \
        --out "$WORK/out-session-$seed/rig.toml" >"$WORK/session-$seed.json"
    "$BIN" calibrate vboard --rig "$RIG" --log "$SIMS/log-$POSES-$seed.mcap" --json \
        --out "$WORK/out-log-$seed/rig.toml" >"$WORK/log-$seed.json"
    # The session cut to the log's scan count per pose (its pose k is the log's truth_pose k).
    cp -RL "$SIMS/session-$POSES-$seed" "$WORK/cut-$seed"
    python3 - "$WORK/log-$seed.json" "$WORK/cut-$seed" <<'PY'
import json, sys
log, cut = sys.argv[1], sys.argv[2]
for iv in json.load(open(log))["intervals"]:
    if iv["pose"] is None or iv.get("truth_pose") is None:
        continue
    for s in iv["scans"]:
        path = f"{cut}/pose_{iv['truth_pose']:03d}/{s['lidar']}.json"
        d = json.load(open(path))
        d["scans"] = d["scans"][: s["taken"]]
        json.dump(d, open(path, "w"))
PY
    "$BIN" calibrate vboard --rig "$RIG" --data "$WORK/cut-$seed" --json \
        --out "$WORK/out-cut-$seed/rig.toml" >"$WORK/cut-$seed.json"
done
python3 - "$WORK" "$@" <<'PY'
import json, sys
work, seeds = sys.argv[1], sys.argv[2:]
keys = ["heldout_rms_px", "heldout_truth_rms_px", "rotation_error_deg", "translation_error_cm"]
paths = ["session", "log", "cut"]
print(f"{'seed':>4} {'lidar':<11} {'path':<8} {'poses':>5} {'scans/pose':>10} " + " ".join(f"{k:>21}" for k in keys))
sums = {}
for seed in seeds:
    for path in paths:
        d = json.load(open(f"{work}/{path}-{seed}.json"))
        for l in d["lidars"]:
            if path == "session":
                per_pose = "30"
            else:
                log = json.load(open(f"{work}/log-{seed}.json"))
                taken = [s["taken"] for iv in log["intervals"] for s in iv["scans"]
                         if iv["pose"] is not None and s["lidar"] == l["name"]]
                per_pose = f"{sum(taken) / max(len(taken), 1):.1f}"
            vals = [l.get(k) for k in keys]
            print(f"{seed:>4} {l['name']:<11} {path:<8} {l['poses_used']:>5} {per_pose:>10} " + " ".join(f"{v:>21.3f}" for v in vals))
            for k, v in zip(keys, vals):
                sums.setdefault((path, l["name"], k), []).append(v)
print()
print(f"{'mean over seeds':<25} " + " ".join(f"{k:>21}" for k in keys))
mean = lambda p, n, k: sum(sums[(p, n, k)]) / len(sums[(p, n, k)])
for n in sorted({n for (_, n, _) in sums}):
    for path in paths:
        print(f"{n:<11} {path:<13} " + " ".join(f"{mean(path, n, k):>21.3f}" for k in keys))
    for base in ["session", "cut"]:
        print(f"{n:<11} {'log/' + base:<13} " + " ".join(f"{mean('log', n, k) / max(mean(base, n, k), 1e-12):>21.2f}" for k in keys))
PY
