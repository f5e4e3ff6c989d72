#!/bin/bash
# An hour (or $1 seconds) of two emulated RPLiDAR A1s recorded by `lidarcam record`; the
# recorder's CPU and memory sampled every 30 s. Writes into $2 (default ./record-hour):
# report.json (the recorder's --json report), info.json (`log info` of the log),
# emu_low.txt / emu_high.txt (what each emulator sent), rss.txt (time, RSS KiB, CPU time).
#   cargo build --release && tools/record_hour.sh 3600 record-hour
set -e
D=${1:-3600}
OUT=${2:-record-hour}
BIN=${LIDARCAM:-target/release/lidarcam}
RIG=${RIG:-calib/kobuki-two-rplidar.toml}
mkdir -p "$OUT"
"$BIN" lidar emulate --link "$OUT/low" --seed 1 --serial 01 --duration $((D + 120)) 2> "$OUT/emu_low.txt" &
E1=$!
"$BIN" lidar emulate --link "$OUT/high" --seed 2 --serial 02 --duration $((D + 120)) 2> "$OUT/emu_high.txt" &
E2=$!
sleep 1
"$BIN" record --rig "$RIG" --out "$OUT/hour.mcap" --duration "$D" \
  --lidar lidar_low="$OUT/low" --lidar lidar_high="$OUT/high" --json > "$OUT/report.json" 2> "$OUT/record_err.txt" &
R=$!
( while kill -0 $R 2>/dev/null; do echo "$(date +%s) $(ps -o rss=,cputime= -p $R)" >> "$OUT/rss.txt"; sleep 30; done ) &
wait $R
kill -INT $E1 $E2
wait $E1 $E2 || true
"$BIN" log info "$OUT/hour.mcap" --json > "$OUT/info.json"
echo "done: $OUT/report.json"
