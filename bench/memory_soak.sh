#!/usr/bin/env bash
# Memory and CPU of `selftune serve` over time: MINUTES at PERIOD with CLIENTS stream clients
# (curl) and identification with PRBS on, plus churn: each minute one more stream client comes
# for 10 s and goes, and 200 requests hit /api/state. Prints RSS (first after 5 s of warm-up)
# and average CPU every minute, and the growth from minute 1 to the end.
# Usage: bench/memory_soak.sh [minutes, default 10] [period s, default 0.02] [clients, default 1]
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=${1:-10}
period=${2:-0.02}
clients=${3:-1}
build=build/release
[ -x "$build/selftune" ] || { cmake --preset release >/dev/null; cmake --build "$build" --target selftune >/dev/null; }
work=$(mktemp -d)
# --max-overruns: a VM stall must not fault the loop and change its work halfway.
"$build/selftune" serve --port 0 --period "$period" --max-overruns 1000000 --log-dir "$work/logs" \
  >"$work/out" 2>"$work/err" &
pid=$!
trap 'kill -TERM $pid 2>/dev/null; kill $(jobs -p) 2>/dev/null; rm -rf "$work"' EXIT
for _ in $(seq 50); do grep -q serving "$work/out" && break; sleep 0.1; done
port=$(grep -o '127.0.0.1:[0-9]*' "$work/out" | cut -d: -f2)
curl -s -X POST "localhost:$port/api/commands" -H "Content-Type: application/json" \
  -d '{"setpoint": 1.0, "identification": true, "prbs": {"enabled": true}, "mode": "auto"}' >/dev/null
for _ in $(seq "$clients"); do curl -sN "localhost:$port/api/stream" >/dev/null & done
tick=$(getconf CLK_TCK)
start=$(date +%s)
cpu0=$(awk '{print $14 + $15}' "/proc/$pid/stat")
rss_kb() { awk '/VmRSS/ {print $2}' "/proc/$pid/status"; }
sleep 5
echo "| minute | RSS | CPU since start |"
echo "|---|---|---|"
echo "| 0 | $(awk -v r="$(rss_kb)" 'BEGIN { printf "%.1f MB", r / 1024 }') | - |"
first=""
for m in $(seq "$minutes"); do
  timeout 10 curl -sN "localhost:$port/api/stream" >/dev/null || true
  for _ in $(seq 200); do curl -s "localhost:$port/api/state" >/dev/null; done
  sleep 50
  cpu=$(awk '{print $14 + $15}' "/proc/$pid/stat")
  now=$(date +%s)
  rss=$(rss_kb)
  [ -n "$first" ] || first=$rss
  awk -v m="$m" -v r="$rss" -v c="$cpu" -v c0="$cpu0" -v t="$tick" -v s="$((now - start))" \
    'BEGIN { printf "| %d | %.1f MB | %.2f %% |\n", m, r / 1024, (c - c0) * 100 / t / s }'
done
awk -v a="$first" -v b="$(rss_kb)" -v n="$minutes" 'BEGIN { printf "growth from minute 1 to %d: %+.2f MB\n", n, (b - a) / 1024 }'
