#!/usr/bin/env python3
"""The simulator's "lab-servo" rig as an external plant: a worked example of a rig model.

A small geared lab servo, re-implemented from its description in docs/simulator.md (not from
drivers/sim/): the paper's DC motor (docs/algorithms.md section 1) with Coulomb and static
friction on a Stribeck curve, Karnopp sticking, an amplifier dead zone, gear backlash, and the
sensor chain of a one-turn potentiometer read by a 14-bit converter. It speaks selftune's
external plant protocol (docs/external-plant.md): it prints y(0), then for every line u (V) it
reads it holds u for one sample of SELFTUNE_TS seconds and prints the next y (rad). Python's
standard library only.

    lab_servo_plant.py [--seed N] [--set NAME=VALUE]...

NAME is a key of PRESET below: --set noise_std=0 turns the noise off, --set backlash=0 the
backlash, --set static=0 --set coulomb=0 the friction; --set substep=1e-5 integrates finer.
To model your own rig, change PRESET and, if it needs more, LabServo.advance().

tests/server/test_external_lab_servo.cpp runs it against the built-in simulator's preset.
"""
import math
import os
import random
import sys

PRESET = {
    # The paper's motor (the Feedback 33-100): eq 1, SI units.
    "La": 0.56e-3,        # armature inductance, H
    "Ra": 1.35,           # armature resistance, ohm
    "Jm": 0.0019,         # rotor inertia, kg m^2
    "Bm": 0.000792,       # viscous friction, N m s/rad
    "Kb": 0.10,           # back-EMF constant, V s/rad
    "Km": 0.1,            # torque constant, N m/A
    # The rig's nonlinearities.
    "static": 0.030,      # N m to break away from rest: 0.405 V of stall current, 0.505 V with the dead zone
    "coulomb": 0.023,     # N m of kinetic friction (static / 1.3)
    "stribeck_speed": 0.1,  # rad/s: friction = coulomb + (static - coulomb) exp(-(w / ws)^2)
    "dead_zone": 0.1,     # V the amplifier swallows
    "voltage_limit": 10.0,  # V, the amplifier's saturation (after the dead zone)
    "backlash": math.radians(1.0),  # rad of play between the motor and the output shaft
    "load_torque": 0.0,   # N m, constant, opposing the motor
    # The sensor: a potentiometer on the output shaft.
    "sensor_dead_band": math.radians(10.0),  # rad: the gap in its track around +-pi
    "sensor_bias": 0.0,   # rad
    "noise_std": 0.002,   # rad, white Gaussian
    "quantization": 2.0 * math.pi / 16384,  # rad: a 14-bit converter over the turn
    # Integration.
    "substep": 1e-4,      # s: the sample is advanced in ceil(Ts / substep) equal substeps
}


def expm(m):
    """exp(m) for a small square matrix: scaling and squaring of the Taylor series."""
    n = len(m)
    squarings = 0
    norm = max(sum(abs(x) for x in row) for row in m)
    while norm > 0.5:
        norm /= 2.0
        squarings += 1
    scaled = [[x / 2.0 ** squarings for x in row] for row in m]
    result = [[float(i == j) for j in range(n)] for i in range(n)]
    term = [row[:] for row in result]
    for k in range(1, 25):
        term = [[sum(term[i][l] * scaled[l][j] for l in range(n)) / k for j in range(n)] for i in range(n)]
        result = [[r + t for r, t in zip(rr, tr)] for rr, tr in zip(result, term)]
    for _ in range(squarings):
        result = [[sum(result[i][l] * result[l][j] for l in range(n)) for j in range(n)] for i in range(n)]
    return result


def potentiometer(angle, gap):
    """A one-turn potentiometer: the angle within the turn, (-pi, pi]; in the gap of its track
    (width `gap`, centred on +-pi) the wiper reads the end of the track it is nearest."""
    if gap <= 0.0:
        return angle
    within = angle - 2.0 * math.pi * math.ceil((angle - math.pi) / (2.0 * math.pi))
    end = math.pi - gap / 2.0
    return max(-end, min(end, within))


class LabServo:
    def __init__(self, p, Ts, seed):
        self.p = p
        self.rng = random.Random(seed)
        self.steps = max(1, math.ceil(Ts / p["substep"]))
        h = Ts / self.steps
        La, Ra, Jm, Bm, Kb, Km = (p[k] for k in ("La", "Ra", "Jm", "Bm", "Kb", "Km"))
        # States angle, speed, current; inputs voltage and load torque (friction included), both
        # held over a substep:  d(angle) = speed;  Jm d(speed) = Km i - Bm speed - load;
        # La d(i) = v - Ra i - Kb speed.  The substep's exact zero-order hold is the matrix
        # exponential of the augmented system, so the stiff electrical pole (La / Ra = 0.4 ms)
        # is exact and only holding the friction over a substep is an approximation.
        phi = expm([[0.0, h, 0.0, 0.0, 0.0],
                    [0.0, -Bm / Jm * h, Km / Jm * h, 0.0, -h / Jm],
                    [0.0, -Kb / La * h, -Ra / La * h, h / La, 0.0],
                    [0.0, 0.0, 0.0, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 0.0, 0.0]])
        self.Ad = [row[:3] for row in phi[:3]]
        self.Bv = [row[3] for row in phi[:3]]
        self.Bl = [row[4] for row in phi[:3]]
        # While the rotor sticks its speed is 0 and the current is a first-order lag to v / Ra.
        self.stuck_decay = math.exp(-Ra / La * h)
        self.angle = self.speed = self.current = 0.0
        self.output = 0.0  # the output shaft, which the sensor sees

    def friction_on(self):
        return self.p["static"] > 0.0 or self.p["coulomb"] > 0.0

    def advance(self, u):
        """Holds the amplifier input u (V) for one sample."""
        p = self.p
        d = p["dead_zone"]
        v = math.copysign(max(abs(u) - d, 0.0), u)           # the amplifier's dead zone,
        v = max(-p["voltage_limit"], min(p["voltage_limit"], v))  # then its saturation
        Fs, Fc, ws, TL = p["static"], p["coulomb"], p["stribeck_speed"], p["load_torque"]
        Km, Ra, half_play = p["Km"], p["Ra"], p["backlash"] / 2.0
        friction_on = self.friction_on()
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = self.Ad
        b0, b1, b2 = self.Bv
        e0, e1, e2 = self.Bl
        decay, i_stall = self.stuck_decay, v / Ra
        angle, speed, current, output = self.angle, self.speed, self.current, self.output
        for _ in range(self.steps):
            friction = 0.0
            if friction_on:
                if speed == 0.0:
                    # Karnopp: at rest, friction balances the drive torque up to static friction.
                    drive = Km * current - TL
                    if abs(drive) <= Fs:
                        # It sticks: angle and speed (and so the output shaft) stay where they are,
                        # the current evolves at zero speed. (The built-in simulator evolves it by
                        # the whole motor's ZOH with the friction held at this substep's value and
                        # then puts angle and speed back: 1e-9 A apart, 1e-7 rad later on.)
                        current = i_stall + (current - i_stall) * decay
                        continue
                    friction = math.copysign(Fs, drive)  # breaks away against static friction
                else:
                    # Stribeck: from static at rest down to Coulomb at speed, against the motion.
                    friction = math.copysign(Fc + (Fs - Fc) * math.exp(-(speed / ws) ** 2), speed)
            load = TL + friction
            new_speed = a10 * angle + a11 * speed + a12 * current + b1 * v + e1 * load
            angle, current = (a00 * angle + a01 * speed + a02 * current + b0 * v + e0 * load,
                              a20 * angle + a21 * speed + a22 * current + b2 * v + e2 * load)
            if friction_on and speed * new_speed < 0.0:
                new_speed = 0.0  # friction cannot reverse the motion: it stops, the next substep decides
            speed = new_speed
            # Backlash, the play operator: the output shaft moves once the motor has taken up the play.
            output = max(angle - half_play, min(angle + half_play, output))
        self.angle, self.speed, self.current, self.output = angle, speed, current, output

    def measure(self):
        """The reading (rad): output shaft -> potentiometer track -> bias -> noise -> converter."""
        p = self.p
        y = potentiometer(self.output, p["sensor_dead_band"]) + p["sensor_bias"]
        if p["noise_std"] > 0.0:
            y += self.rng.gauss(0.0, p["noise_std"])
        q = p["quantization"]
        if q > 0.0:
            y = q * math.floor(y / q + 0.5)
        return y


def main():
    p = dict(PRESET)
    seed = 1
    args = sys.argv[1:]
    while args:
        key = args.pop(0)
        if key == "--seed" and args:
            seed = int(args.pop(0))
        elif key == "--set" and args and "=" in args[0]:
            name, value = args.pop(0).split("=", 1)
            if name not in p:
                sys.exit("lab_servo_plant.py: no parameter " + name + " (one of " + ", ".join(p) + ")")
            p[name] = float(value)
        else:
            sys.exit(__doc__)
    plant = LabServo(p, float(os.environ["SELFTUNE_TS"]), seed)
    print(repr(plant.measure()), flush=True)  # y(0)
    for line in sys.stdin:                    # one u per line; EOF: selftune is done
        plant.advance(float(line))
        print(repr(plant.measure()), flush=True)


if __name__ == "__main__":
    main()
