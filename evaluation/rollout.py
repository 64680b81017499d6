"""Closed-loop rollouts of nominal policy -> shield -> dynamics, without the RL environment.

Used by the paper reproductions, the campaigns, the benchmarks and the tests. The loop itself is the
env's (``safe_swarm_env.core.closed_loop_step`` with B = 1); this module adds the policy on states and
the per-sample measurements of a trajectory.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace

import numpy as np

from safe_swarm_env.core import ActuatorLag, SingleSwarm, closed_loop_step
from safe_swarm_env.parallel_env import UnshieldedFilter
from safe_swarm_env.scenarios import Scenario
from shields import CascadedCBFShield, DeadlockResolver, ShieldConfig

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


def scene_shield(
    scenario: Scenario, config: ShieldConfig, shield: str = "cascaded", resolve_deadlocks: bool = False
) -> tuple[ShieldConfig, Callable]:
    """The config of a scene (its own ``safe_distance`` if it has one, ``mode=shield``) and its command filter.

    ``shield="none"`` is FL and the actuator box (``UnshieldedFilter``); ``resolve_deadlocks`` wraps the
    shield in ``shields.DeadlockResolver`` (right-hand detours). The filter maps (states (N, 4),
    u_nominal (N, 2), obstacles (M, 3) | None) to ([a, omega] (N, 2), info).
    """
    if shield not in SHIELD_MODES:
        raise ValueError(f"shield must be one of {SHIELD_MODES}, got {shield!r}")
    if scenario.safe_distance is not None:
        config = replace(config, safe_distance=scenario.safe_distance)
    if shield == "none":
        return config, UnshieldedFilter(config, scenario.n_agents)
    config = replace(config, mode=shield)
    filt = CascadedCBFShield(config)
    return config, (DeadlockResolver(filt) if resolve_deadlocks else filt).filter


def closed_loop(
    scenario: Scenario,
    policy: Callable[[np.ndarray], np.ndarray],
    command_filter: Callable,
    dt: float,
    steps: int,
    disturbance: Callable[[np.ndarray], np.ndarray] | None = None,
    disturbance_steps: int | None = None,
    lag_time: float | None = None,
    noise: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, dict]]:
    """Yield (states (N, 4) after, applied u (N, 2), u_nominal (N, 2), filter info) for ``steps`` periods.

    One swarm of ``core.closed_loop_step``: ``policy`` and the filter see the states plus
    ``noise(states) -> (N, 4)`` if given; ``disturbance(states) -> (N, 4)`` is the additive w on
    x_dot (for the first ``disturbance_steps`` only, if given); ``lag_time`` [s] adds the actuator lag.
    """
    obstacles = scenario.obstacles[None] if scenario.obstacles.shape[0] else None  # (1, M, 3)
    batch_filter = SingleSwarm(command_filter)
    lag = ActuatorLag(dt, lag_time) if lag_time is not None else None
    states = scenario.states.copy()[None]  # (1, N, 4)
    held = np.zeros((1, scenario.n_agents, 2))
    for k in range(steps):
        observed = None if noise is None else states + noise(states[0])[None]
        u_nominal = policy(states[0] if observed is None else observed[0])
        w = None
        if disturbance is not None and (disturbance_steps is None or k < disturbance_steps):

            def w(true_states):
                return disturbance(true_states[0])[None]

        states, held, info = closed_loop_step(
            batch_filter, states, u_nominal[None], obstacles, dt, lag, held, w, observed
        )
        yield states[0], held[0], u_nominal, info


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
    config, filt = scene_shield(scenario, config, shield, resolve_deadlocks)
    obstacles = scenario.obstacles if scenario.obstacles.shape[0] else None
    states = scenario.states.copy()
    history, inputs, nominal, barriers = [states], [], [], []
    min_distance, clearance, s1, s2, interv, times = [], [], [], [], [], []
    rows, dmin, clr = measure(states, obstacles, config)
    barriers.append(rows.h)
    min_distance.append(dmin)
    clearance.append(clr)
    for states, u, u_nom, info in closed_loop(scenario, policy, filt, config.dt, steps, disturbance):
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
