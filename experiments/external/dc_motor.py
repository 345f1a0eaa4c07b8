#!/usr/bin/env python3
"""A DC servo motor as an external plant for selftune (docs/external-plant.md).

selftune writes one voltage u per line; after each one this prints the angle y (rad) one
sample later. The paper's motor, integrated with small Euler steps.
"""
import os
import sys

La, Ra, Jm, Bm, Kb, Km = 0.56e-3, 1.35, 0.0019, 0.000792, 0.10, 0.1
Ts = float(os.environ["SELFTUNE_TS"])    # the sample time, s
steps = max(1, round(Ts / 50e-6))        # 50 us: well inside La / Ra = 0.41 ms
h = Ts / steps
angle = speed = current = 0.0

print(angle, flush=True)                 # y(0)
for line in sys.stdin:                   # EOF: selftune is done
    u = max(-10.0, min(10.0, float(line)))
    for _ in range(steps):
        di = (u - Ra * current - Kb * speed) / La
        dw = (Km * current - Bm * speed) / Jm
        angle, speed, current = angle + h * speed, speed + h * dw, current + h * di
    print(angle, flush=True)
