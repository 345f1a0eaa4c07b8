#!/usr/bin/env python3
"""N Server-Sent-Event clients on /api/stream for a fixed time. Prints one JSON line: events
and samples received, gaps seen, and the sample-to-client latency (wall clock at receipt minus
the sample's wall_ms) at the 50th, 95th and 99th percentile over all clients."""
import http.client
import json
import sys
import threading
import time


def client(port, seconds, results, index):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", "/api/stream")
    response = conn.getresponse()
    if response.status != 200:
        results[index] = {"error": response.status}
        return
    end = time.time() + seconds
    buffer = b""
    latencies, samples, gaps, expected = [], 0, 0, None
    while time.time() < end:
        chunk = response.read1(65536)
        if not chunk:
            break
        now_ms = time.time() * 1000.0
        buffer += chunk
        while b"\n\n" in buffer:
            event, buffer = buffer.split(b"\n\n", 1)
            if not event.startswith(b"event: samples"):
                continue
            data = json.loads(event.split(b"data: ", 1)[1])
            if expected is not None and data["n0"] != expected:
                gaps += 1
            expected = data["n0"] + data["count"]
            samples += data["count"]
            latencies.append(now_ms - data["wall_ms"][-1])  # the newest sample of the batch
    conn.close()
    results[index] = {"samples": samples, "gaps": gaps, "latencies": latencies}


def main():
    port, count, seconds = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
    results = [None] * count
    threads = [threading.Thread(target=client, args=(port, seconds, results, i)) for i in range(count)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    latencies = sorted(l for r in results if r and "latencies" in r for l in r["latencies"])

    def q(p):
        return round(latencies[min(len(latencies) - 1, int(p * len(latencies)))], 2) if latencies else None

    print(json.dumps({"clients": count, "errors": sum(1 for r in results if not r or "error" in r),
                      "samples_per_client": min((r["samples"] for r in results if r and "samples" in r), default=0),
                      "gaps": sum(r.get("gaps", 0) for r in results if r),
                      "latency_ms_p50": q(0.5), "latency_ms_p95": q(0.95), "latency_ms_p99": q(0.99)}))


if __name__ == "__main__":
    main()
