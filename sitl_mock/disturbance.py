"""External force and torque disturbances d1 [N] (NED) and d2 [N m] (body) of eq. (1).

A disturbance is a base model (``none``, ``paper`` = eq. (37)-(38), ``wind`` = a
constant force, ``gusts`` = random gusts from a seed) plus any number of discrete
gusts, packed into one float array so that the compiled plant can evaluate it at
every Runge-Kutta stage.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from companion.jit import njit

NONE, PAPER, WIND = 0, 1, 2
MODELS = ("none", "paper", "wind", "gusts")

# Packed layout: [base, force_scale, torque_scale, wind_x, wind_y, wind_z, n_gusts,
#                 then per gust: t_start, duration, fx, fy, fz, tx, ty, tz]
_HEADER = 7
_GUST = 8


@njit(cache=True)
def disturbance_into(packed, t, out):
    """Write d1 [N] in NED into out[0:3] and d2 [N m] in body FRD into out[3:6], at time t [s]."""
    for j in range(6):
        out[j] = 0.0
    base = int(packed[0])
    if base == PAPER:
        wave = np.sin(np.pi * t / 10.0) + np.sin(np.pi * t / 100.0)
        for j in range(3):
            out[j] = wave * 0.1 * packed[1]
            out[3 + j] = wave * 0.01 * packed[2]
    elif base == WIND:
        for j in range(3):
            out[j] = packed[3 + j]
    n = int(packed[6])
    for i in range(n):
        k = _HEADER + _GUST * i
        t0, dur = packed[k], packed[k + 1]
        if t0 <= t < t0 + dur:
            shape = 0.5 * (1.0 - np.cos(2.0 * np.pi * (t - t0) / dur))
            for j in range(6):
                out[j] += shape * packed[k + 2 + j]


@njit(cache=True)
def disturbance_at(packed, t):
    """Force d1 [N] in NED and torque d2 [N m] in body FRD at time t [s]."""
    out = np.empty(6)
    disturbance_into(packed, t, out)
    return out[:3].copy(), out[3:].copy()


@dataclass(frozen=True)
class Gust:
    """A (1 - cos) gust starting at ``t_start`` [s] lasting ``duration`` [s], peak force/torque."""

    t_start: float
    duration: float
    force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)


class Disturbance:
    """d1, d2 of eq. (1) as a function of time."""

    def __init__(self, model: str = "paper", *, scale: float = 1.0,
                 wind: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 gusts: tuple[Gust, ...] = (), seed: int = 0,
                 gust_force: float = 0.5, gust_rate: float = 0.2, duration: float = 120.0):
        if model not in MODELS:
            raise ValueError(f"disturbance must be one of {', '.join(MODELS)}, got {model!r}")
        gusts = list(gusts)
        if model == "gusts":
            gusts += random_gusts(seed, gust_force, gust_rate, duration)
        base = {"none": NONE, "paper": PAPER, "wind": WIND, "gusts": NONE}[model]
        self.model = model
        self.scale = float(scale)
        packed = [float(base), self.scale, self.scale, *map(float, wind), float(len(gusts))]
        for g in gusts:
            packed += [g.t_start, max(g.duration, 1e-3), *g.force, *g.torque]
        self.packed = np.array(packed, dtype=np.float64)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(d1 [N] NED, d2 [N m] body) at time t [s]."""
        return disturbance_at(self.packed, float(t))

    def with_gust(self, gust: Gust) -> "Disturbance":
        """A copy with one more gust."""
        other = object.__new__(Disturbance)
        other.model, other.scale = self.model, self.scale
        packed = self.packed.copy()
        packed[6] += 1
        other.packed = np.concatenate(
            [packed, [gust.t_start, max(gust.duration, 1e-3), *gust.force, *gust.torque]])
        return other


def random_gusts(seed: int, force: float, rate: float, duration: float) -> list[Gust]:
    """Poisson-timed gusts of random direction, peak force up to ``force`` [N]."""
    rng = np.random.default_rng(seed)
    gusts, t = [], 0.0
    while rate > 0.0:
        t += rng.exponential(1.0 / rate)
        if t >= duration:
            break
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        peak = force * rng.uniform(0.3, 1.0)
        gusts.append(Gust(t, rng.uniform(0.5, 2.0), tuple(peak * direction),
                          tuple(0.02 * peak * rng.normal(size=3))))
    return gusts
