#!/usr/bin/env bash
# Runs the core benchmarks and the numpy comparison in one go and prints a Markdown report.
# Usage: bench/run.sh [build-dir]   (default build/release; configured and built if missing)
set -euo pipefail
cd "$(dirname "$0")/.."
build=${1:-build/release}
if [ ! -x "$build/bench/bench_core" ]; then
  cmake --preset release >/dev/null
  cmake --build "$build" --target bench_core selftune >/dev/null
fi

core=$("$build/bench/bench_core")
# numpy from Debian's python3-numpy; the OpenBLAS overrides of this workplace slow it, so they
# are lifted for this one command (the 4x4 work here barely touches BLAS anyway).
numpy=$(env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE /usr/bin/python3 bench/numpy_step.py)
start=$(date +%s.%N)
samples=$("$build/selftune" run bench/throughput.json | /usr/bin/python3 -c 'import json,sys; print(json.load(sys.stdin)["samples"])')
end=$(date +%s.%N)

/usr/bin/python3 - "$core" "$numpy" "$samples" "$start" "$end" <<'PY'
import json, sys, platform, os
core = [json.loads(line) for line in sys.argv[1].splitlines()]
numpy = json.loads(sys.argv[2])
samples, start, end = int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5])
by = {c["bench"]: c for c in core}
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
print(f"Machine: {cpu}, {os.cpu_count()} cores; numpy {numpy['numpy']}\n")
print("| benchmark | median | min |")
print("|---|---|---|")
for c in core:
    if "median_ns" in c:
        print(f"| {c['bench']} | {c['median_ns']:.1f} ns | {c['min_ns']:.1f} ns |")
print(f"| {numpy['bench']} | {numpy['median_ns']:.0f} ns | {numpy['min_ns']:.0f} ns |")
r = by["runner_samples_per_second"]
print(f"| run_experiment in process (3.6 M samples, no CSV) | {r['median']/1e6:.2f} M samples/s | max {r['max']/1e6:.2f} |")
print(f"| `selftune run bench/throughput.json` (whole process) | {samples/(end-start)/1e6:.2f} M samples/s | |")
print()
ratio = numpy["median_ns"] / by["full_step_order2"]["median_ns"]
print(f"numpy / C++ full step (order 2), same run: {ratio:.0f}x")
PY
