#!/usr/bin/env python3
"""Summarise a cyclictest histogram file (one thread, 1 us bins): p50, p99 and max wake-up
latency in microseconds, and the wake-ups at least one period late, as
`p50 p99 max late count`."""
import sys


def main(path, period_us):
    bins, maximum, overflows = {}, 0, 0
    with open(path) as f:
        for line in f:
            if line.startswith("# Max Latencies:"):
                maximum = int(line.split()[3])
            elif line.startswith("# Histogram Overflows:"):
                overflows = int(line.split()[3])  # beyond the last bin: late by definition
            elif not line.startswith("#") and line.strip():
                latency, count = line.split()[:2]
                bins[int(latency)] = int(count)
    if overflows:
        bins[maximum] = bins.get(maximum, 0) + overflows
    total = sum(bins.values())
    if total == 0:
        print("- - - - 0")
        return

    def quantile(q):
        seen = 0
        for latency in sorted(bins):
            seen += bins[latency]
            if seen >= q * total:
                return latency
        return maximum

    late = sum(n for latency, n in bins.items() if latency >= period_us)
    print(quantile(0.5), quantile(0.99), maximum, late, total)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
