#!/usr/bin/env python3
"""The full self-tuning step (ERLS + pole-placement design + control law) written the
straightforward way with numpy, for comparison with the C++ step in bench_core.

Same algorithm as core/loop.hpp for order 2: eq 7-11, the corrected eq 21 solved with an
explicit inverse and its 1-norm condition number, and the paper-form control law. Prints one
JSON line with the median nanoseconds per step over repeated batches."""
import json
import math
import time

import numpy as np


class NumpyLoop:
    def __init__(self, lam=0.95, delta=1e-3, zeta=0.9, wn=4.0, Ts=0.05):
        self.lam = lam
        self.theta = np.zeros(4)
        self.P = np.eye(4) / delta
        decay = math.exp(-zeta * wn * Ts)
        c = math.cos(wn * Ts * math.sqrt(1 - zeta * zeta)) if zeta < 1 else math.cosh(wn * Ts * math.sqrt(zeta * zeta - 1))
        self.d1, self.d2 = -2 * decay * c, decay * decay
        self.y_past = np.zeros(2)
        self.u_past = np.zeros(2)
        self.uc_past = np.zeros(2)
        self.e_past = np.zeros(2)
        self.beta = np.zeros(3)
        self.alpha = 0.0
        self.r = 1.0

    def step(self, y):
        phi = np.array([-self.y_past[0], -self.y_past[1], self.u_past[0], self.u_past[1]])
        S = self.P @ phi
        k = S / (self.lam + phi @ S)
        e = y - self.theta @ phi
        theta = self.theta + k * e
        P = (self.P - np.outer(k, S)) / self.lam
        if np.all(np.isfinite(theta)) and np.all(np.isfinite(P)):
            self.theta, self.P = theta, 0.5 * (P + P.T)
        a1, a2, b1, b2 = self.theta
        M = np.array([[b1, 0, 0, 1], [b2, b1, 0, a1 - 1], [0, b2, b1, a2 - a1], [0, 0, b2, -a2]])
        rhs = np.array([self.d1 + 1 - a1, self.d2 + a1 - a2, a2, 0.0])
        try:
            inv = np.linalg.inv(M)
            rcond = 1.0 / (np.abs(M).sum(axis=0).max() * np.abs(inv).sum(axis=0).max())
            x = inv @ rhs
            if rcond > 1e-9 and np.all(np.isfinite(x)) and b1 + b2 > 0:
                self.beta, self.alpha = x[:3], x[3]
        except np.linalg.LinAlgError:
            pass
        err = self.r - y
        uc = ((1 - self.alpha) * self.uc_past[0] + self.alpha * self.uc_past[1] + self.beta[0] * err
              + self.beta[1] * self.e_past[0] + self.beta[2] * self.e_past[1])
        u = min(max(uc, -10.0), 10.0)
        self.y_past = np.array([y, self.y_past[0]])
        self.u_past = np.array([u, self.u_past[0]])
        self.uc_past = np.array([u, self.uc_past[0]])
        self.e_past = np.array([err, self.e_past[0]])
        return u


def main():
    batch = 2000
    rng = np.random.default_rng(1)
    ys = list(1.0 + 0.05 * np.sin(0.3 * np.arange(batch)) + 1e-3 * rng.standard_normal(batch))
    per_step = []
    for _ in range(11):
        loop = NumpyLoop()
        start = time.perf_counter()
        for y in ys:
            loop.step(y)
        per_step.append((time.perf_counter() - start) / batch * 1e9)
    per_step.sort()
    print(json.dumps({"bench": "numpy_full_step_order2", "median_ns": round(per_step[len(per_step) // 2], 1),
                      "min_ns": round(per_step[0], 1), "numpy": np.__version__}))


if __name__ == "__main__":
    main()
