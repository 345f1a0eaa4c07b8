#!/usr/bin/env bash
# Loop timing of `selftune serve` on the simulator: for each period (50 Hz, 1 kHz), 60 s idle
# and 60 s under load (20 stream clients plus a wrk request loop on /api/state), then the
# jitter quantiles (since start), missed deadlines and late samples (in the window), CPU and
# memory of the server process. Prints a Markdown table.
# Beside each case cyclictest (rt-tests) runs on another CPU at the same period and priority,
# for the same minute: the machine's own floor, which no user-space loop can beat. A stall the
# hypervisor imposes shows in both; one the server causes shows only in its columns.
# Usage: bench/loop_timing.sh [seconds per case, default 60] [build dir, default build/release]
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-60}
build=${2:-build/release}
[ -x "$build/selftune" ] || { cmake --preset release >/dev/null; cmake --build "$build" --target selftune >/dev/null; }
command -v wrk >/dev/null || { echo "wrk is missing: apt-get install wrk" >&2; exit 2; }
command -v cyclictest >/dev/null || { echo "cyclictest is missing: apt-get install rt-tests" >&2; exit 2; }
py=/usr/bin/python3
tick=$(getconf CLK_TCK)

metric() { grep -E "^$1 " <<<"$2" | awk '{print $2}'; }

run_case() {  # period load
  local period=$1 load=$2 logs out pid port stats metrics
  logs=$(mktemp -d)
  out=$(mktemp)
  # --max-overruns: a VM stall must not fault the loop and change its work halfway; the stalls
  # are counted in the missed-deadline and late-sample columns.
  "$build/selftune" serve --port 0 --period "$period" --max-overruns 1000000 --log-dir "$logs" >"$out" 2>"$out.err" &
  pid=$!
  for _ in $(seq 50); do grep -q serving "$out" && break; sleep 0.1; done
  port=$(grep -o '127.0.0.1:[0-9]*' "$out" | cut -d: -f2)
  curl -s -X POST "localhost:$port/api/commands" -H "Content-Type: application/json" -d '{"setpoint": 1.0, "identification": true, "prbs": {"enabled": true}, "mode": "auto"}' >/dev/null
  sleep 1
  # The floor runs on the first CPU that is not the loop's.
  local loop_cpu floor_cpu hist
  loop_cpu=$(curl -s "localhost:$port/api/state" | $py -c 'import json,sys; print(json.load(sys.stdin)["loop"]["cpu"])')
  floor_cpu=$($py -c 'import os,sys; print(min(c for c in os.sched_getaffinity(0) if str(c) != sys.argv[1]))' "$loop_cpu")
  hist=$(mktemp)
  local interval_us
  interval_us=$($py -c 'import sys; print(round(float(sys.argv[1]) * 1e6))' "$period")
  cyclictest -m -q -p 80 -t 1 -a "$floor_cpu" -i "$interval_us" -D "$seconds" -h 100000 --histfile="$hist" >/dev/null 2>&1 &
  local cpid=$!
  local state0
  state0=$(curl -s "localhost:$port/api/state")
  local cpu0 cpu1 latency="-"
  cpu0=$(awk '{print $14 + $15}' "/proc/$pid/stat")
  if [ "$load" = load ]; then
    $py bench/stream_clients.py "$port" 20 "$seconds" >"$out.stream" &
    local spid=$!
    wrk -t1 -c4 -d"${seconds}s" "http://127.0.0.1:$port/api/state" >"$out.wrk" 2>&1 || true
    wait $spid
    latency=$($py -c 'import json,sys; d=json.load(open(sys.argv[1])); print("%s ms p95, %s gaps, %s errors" % (d["latency_ms_p95"], d["gaps"], d["errors"]))' "$out.stream")
    reqs=$(grep -o 'Requests/sec: *[0-9.]*' "$out.wrk" | awk '{print $2}')
    latency="$latency; wrk ${reqs:-?} req/s"
  else
    sleep "$seconds"
  fi
  cpu1=$(awk '{print $14 + $15}' "/proc/$pid/stat")
  local rss
  rss=$(awk '/VmRSS/ {print $2}' "/proc/$pid/status")
  metrics=$(curl -s "localhost:$port/metrics")
  local state1
  state1=$(curl -s "localhost:$port/api/state")
  wait $cpid || true
  local floor
  floor=$($py bench/cyclictest_summary.py "$hist" "$interval_us")
  kill -TERM $pid
  wait $pid || true
  local p50 p99 max rt
  p50=$(metric 'selftune_loop_jitter_seconds\{quantile="0.5"\}' "$metrics")
  p99=$(metric 'selftune_loop_jitter_seconds\{quantile="0.99"\}' "$metrics")
  max=$(metric 'selftune_loop_jitter_seconds\{quantile="1"\}' "$metrics")
  rt=$(grep -q 'SCHED_FIFO not permitted' "$out.err" && echo "normal" || echo "SCHED_FIFO")
  $py - "$period" "$load" "$p50" "$p99" "$max" "$cpu0" "$cpu1" "$tick" "$seconds" "$rss" "$rt" "$latency" \
    "$state0" "$state1" "$loop_cpu" "$floor_cpu" "$floor" <<'PY'
import json, sys
period, load, p50, p99, mx, c0, c1, tick, secs, rss, rt, lat, s0, s1, loop_cpu, floor_cpu, floor = sys.argv[1:]
cpu = (float(c1) - float(c0)) / float(tick) / float(secs) * 100
us = lambda s: f"{float(s) * 1e6:.0f} us"
# Deadlines and late samples within the measured window (the first second, start-up, is not).
l0, l1 = json.loads(s0)["loop"], json.loads(s1)["loop"]
over = l1["overruns"] - l0["overruns"]
late = l1["late_samples"] - l0["late_samples"]
f50, f99, fmax, flate, _ = floor.split()
print(f"| {1/float(period):.0f} Hz | {load} | {rt} cpu {loop_cpu} | {us(p50)} | {us(p99)} | {us(mx)} | {over} | {late} "
      f"| cpu {floor_cpu}: {f50} / {f99} / {fmax} us, {flate} late "
      f"| {cpu:.1f} % | {int(rss)/1024:.1f} MB | {lat} |")
PY
  rm -rf "$logs" "$out" "$out".* "$hist"
}

echo "| rate | load | scheduling | jitter p50 | jitter p99 | jitter max | missed deadlines | late samples | machine floor: cyclictest p50 / p99 / max, late wake-ups | CPU | RSS | stream latency, requests |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|"
for period in 0.02 0.001; do
  run_case "$period" idle
  run_case "$period" load
done
