#!/usr/bin/env python3
"""The built-in simulator's ideal motor as an external plant, for the tests.

The same third-order model (drivers/sim/sim_motor.hpp, core/motor.cpp): state
[angle, speed, current], exact under a zero-order hold, here discretized independently with
a pure-Python matrix exponential (scaling and squaring of a Taylor series; Debian's python3
has no numpy). Voltage clipped to +-10 V like the simulator; no noise.

    ideal_motor.py [--motor La,Ra,Jm,Bm,Kb,Km] [--fault KIND --after N]

Faults for the tests, from sample N on (N = 0: instead of y(0)):
    exit        exit with status 3            garbage   print "hello" instead of y
    nan         print "nan" instead of y      sleep:S   sleep S seconds before answering, once
    silent      stop answering, keep reading  ignore-eof  on EOF keep running (must be killed)
    long        print a 300-character line    trailing  print y followed by " rad"
"""
import os
import sys
import time


def matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(len(b))) for j in range(len(b[0]))] for i in range(len(a))]


def expm(m):
    """exp(m) by scaling and squaring a Taylor series: plenty for a 5x5 in double precision."""
    n = len(m)
    norm = max(sum(abs(x) for x in row) for row in m)
    squarings = 0
    while norm > 0.5:
        norm /= 2.0
        squarings += 1
    scaled = [[x / 2.0 ** squarings for x in row] for row in m]
    result = [[float(i == j) for j in range(n)] for i in range(n)]
    term = [row[:] for row in result]
    for k in range(1, 30):
        term = [[x / k for x in row] for row in matmul(term, scaled)]
        result = [[r + t for r, t in zip(rr, tr)] for rr, tr in zip(result, term)]
    for _ in range(squarings):
        result = matmul(result, result)
    return result


def main():
    args = sys.argv[1:]
    La, Ra, Jm, Bm, Kb, Km = 0.56e-3, 1.35, 0.0019, 0.000792, 0.10, 0.1
    fault, after = None, 0
    while args:
        key = args.pop(0)
        if key == "--motor":
            La, Ra, Jm, Bm, Kb, Km = (float(x) for x in args.pop(0).split(","))
        elif key == "--fault":
            fault = args.pop(0)
        elif key == "--after":
            after = int(args.pop(0))
        else:
            sys.exit("ideal_motor.py: unknown argument " + key)
    Ts = float(os.environ["SELFTUNE_TS"])
    # d(angle) = speed; Jm d(speed) = Km i - Bm speed; La d(i) = -Ra i - Kb speed + u.
    augmented = [[0.0, 1.0, 0.0, 0.0],
                 [0.0, -Bm / Jm, Km / Jm, 0.0],
                 [0.0, -Kb / La, -Ra / La, 1.0 / La],
                 [0.0, 0.0, 0.0, 0.0]]
    phi = expm([[x * Ts for x in row] for row in augmented])
    Ad = [row[:3] for row in phi[:3]]
    Bd = [row[3] for row in phi[:3]]

    x = [0.0, 0.0, 0.0]
    n = 0
    while True:
        if fault is not None and n >= after:
            if fault == "exit":
                sys.exit(3)
            if fault == "garbage":
                print("hello", flush=True)
            elif fault == "nan":
                print("nan", flush=True)
            elif fault == "long":
                print("1" * 300, flush=True)
            elif fault == "trailing":
                print(repr(x[0]) + " rad", flush=True)
            elif fault.startswith("sleep:"):
                time.sleep(float(fault[6:]))
                fault = None
                continue
            elif fault != "silent" and fault != "ignore-eof":
                sys.exit("ideal_motor.py: unknown fault " + fault)
        if fault is None or n < after or fault == "ignore-eof":
            print(repr(x[0]), flush=True)
        line = sys.stdin.readline()
        if not line:
            if fault == "ignore-eof":
                while True:
                    time.sleep(10)
            return
        u = max(-10.0, min(10.0, float(line)))
        # The same order of operations as the simulator's Ad x + Bd u.
        x = [sum(Ad[i][k] * x[k] for k in range(3)) + Bd[i] * u for i in range(3)]
        n += 1


if __name__ == "__main__":
    main()
