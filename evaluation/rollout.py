"""Closed-loop rollouts of nominal policy -> shield -> dynamics, without the RL environment.

Used by the paper reproductions, the benchmarks and the tests.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from safe_swarm_env import dynamics
from safe_swarm_env.scenarios import Scenario
from shields import CascadedCBFShield, DeadlockResolver, ShieldConfig, feedback_linearize
from shields.unicycle import clip_to_limits

SHIELD_MODES = ("cascaded", "fl_qp2", "decentralized", "none")


@dataclass(frozen=True)
class Trajectory:
    """Arrays of one rollout, T steps, N robots, M rows (pairs then obstacle rows)."""

    states: np.ndarray  # (T + 1, N, 4)
    inputs: np.ndarray  # (T, N, 2) applied [a, omega]
    nominal: np.ndarray  # (T, N, 2) Cartesian nominal acceleration
    barriers: np.ndarray  # (T + 1, M) headway barrier (14) of every row, evaluated on the states
    pairs: np.ndarray  # (M, 2) [i, j], j = -1 for an obstacle row
    min_distance: np.ndarray  # (T + 1,) closest robot pair [m]
    min_clearance: np.ndarray  # (T + 1,) closest robot-obstacle surface distance minus D_s/2 [m]
    qp1_status: list
    qp2_status: list
    intervention: np.ndarray  # (T, N) |u - FL(u_nominal)|
    solve_time: np.ndarray  # (T,) seconds per shield call
    dt: float


def measure(states, obstacles, config: ShieldConfig):
    """Headway barrier per row, closest pair distance and obstacle clearance of states (N, 4)."""
    from shields.barriers import cartesian, headway_rows

    positions, velocities = cartesian(states)
    n = states.shape[0]
    i, j = np.triu_indices(n, k=1)
    rows = headway_rows(positions, velocities, i, j, obstacles, config.safe_distance, config.headway)
    gaps = np.hypot(*(positions[i] - positions[j]).T)
    min_distance = float(gaps.min(initial=np.inf))
    clearance = np.inf
    if obstacles is not None and obstacles.shape[0]:
        d = np.hypot(*(positions[:, None, :] - obstacles[None, :, :2]).transpose(2, 0, 1))
        clearance = float((d - obstacles[None, :, 2] - config.safe_distance / 2).min())
    return rows, min_distance, clearance


def rollout(
    scenario: Scenario,
    policy: Callable[[np.ndarray], np.ndarray],
    config: ShieldConfig,
    shield: str = "cascaded",
    steps: int = 1000,
    disturbance: Callable[[np.ndarray], np.ndarray] | None = None,
    resolve_deadlocks: bool = False,
) -> Trajectory:
    """Run ``steps`` periods: policy(states) -> shield (or plain FL + limits) -> exact dynamics.

    ``resolve_deadlocks`` wraps the shield in ``shields.DeadlockResolver`` (right-hand detours).
    """
    if shield not in SHIELD_MODES:
        raise ValueError(f"shield must be one of {SHIELD_MODES}, got {shield!r}")
    if scenario.safe_distance is not None:
        config = replace(config, safe_distance=scenario.safe_distance)
    if shield != "none":
        config = replace(config, mode=shield)
    filt = CascadedCBFShield(config)
    if resolve_deadlocks:
        filt = DeadlockResolver(filt)
    obstacles = scenario.obstacles if scenario.obstacles.shape[0] else None
    states = scenario.states.copy()
    history, inputs, nominal, barriers = [states], [], [], []
    min_distance, clearance, s1, s2, interv, times = [], [], [], [], [], []
    rows, dmin, clr = measure(states, obstacles, config)
    barriers.append(rows.h)
    min_distance.append(dmin)
    clearance.append(clr)
    for _ in range(steps):
        u_nom = policy(states)
        if shield == "none":
            u = clip_to_limits(states, feedback_linearize(states, u_nom, config), config)
            info = {
                "qp1_status": "skipped",
                "qp2_status": "skipped",
                "intervention": np.zeros(len(u)),
                "solve_time": {"total": 0.0},
            }
        else:
            u, info = filt.filter(states, u_nom, obstacles)
        w = disturbance(states) if disturbance is not None else None
        states = dynamics.step(states, u, config.dt, w)
        rows, dmin, clr = measure(states, obstacles, config)
        history.append(states)
        inputs.append(u)
        nominal.append(u_nom)
        barriers.append(rows.h)
        min_distance.append(dmin)
        clearance.append(clr)
        s1.append(info["qp1_status"])
        s2.append(info["qp2_status"])
        interv.append(info["intervention"])
        times.append(info["solve_time"]["total"])
    return Trajectory(
        states=np.array(history),
        inputs=np.array(inputs),
        nominal=np.array(nominal),
        barriers=np.array(barriers),
        pairs=np.stack([rows.i, rows.j], axis=1),
        min_distance=np.array(min_distance),
        min_clearance=np.array(clearance),
        qp1_status=s1,
        qp2_status=s2,
        intervention=np.array(interv),
        solve_time=np.array(times),
        dt=config.dt,
    )
