"""Safety between samples, checked from outside: an independent integrator and adversarial commands.

The shield's sampled-data rows (``shields.sampled``) promise that a pair whose barrier is >= 0 at a
sample keeps it >= 0, and so |dp| >= D_s, until the next sample, whatever the nominal command. This
module checks that promise the way a user would, without trusting the project's own dynamics: a
fourth-order Runge-Kutta integration of (11) on ``substeps`` sub-intervals of each held sample,
with the distance and the barrier evaluated at every sub-step, under the commands that break a
continuous-time shield (bang-bang, fresh random, sideways flips, straight at the nearest robot).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shields import CascadedCBFShield, ShieldConfig
from shields.barriers import cartesian, headway_rows

COMMANDS = ("bangbang", "random", "sideways", "nearest")


def rk4_step(states: np.ndarray, inputs: np.ndarray, dt: float, substeps: int, disturbance=None):
    """Integrate (11) with inputs (N, 2) and an additive w (N, 4) held for dt; returns the sub-step states.

    Shape (substeps + 1, N, 4), the first entry ``states``. Independent of ``safe_swarm_env.dynamics``
    (which integrates the same model in closed form): a numerical RK4 of x_dot = f(x) + g(x) u + w.
    """
    w = np.zeros(states.shape) if disturbance is None else disturbance
    h = dt / substeps

    def f(x):
        return np.stack(
            (
                x[:, 2] * np.cos(x[:, 3]) + w[:, 0],
                x[:, 2] * np.sin(x[:, 3]) + w[:, 1],
                inputs[:, 0] + w[:, 2],
                inputs[:, 1] + w[:, 3],
            ),
            axis=1,
        )

    out = np.empty((substeps + 1, *states.shape))
    out[0] = x = states
    for k in range(substeps):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        out[k + 1] = x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return out


def gaps(path: np.ndarray, config: ShieldConfig, obstacles=None):
    """Per sub-step: smallest |dp| - D_s over pairs, smallest |p - o| - D_s/2 - r, smallest barrier margin.

    The barrier margin is h - tau w_p with w_p the row's position-disturbance bound (2 |w_p| for a pair,
    |w_p| for an obstacle; 0 without a declared disturbance): the quantity the sampled-data rows keep >= 0.
    ``path`` (S, N, 4). Returns three arrays (S,), +inf where there is no such row.
    """
    w_pos = np.hypot(*config.disturbance[:2])
    s, n = path.shape[:2]
    i, j = np.triu_indices(n, k=1)
    pair = np.full(s, np.inf)
    clearance = np.full(s, np.inf)
    barrier = np.full(s, np.inf)
    for k in range(s):
        p, v = cartesian(path[k])
        if i.size:
            pair[k] = (np.hypot(*(p[i] - p[j]).T) - config.safe_distance).min()
        if obstacles is not None and obstacles.shape[0]:
            d = np.hypot(p[:, None, 0] - obstacles[None, :, 0], p[:, None, 1] - obstacles[None, :, 1])
            clearance[k] = (d - config.safe_distance / 2 - obstacles[None, :, 2]).min()
        rows = headway_rows(p, v, i, j, obstacles, config.safe_distance, config.headway)
        if len(rows):
            barrier[k] = (rows.h - config.headway * w_pos * np.where(rows.j >= 0, 2.0, 1.0)).min()
    return pair, clearance, barrier


def command(kind: str, states: np.ndarray, goals: np.ndarray, k: int, gain: float, rng: np.random.Generator):
    """An adversarial Cartesian command (N, 2) of magnitude ``gain`` at step k (see ``COMMANDS``)."""
    n = states.shape[0]
    p = states[:, :2]
    if kind == "random":
        angle = rng.uniform(-np.pi, np.pi, n)
        return gain * np.column_stack((np.cos(angle), np.sin(angle)))
    if kind == "bangbang":
        d = goals - p
    else:
        dp = p[:, None, :] - p[None, :, :]
        dist = np.hypot(dp[..., 0], dp[..., 1]) + np.diag(np.full(n, np.inf))
        d = p[np.argmin(dist, axis=1)] - p if n > 1 else goals - p  # towards the nearest robot
        if kind == "sideways":
            d = np.column_stack((-d[:, 1], d[:, 0]))
    unit = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
    sign = (-1.0) ** k if kind in ("bangbang", "sideways") else 1.0
    return sign * gain * unit


def safe_start(rng: np.random.Generator, n: int, config: ShieldConfig, side: float, obstacles=None, tries: int = 2000):
    """States (N, 4) in a square of ``side`` inside the safe set: every pair and obstacle row at a distance at
    least its keep distance and with h >= tau w_p (``gaps``). Every 100 failed draws the square widens by 10% and
    the speeds' range halves (a long headway at a high speed needs room)."""
    for attempt in range(tries):
        side = side * 1.1 if attempt and attempt % 100 == 0 else side
        xy = rng.uniform(-side / 2, side / 2, (n, 2))
        v = rng.uniform(-config.v_max, config.v_max, n) * 0.5 ** (attempt // 100)
        phi = rng.uniform(-np.pi, np.pi, n)
        states = np.column_stack((xy, v, phi))
        pair, clearance, barrier = gaps(states[None], config, obstacles)
        if min(pair[0], clearance[0]) >= 0 and barrier[0] >= 0:
            return states
    raise ValueError(f"no safe start of {n} robots in a {side:.3g} m square after {tries} tries")


@dataclass
class Episode:
    """What one adversarial episode showed; ``min_*`` over every sub-step of every step."""

    steps: int = 0
    robot_steps: int = 0
    exact_steps: int = 0  # QP2 exact and every row's barrier margin >= 0 at the sample: the guarantee applies
    min_pair_gap: float = np.inf  # min |dp| - D_s
    min_clearance: float = np.inf  # min |p - o| - D_s/2 - r
    min_barrier: float = np.inf  # min h - tau w_p (``gaps``)
    min_gap_when_guaranteed: float = np.inf  # min |dp| - D_s over the periods that started with the guarantee
    min_barrier_when_guaranteed: float = np.inf  # min h - tau w_p over those periods
    statuses: dict = field(default_factory=dict)


def run_episode(
    config: ShieldConfig,
    kind: str,
    gain: float,
    states: np.ndarray,
    steps: int,
    rng: np.random.Generator,
    obstacles=None,
    substeps: int = 10,
    disturbance: float = 0.0,
) -> Episode:
    """Drive ``states`` through the shield with ``kind`` commands of ``gain`` a_max for ``steps`` samples.

    ``disturbance``: each step draws w uniformly in +-disturbance per component, adversarially signed
    to push every robot towards its nearest neighbour (0: none).
    """
    shield = CascadedCBFShield(config)
    goals = -states[:, :2] + rng.normal(0, 0.1, states[:, :2].shape)
    out = Episode()
    for k in range(steps):
        u_nominal = command(kind, states, goals, k, gain * config.a_max, rng)
        u, info = shield.filter(states, u_nominal, obstacles)
        w = None
        if disturbance:
            towards = command("nearest", states, goals, 0, 1.0, rng)
            w = np.zeros(states.shape)
            w[:, :2] = disturbance * np.sign(towards)
            w[:, 2:] = disturbance * rng.choice((-1.0, 1.0), (states.shape[0], 2))
        path = rk4_step(states, u, config.dt, substeps, w)
        pair, clearance, barrier = gaps(path, config, obstacles)
        status = info["qp2_status"]
        out.statuses[status] = out.statuses.get(status, 0) + 1
        out.steps += 1
        out.robot_steps += states.shape[0]
        out.min_pair_gap = min(out.min_pair_gap, pair.min())
        out.min_clearance = min(out.min_clearance, clearance.min())
        out.min_barrier = min(out.min_barrier, barrier.min())
        if status == "optimal" and barrier[0] >= 0 and min(pair[0], clearance[0]) >= 0:
            out.exact_steps += 1
            out.min_gap_when_guaranteed = min(out.min_gap_when_guaranteed, pair.min(), clearance.min())
            out.min_barrier_when_guaranteed = min(out.min_barrier_when_guaranteed, barrier.min())
        states = path[-1]
        states[:, 3] = (states[:, 3] + np.pi) % (2 * np.pi) - np.pi
    return out
