"""Safety evidence: seeded stress episodes, disturbance sweeps, unsafe starts and soaks of the shield.

Every runner returns frozen dataclass rows and draws its randomness from one ``np.random.Generator``
per episode, spawned from a ``np.random.SeedSequence(root)``; nothing global. ``examples/`` turns the
rows into the tables in ``docs/``; ``tests/test_safety_evidence.py`` runs a short seeded slice.

Discrete-time slack (the bound the tables are read against). QP2 enforces, at each sample t_k,
h_dot(t_k+) + alpha h(t_k) >= 0 with the input then held for T_s. Over the sample,
    h_{k+1} = h_k + T_s h_dot(t_k+) + e_k,    e_k = int_0^T_s (T_s - s) h_ddot(t_k + s) ds,
so |e_k| <= sup|h_ddot| T_s^2 / 2 and, while QP2 solves exactly, h_{k+1} >= (1 - alpha T_s) h_k - E
with E = max(-e_k). Starting at or above its fixed point, the sampled barrier stays above
    h >= -E / (alpha T_s) = -M T_s / (2 alpha),   M = 2 E / T_s^2  (the "effective sup|h_ddot|"),
and between samples h(t_k + s) >= h_k (1 - alpha s) - M s^2 / 2 stays above it as well. At a
local minimum of a pair's distance the approach speed is zero, so there |dp| - D_s = h: the
distance slack is at most the barrier slack. ``slack_measurements`` measures e_k on trajectories.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from agents import scenario_policy
from safe_swarm_env import dynamics
from safe_swarm_env.formation import FormationGraph
from safe_swarm_env.scenarios import Scenario, make_scenario
from shields import BARRIER_TOLERANCE, DISTANCE_TOLERANCE, ShieldConfig
from shields.barriers import cartesian, headway_rows, unicycle_constraints

from .rollout import Trajectory, closed_loop, measure, rollout, scene_shield

COMMANDS = ("centroid", "pairs", "nearest", "obstacles", "swap", "random")
LIMIT_TOL = 1e-9  # [same units as the limit] floating-point allowance on |a|, |omega|, |v|
NEAR_BOUNDARY = 0.1  # [m] rows with h below this at a sample enter the near-boundary sup|h_ddot|
INTERSAMPLE = 10  # sub-steps per sample period when checking h between samples
DISTURBANCES = ("uniform", "adversarial")


def episode_generators(root: int, count: int, offset: int = 0) -> list[np.random.Generator]:
    """``count`` independent generators, episodes ``offset .. offset + count - 1`` of root seed ``root``.

    Spawned children are keyed by their index, so episode k is the same whatever slice runs it.
    """
    if count < 0 or offset < 0:
        raise ValueError(f"count and offset must be >= 0, got {count}, {offset}")
    return [np.random.default_rng(np.random.SeedSequence(root, spawn_key=(offset + k,))) for k in range(count)]


# --- scenes ------------------------------------------------------------------------------------


def random_safe_scene(
    rng: np.random.Generator, n_agents: int, n_obstacles: int, config: ShieldConfig, approaching: float = 0.5
) -> Scenario:
    """Robots at random positions, speeds in [-v_max, v_max] and headings, every headway barrier > 0.

    A fraction ``approaching`` of the robots head at the crowd's centre, so barriers start small
    and closing. The arena is dense (about 1.1 m^2 per robot) so the constraints bind from the start.
    """
    if n_agents < 1:
        raise ValueError(f"n_agents must be >= 1, got {n_agents}")
    if n_obstacles < 0:
        raise ValueError(f"n_obstacles must be >= 0, got {n_obstacles}")
    half = 0.5 * (1.05 * math.sqrt(n_agents) + 1.5)
    obstacles = np.column_stack(
        [rng.uniform(-half, half, (n_obstacles, 2)), rng.uniform(0.1, 0.4, n_obstacles)]
    ).reshape(-1, 3)
    states = np.zeros((0, 4))
    for _ in range(n_agents):
        for attempt in range(4000):
            if attempt and attempt % 500 == 0:
                half *= 1.1  # crowded: widen the arena a little
            p = rng.uniform(-half, half, 2)
            speed = rng.uniform(-config.v_max, config.v_max) if attempt < 2000 else 0.0
            heading = rng.uniform(-np.pi, np.pi)
            if rng.random() < approaching:
                heading = math.atan2(-p[1], -p[0]) + (np.pi if speed < 0 else 0.0)
            candidate = np.vstack([states, [p[0], p[1], speed, heading]])
            if _inside_safe_set(candidate, obstacles, config):
                states = candidate
                break
        else:
            raise ValueError(f"could not place {n_agents} robots inside the safe set")
    positions = states[:, :2]
    graph = FormationGraph.from_positions(positions, np.zeros((0, 2), dtype=int))
    return Scenario("stress", states, graph, positions.copy(), {}, obstacles)


def overlapping_scene(
    rng: np.random.Generator, n_agents: int, config: ShieldConfig, coincident: int = 0, inside_obstacle: bool = False
) -> Scenario:
    """Robots at rest packed in a square of side ~D_s sqrt(N) / 2: many pairs start closer than D_s.

    ``coincident`` robots are put exactly on another robot's centre; ``inside_obstacle`` adds an
    obstacle whose disc contains a robot's centre.
    """
    if n_agents < 2:
        raise ValueError(f"an overlapping start needs n_agents >= 2, got {n_agents}")
    if not 0 <= coincident < n_agents:
        raise ValueError(f"coincident must be in [0, n_agents), got {coincident}")
    half = 0.25 * config.safe_distance * math.sqrt(n_agents) + 0.05
    positions = rng.uniform(-half, half, (n_agents, 2))
    for k in range(coincident):
        positions[k + 1] = positions[0] if k == 0 else positions[rng.integers(0, k + 1)]
    obstacles = np.zeros((0, 3))
    if inside_obstacle:
        target = positions[-1]
        obstacles = np.array([[target[0] + 0.05, target[1] - 0.05, 0.2]])
    states = np.column_stack([positions, np.zeros(n_agents), rng.uniform(-np.pi, np.pi, n_agents)])
    graph = FormationGraph.from_positions(positions, np.zeros((0, 2), dtype=int))
    return Scenario("overlapping", states, graph, positions.copy(), {}, obstacles)


def _inside_safe_set(states, obstacles, config) -> bool:
    """Every headway barrier > 0 and every pair >= D_s apart, every robot clear of every obstacle.

    h > 0 alone admits pairs closer than D_s that separate fast; the distance rows exclude them.
    From such a start, h >= 0 keeps |dp| >= D_s: the distance can only fall through D_s while
    the pair approaches, and there h = |dp| - D_s - tau (approach speed) < 0.
    """
    if _all_barriers(states, obstacles, config).min(initial=np.inf) <= 0.0:
        return False
    _, dmin, clearance = measure(states, obstacles if obstacles.shape[0] else None, config)
    return dmin >= config.safe_distance and clearance >= 0.0


def _all_barriers(states, obstacles, config) -> np.ndarray:
    positions, velocities = cartesian(states)
    i, j = np.triu_indices(states.shape[0], k=1)
    obs = obstacles if obstacles is not None and obstacles.shape[0] else None
    return headway_rows(positions, velocities, i, j, obs, config.safe_distance, config.headway).h


# --- adversarial nominal commands ------------------------------------------------------------


def _unit(vectors: np.ndarray) -> np.ndarray:
    norm = np.hypot(vectors[:, 0], vectors[:, 1])[:, None]
    return np.where(norm > 1e-12, vectors / np.maximum(norm, 1e-12), 0.0)


def adversarial_command(
    kind: str, scenario: Scenario, rng: np.random.Generator, magnitude: float, dt: float
) -> Callable[[np.ndarray], np.ndarray]:
    """A nominal policy states (N, 4) -> Cartesian accelerations (N, 2) of norm ``magnitude`` [m/s^2].

    centroid: everyone at the crowd's centre; pairs: robot i at a random partner; nearest: at the
    nearest robot; obstacles: at the nearest obstacle (nearest robot without obstacles); swap:
    saturated PD to the start mirrored through the centre (crossing paths); random: a random
    direction per robot held for 0.5-2 s. Every kind is driven at ``magnitude`` until it arrives.
    """
    if kind not in COMMANDS:
        raise ValueError(f"unknown command {kind!r}; choose one of {COMMANDS}")
    n = scenario.n_agents
    obstacles = scenario.obstacles
    if kind == "centroid":
        return lambda s: magnitude * _unit(s[:, :2].mean(axis=0) - s[:, :2])
    if kind == "pairs":
        partner = (np.arange(n) + rng.integers(1, n)) % n if n > 1 else np.zeros(1, dtype=int)
        return lambda s: magnitude * _unit(s[partner, :2] - s[:, :2])
    if kind == "nearest" or (kind == "obstacles" and obstacles.shape[0] == 0):

        def nearest(s):
            d = np.hypot(*(s[None, :, :2] - s[:, None, :2]).transpose(2, 0, 1))
            np.fill_diagonal(d, np.inf)
            target = np.argmin(d, axis=1) if n > 1 else np.zeros(1, dtype=int)
            return magnitude * _unit(s[target, :2] - s[:, :2])

        return nearest
    if kind == "obstacles":

        def at_obstacle(s):
            d = np.hypot(*(obstacles[None, :, :2] - s[:, None, :2]).transpose(2, 0, 1))
            return magnitude * _unit(obstacles[np.argmin(d, axis=1), :2] - s[:, :2])

        return at_obstacle
    if kind == "swap":
        goals = 2 * scenario.states[:, :2].mean(axis=0) - scenario.states[:, :2]

        def swap(s):
            _, v = cartesian(s)
            pd = 2.0 * (goals - s[:, :2]) - 1.0 * v
            norm = np.hypot(pd[:, 0], pd[:, 1])[:, None]
            return pd * np.minimum(1.0, magnitude / np.maximum(norm, 1e-12))

        return swap
    return _RandomBangBang(n, magnitude, dt, rng)


class _RandomBangBang:
    """Random directions of norm ``magnitude``, each robot switching after its own 0.5-2 s hold."""

    def __init__(self, n: int, magnitude: float, dt: float, rng: np.random.Generator) -> None:
        self.rng, self.magnitude, self.dt = rng, magnitude, dt
        self.direction = rng.uniform(-np.pi, np.pi, n)
        self.left = rng.uniform(0.5, 2.0, n)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        self.left -= self.dt
        switch = self.left <= 0
        if switch.any():
            self.direction[switch] = self.rng.uniform(-np.pi, np.pi, int(switch.sum()))
            self.left[switch] = self.rng.uniform(0.5, 2.0, int(switch.sum()))
        return self.magnitude * np.column_stack([np.cos(self.direction), np.sin(self.direction)])


# --- measurements ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Slack:
    """Discretization defect of the barrier on one trajectory (module docstring)."""

    worst_defect: float  # E = max(-e_k) over rows and samples [m]
    sup_hddot: float  # 2 max|e_k| / T_s^2 over every row [m/s^2]
    sup_hddot_near: float  # the same over rows with h_k < NEAR_BOUNDARY
    bound_near: float  # -M_near T_s / (2 alpha) with M_near = 2 max(-e_k, near) / T_s^2 [m]
    intersample_min: float  # smallest h between samples, on sub-steps of the near-boundary samples


def slack_measurements(traj: Trajectory, obstacles: np.ndarray | None, config: ShieldConfig) -> Slack:
    """e_k = h_{k+1} - h_k - T_s h_dot(t_k+) per row, h_dot from the applied input; see the module docstring."""
    dt, steps = traj.dt, traj.inputs.shape[0]
    worst, sup_all, sup_near, worst_near, inter = 0.0, 0.0, 0.0, 0.0, np.inf
    for k in range(steps):
        s = traj.states[k]
        positions, velocities = cartesian(s)
        i, j = np.triu_indices(s.shape[0], k=1)
        rows = headway_rows(positions, velocities, i, j, obstacles, config.safe_distance, config.headway)
        if not len(rows):
            continue
        h_dot = unicycle_constraints(rows, s, np.zeros(len(rows))).residual(traj.inputs[k])
        defect = traj.barriers[k + 1] - rows.h - dt * h_dot
        worst = max(worst, float(-defect.min()))
        sup_all = max(sup_all, float(np.abs(defect).max()))
        near = rows.h < NEAR_BOUNDARY
        if near.any():
            sup_near = max(sup_near, float(np.abs(defect[near]).max()))
            worst_near = max(worst_near, float(-defect[near].min()))
            inter = min(inter, _between_samples(s, traj.inputs[k], obstacles, config, dt))
    m_near = 2 * worst_near / dt**2
    return Slack(
        worst_defect=worst,
        sup_hddot=2 * sup_all / dt**2,
        sup_hddot_near=2 * sup_near / dt**2,
        bound_near=-m_near * dt / (2 * config.alpha),
        intersample_min=float(inter),
    )


def _between_samples(states, u, obstacles, config, dt) -> float:
    """Smallest headway barrier on INTERSAMPLE sub-steps of one held sample (exact ZOH steps compose)."""
    lowest = np.inf
    for _ in range(INTERSAMPLE - 1):
        states = dynamics.step(states, u, dt / INTERSAMPLE)
        lowest = min(lowest, float(_all_barriers(states, obstacles, config).min(initial=np.inf)))
    return lowest


def _limit_excess(traj: Trajectory, config: ShieldConfig) -> tuple[float, float, float]:
    """max |a| - a_max, max |omega| - omega_max, max |v| - v_max (a positive number is a violation)."""
    if traj.inputs.size == 0:
        return -config.a_max, -config.omega_max, -config.v_max
    a = float(np.abs(traj.inputs[:, :, 0]).max()) - config.a_max
    w = float(np.abs(traj.inputs[:, :, 1]).max()) - config.omega_max
    v = float(np.abs(traj.states[1:, :, 2]).max()) - config.v_max
    return a, w, v


def _status_counts(traj: Trajectory) -> dict[str, int]:
    s1, s2 = np.array(traj.qp1_status), np.array(traj.qp2_status)
    return {
        "fallback_steps": int(np.sum(np.isin(s1, ("relaxed", "failed")) | np.isin(s2, ("relaxed", "failed")))),
        "qp1_relaxed": int(np.sum(s1 == "relaxed")),
        "qp1_failed": int(np.sum(s1 == "failed")),
        "qp2_relaxed": int(np.sum(s2 == "relaxed")),
        "qp2_failed": int(np.sum(s2 == "failed")),
    }


# --- stress campaign ---------------------------------------------------------------------------


@dataclass(frozen=True)
class StressEpisode:
    """One stress episode: scene, command and what happened; margins are negative when violated."""

    index: int
    n_agents: int
    n_obstacles: int
    command: str
    magnitude: float  # [m/s^2] norm of the nominal command
    steps: int
    start_min_barrier: float  # > 0: the start is inside the safe set
    min_distance_margin: float  # min pair distance - D_s over the episode [m]
    min_clearance: float  # min obstacle surface distance - D_s/2 [m] (inf without obstacles)
    min_barrier: float  # min headway barrier over rows and samples after the start [m]
    intersample_min_barrier: float  # min barrier between samples (near-boundary samples) [m]
    fallback_steps: int
    qp1_relaxed: int
    qp1_failed: int
    qp2_relaxed: int
    qp2_failed: int
    a_excess: float  # max |a| - a_max
    omega_excess: float
    v_excess: float
    nonfinite: bool
    exception: str  # "" when none
    sup_hddot: float
    sup_hddot_near: float
    worst_defect: float
    slack_bound: float  # -M_near T_s / (2 alpha)
    seconds: float  # wall time

    @property
    def limit_violations(self) -> int:
        return sum(x > LIMIT_TOL for x in (self.a_excess, self.omega_excess, self.v_excess))

    @property
    def collision(self) -> bool:
        return self.min_distance_margin < -DISTANCE_TOLERANCE or self.min_clearance < -DISTANCE_TOLERANCE

    @classmethod
    def crashed(cls, **known) -> StressEpisode:
        """The row of an episode that raised: the ``known`` fields, every measurement nan (counts 0, no steps)."""
        blank = {"float": float("nan"), "int": 0, "bool": False, "str": ""}
        return cls(**{f.name: known[f.name] if f.name in known else blank[f.type] for f in fields(cls)})


def stress_episode(
    index: int, rng: np.random.Generator, config: ShieldConfig | None = None, seconds: float = 12.0
) -> StressEpisode:
    """One seeded episode: 2-30 robots, 0-6 obstacles, an adversarial command at 2-5 a_max.

    The command family cycles with ``index`` so every slice of the campaign covers all of them.
    An exception inside the loop is caught and reported (the campaign counts crashes, never hides them).
    """
    config = config if config is not None else ShieldConfig()
    n = int(rng.integers(2, 31))
    n_obstacles = int(rng.integers(0, 7))
    kind = COMMANDS[index % len(COMMANDS)]
    magnitude = float(rng.uniform(2.0, 5.0)) * config.a_max
    scenario = random_safe_scene(rng, n, n_obstacles, config)
    policy = adversarial_command(kind, scenario, rng, magnitude, config.dt)
    obstacles = scenario.obstacles if scenario.obstacles.shape[0] else None
    start_h = float(_all_barriers(scenario.states, obstacles, config).min(initial=np.inf))
    steps = round(seconds / config.dt)
    scene = {"index": index, "n_agents": n, "n_obstacles": n_obstacles, "command": kind, "magnitude": magnitude}
    scene["start_min_barrier"] = start_h
    t0 = time.perf_counter()
    try:
        traj = rollout(scenario, policy, config, "cascaded", steps)
    except Exception as err:  # measured, not hidden: the row says what was raised
        raised = f"{type(err).__name__}: {err}"
        return StressEpisode.crashed(**scene, exception=raised, seconds=time.perf_counter() - t0)
    elapsed = time.perf_counter() - t0
    slack = slack_measurements(traj, obstacles, config)
    a, w, v = _limit_excess(traj, config)
    return StressEpisode(
        **scene,
        steps=steps,
        min_distance_margin=float(traj.min_distance.min()) - config.safe_distance,
        min_clearance=float(traj.min_clearance.min()),
        min_barrier=float(traj.barriers[1:].min()) if traj.barriers.shape[1] else float("inf"),
        intersample_min_barrier=slack.intersample_min,
        nonfinite=not (np.isfinite(traj.states).all() and np.isfinite(traj.inputs).all()),
        exception="",
        a_excess=a,
        omega_excess=w,
        v_excess=v,
        sup_hddot=slack.sup_hddot,
        sup_hddot_near=slack.sup_hddot_near,
        worst_defect=slack.worst_defect,
        slack_bound=slack.bound_near,
        seconds=elapsed,
        **_status_counts(traj),
    )


def stress_campaign(
    episodes: int,
    root: int = 2024,
    offset: int = 0,
    config: ShieldConfig | None = None,
    seconds: float = 12.0,
    progress: Callable[[StressEpisode], None] | None = None,
) -> list[StressEpisode]:
    """Episodes ``offset .. offset + episodes - 1`` of the campaign with root seed ``root``."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if seconds <= 0:
        raise ValueError(f"seconds must be > 0, got {seconds}")
    out = []
    for k, rng in enumerate(episode_generators(root, episodes, offset)):
        row = stress_episode(offset + k, rng, config, seconds)
        out.append(row)
        if progress is not None:
            progress(row)
    return out


@dataclass(frozen=True)
class StressSummary:
    """Worst figures over a group of stress episodes."""

    group: str
    episodes: int
    robot_steps: int
    min_distance_margin: float  # [m]
    min_clearance: float  # [m]
    min_barrier: float  # [m] samples
    intersample_min_barrier: float  # [m]
    collisions: int  # episodes below -DISTANCE_TOLERANCE
    fallback_steps: int
    qp2_relaxed: int
    qp2_failed: int
    limit_violations: int
    nonfinite: int
    exceptions: int
    sup_hddot_near: float  # [m/s^2]
    slack_bound: float  # [m] the worst (most negative) per-episode bound -M T_s / (2 alpha)


def summarize(rows: Iterable[StressEpisode], group: str) -> StressSummary:
    rows = list(rows)
    ok = [r for r in rows if not r.exception]

    def worst(name: str) -> float:
        values = [getattr(r, name) for r in ok]
        return float(min(values)) if values else float("nan")

    return StressSummary(
        group=group,
        episodes=len(rows),
        robot_steps=sum(r.steps * r.n_agents for r in ok),
        min_distance_margin=worst("min_distance_margin"),
        min_clearance=worst("min_clearance"),
        min_barrier=worst("min_barrier"),
        intersample_min_barrier=worst("intersample_min_barrier"),
        collisions=sum(r.collision for r in ok),
        fallback_steps=sum(r.fallback_steps for r in ok),
        qp2_relaxed=sum(r.qp2_relaxed for r in ok),
        qp2_failed=sum(r.qp2_failed for r in ok),
        limit_violations=sum(r.limit_violations for r in ok),
        nonfinite=sum(r.nonfinite for r in ok),
        exceptions=sum(bool(r.exception) for r in rows),
        sup_hddot_near=max((r.sup_hddot_near for r in ok), default=float("nan")),
        slack_bound=worst("slack_bound"),
    )


def stress_groups(rows: list[StressEpisode]) -> list[StressSummary]:
    """One summary per command family, per swarm-size band, and over everything."""
    out = [summarize([r for r in rows if r.command == c], f"command {c}") for c in COMMANDS]
    for lo, hi in ((2, 5), (6, 12), (13, 20), (21, 30)):
        out.append(summarize([r for r in rows if lo <= r.n_agents <= hi], f"N {lo}-{hi}"))
    out.append(summarize(rows, "all"))
    return [s for s in out if s.episodes]


# --- perturbed closed loop: disturbance, actuator lag, position noise ----------------------


@dataclass(frozen=True)
class PerturbedRun:
    """Per-sample measurements of one perturbed run (T + 1 samples; statuses per step)."""

    min_barrier: np.ndarray  # (T + 1,) smallest headway barrier, true state [m]
    min_distance: np.ndarray  # (T + 1,) closest pair [m]
    min_clearance: np.ndarray  # (T + 1,) [m]
    qp1_status: list
    qp2_status: list
    max_speed: float  # [m/s] largest |v| reached
    max_input: tuple[float, float]  # largest applied |a|, |omega|
    finite: bool
    dt: float


def perturbed_rollout(
    scenario: Scenario,
    policy: Callable[[np.ndarray], np.ndarray],
    config: ShieldConfig,
    steps: int,
    disturbance: Callable[[np.ndarray], np.ndarray] | None = None,
    disturbance_steps: int | None = None,
    lag_time: float | None = None,
    noise: Callable[[np.ndarray], np.ndarray] | None = None,
) -> PerturbedRun:
    """The rollout() loop with what the shield does not know: additive w on x_dot (for the first
    ``disturbance_steps``), first-order actuator lag (the env's "lag" law), and measurement noise
    ``noise(states) -> (N, 4)`` added to the states the policy and the shield see.

    Unperturbed, it reproduces ``rollout(..., "cascaded")`` state for state (tested).
    """
    config, shield = scene_shield(scenario, config)
    obstacles = scenario.obstacles if scenario.obstacles.shape[0] else None
    h, dmin, clr, s1, s2 = [], [], [], [], []
    max_speed, max_a, max_w, finite = 0.0, 0.0, 0.0, True

    def record(s):
        rows, d, c = measure(s, obstacles, config)
        h.append(float(rows.h.min(initial=np.inf)))
        dmin.append(d)
        clr.append(c)

    record(scenario.states)
    loop = closed_loop(scenario, policy, shield, config.dt, steps, disturbance, disturbance_steps, lag_time, noise)
    for states, applied, _, info in loop:
        if not np.isfinite(states).all():
            finite = False
            break
        record(states)
        s1.append(info["qp1_status"])
        s2.append(info["qp2_status"])
        max_speed = max(max_speed, float(np.abs(states[:, 2]).max()))
        max_a = max(max_a, float(np.abs(applied[:, 0]).max()))
        max_w = max(max_w, float(np.abs(applied[:, 1]).max()))
    return PerturbedRun(
        np.array(h), np.array(dmin), np.array(clr), s1, s2, max_speed, (max_a, max_w), finite, config.dt
    )


def make_disturbance(kind: str, w_bar: float, rng: np.random.Generator, obstacles: np.ndarray | None = None):
    """w (N, 4) on x_dot with |w|_inf <= w_bar: "uniform" (the env's "bounded") or "adversarial".

    Adversarial: the inf-norm corner pushing each robot's position at its nearest robot or obstacle
    surface, w_v accelerating it along that direction, w_phi turning it towards it.
    """
    if kind not in DISTURBANCES:
        raise ValueError(f"unknown disturbance {kind!r}; choose one of {DISTURBANCES}")
    if not math.isfinite(w_bar) or w_bar < 0:
        raise ValueError(f"w_bar must be finite and >= 0, got {w_bar!r}")
    if kind == "uniform":
        return lambda s: rng.uniform(-w_bar, w_bar, (s.shape[0], 4))

    def adversarial(s):
        n = s.shape[0]
        p = s[:, :2]
        d = np.hypot(*(p[None, :, :] - p[:, None, :]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        target = p[np.argmin(d, axis=1)] if n > 1 else p + 1.0
        gap = d.min(axis=1) if n > 1 else np.full(n, np.inf)
        if obstacles is not None and obstacles.shape[0]:
            od = np.hypot(*(obstacles[None, :, :2] - p[:, None, :]).transpose(2, 0, 1)) - obstacles[None, :, 2]
            closer = od.min(axis=1) < gap
            target = np.where(closer[:, None], obstacles[np.argmin(od, axis=1), :2], target)
        toward = _unit(target - p)  # (N, 2)
        heading = np.column_stack([np.cos(s[:, 3]), np.sin(s[:, 3])])
        along = np.sign(np.einsum("nk,nk->n", heading, toward))
        turn = np.sign(heading[:, 0] * toward[:, 1] - heading[:, 1] * toward[:, 0])
        return w_bar * np.column_stack([np.sign(toward), along, turn])

    return adversarial


@dataclass(frozen=True)
class PerturbationRow:
    """Worst figures of one perturbation setting over its episodes."""

    perturbation: str  # "w uniform", "w adversarial", "lag", "noise"
    level: float  # w_bar [m/s or m/s^2, rad/s], lag time [s] or noise sigma [m]
    barrier: str  # the shield's barrier: "headway" (14) or "braking" (12)
    alpha: float  # gain of alpha(h) = alpha h [1/s]
    episodes: int
    solves: int  # QP1 + QP2 calls
    min_barrier: float  # worst headway barrier h^II during the perturbation [m]
    min_distance_margin: float  # worst pair distance - D_s [m]
    min_clearance: float  # [m]
    violation_fraction: float  # samples (while perturbed) with a pair or obstacle beyond DISTANCE_TOLERANCE
    longest_excursion: float  # [s] longest run of such samples
    recovery_time: float  # [s] after the perturbation stops until no such sample follows (nan: lag stays on)
    qp1_relaxed: int
    qp2_relaxed: int
    qp2_failed: int
    max_speed_excess: float  # max |v| - v_max
    nonfinite: int


def _sweep_scenes(rng: np.random.Generator, config: ShieldConfig, scene: str):
    """(scenario, policy) of a sweep episode: "crowd" = 8 robots pressed to their centre at 3 a_max
    among 2 obstacles; "swap" = antipodal swap of 8 robots under the paper's PD (15)."""
    if scene == "crowd":
        scenario = random_safe_scene(rng, 8, 2, config)
        return scenario, adversarial_command("centroid", scenario, rng, 3.0 * config.a_max, config.dt)
    scenario = make_scenario("antipodal", rng, n_agents=8)
    return scenario, scenario_policy(scenario)


SWEEP_SCENES = ("crowd", "swap")


def perturbation_row(
    perturbation: str,
    level: float,
    barrier: str = "headway",
    episodes: int = 8,
    root: int = 7,
    alpha: float = 1.0,
    seconds: float = 12.0,
    perturbed_seconds: float = 8.0,
) -> PerturbationRow:
    """Run ``episodes`` (alternating crowd and swap scenes) under one perturbation for
    ``perturbed_seconds``, then unperturbed until ``seconds``; the worst figures over them."""
    kinds = ("w uniform", "w adversarial", "lag", "noise")
    if perturbation not in kinds:
        raise ValueError(f"perturbation must be one of {kinds}, got {perturbation!r}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    config = ShieldConfig(barrier=barrier, alpha=alpha)
    dt = config.dt
    steps, on = round(seconds / dt), round(perturbed_seconds / dt)
    runs = []
    for k, rng in enumerate(episode_generators(root, episodes)):
        scenario, policy = _sweep_scenes(rng, config, SWEEP_SCENES[k % 2])
        obstacles = scenario.obstacles if scenario.obstacles.shape[0] else None
        kw: dict = {}
        if perturbation.startswith("w"):
            kw = {"disturbance": make_disturbance(perturbation[2:], level, rng, obstacles), "disturbance_steps": on}
        elif perturbation == "lag":
            kw = {"lag_time": level}  # kept on for the whole run: a property of the robot
            on = steps
        else:
            noise_steps = [0]

            def noise(s, sigma=level, rng=rng, count=noise_steps, on=on):
                count[0] += 1
                scale = sigma if count[0] <= on else 0.0
                out = np.zeros_like(s)
                out[:, :2] = rng.normal(0.0, 1.0, (s.shape[0], 2)) * scale
                return out

            kw = {"noise": noise}
        runs.append(perturbed_rollout(scenario, policy, config, steps, **kw))
    return _perturbation_summary(perturbation, level, barrier, runs, on, config)


def _perturbation_summary(perturbation, level, barrier, runs, on, config) -> PerturbationRow:
    dt = config.dt
    min_h, min_d, min_c, frac, longest, recovery = [], [], [], [], 0.0, 0.0
    for run in runs:
        h, d = run.min_barrier, run.min_distance - config.safe_distance
        window = slice(1, on + 1)
        min_h.append(h[window].min())
        min_d.append(d.min())
        min_c.append(run.min_clearance.min())
        # distance terms only, so the two barriers compare (h^II is not the braking shield's barrier)
        bad = (d < -DISTANCE_TOLERANCE) | (run.min_clearance < -DISTANCE_TOLERANCE)
        frac.append(bad[window].mean())
        longest = max(longest, _longest_run(bad) * dt)
        after = bad[on:]
        if perturbation == "lag":
            recovery = float("nan")
        elif after.any():
            last = int(np.flatnonzero(after)[-1])
            recovery = max(recovery, float("inf") if last == after.size - 1 else (last + 1) * dt)
    s1 = np.concatenate([np.array(r.qp1_status) for r in runs])
    s2 = np.concatenate([np.array(r.qp2_status) for r in runs])
    return PerturbationRow(
        perturbation=perturbation,
        level=float(level),
        barrier=barrier,
        alpha=config.alpha,
        episodes=len(runs),
        solves=int(s1.size + s2.size),
        min_barrier=float(min(min_h)),
        min_distance_margin=float(min(min_d)),
        min_clearance=float(min(min_c)),
        violation_fraction=float(np.mean(frac)),
        longest_excursion=float(longest),
        recovery_time=float(recovery),
        qp1_relaxed=int(np.sum(s1 == "relaxed")),
        qp2_relaxed=int(np.sum(s2 == "relaxed")),
        qp2_failed=int(np.sum(s2 == "failed")),
        max_speed_excess=float(max(r.max_speed for r in runs) - config.v_max),
        nonfinite=sum(not r.finite for r in runs),
    )


def _longest_run(mask: np.ndarray) -> int:
    best = run = 0
    for flag in mask:
        run = run + 1 if flag else 0
        best = max(best, run)
    return best


# --- starting unsafe ---------------------------------------------------------------------------


@dataclass(frozen=True)
class UnsafeStartRow:
    """Recovery of one episode started outside the safe set."""

    case: str
    seed: int
    barrier: str
    n_agents: int
    initial_min_barrier: float  # [m]
    initial_min_distance: float  # [m]
    recovery_time: float  # [s] until h >= -BARRIER_TOLERANCE and the distance/clearance tolerances hold for good
    exponential_reference: float  # [s] ln(h0 / -BARRIER_TOLERANCE) / alpha: the ZCBF's rate when QP2 is feasible
    final_min_barrier: float
    qp2_relaxed: int
    qp2_failed: int
    finite: bool


def recovery_time(traj: Trajectory, config: ShieldConfig) -> float:
    """First time [s] after which every sample is back within the tolerances; inf if the last one is not."""
    ok = (
        (traj.barriers.min(axis=1, initial=np.inf) >= -BARRIER_TOLERANCE)
        & (traj.min_distance >= config.safe_distance - DISTANCE_TOLERANCE)
        & (traj.min_clearance >= -DISTANCE_TOLERANCE)
    )
    if not ok[-1]:
        return float("inf")
    bad = np.flatnonzero(~ok)
    return float((bad[-1] + 1 if bad.size else 0) * traj.dt)


def unsafe_start(
    case: str, seed: int, barrier: str = "headway", seconds: float = 10.0, n_agents: int | None = None
) -> UnsafeStartRow:
    """Fig. 2 ("fig2", the paper's PD pulling the robots through each other), or a packed
    overlapping start ("overlap": zero command; "overlap_pushed": everyone pressed to the centre
    at 2 a_max; "coincident": two robots on one centre and one inside an obstacle, zero command)."""
    cases = ("fig2", "overlap", "overlap_pushed", "coincident")
    if case not in cases:
        raise ValueError(f"case must be one of {cases}, got {case!r}")
    rng = next(iter(episode_generators(1000 + cases.index(case), 1, seed)))
    config = ShieldConfig(barrier=barrier)
    if case == "fig2":
        scenario = make_scenario("two_robots", rng)
        policy = scenario_policy(scenario)
        config = replace(config, safe_distance=scenario.safe_distance)
    else:
        n = n_agents if n_agents is not None else int(rng.integers(2, 13))
        scenario = overlapping_scene(
            rng, n, config, coincident=1 if case == "coincident" else 0, inside_obstacle=case == "coincident"
        )
        if case == "overlap_pushed":
            policy = adversarial_command("centroid", scenario, rng, 2.0 * config.a_max, config.dt)
        else:
            policy = lambda s: np.zeros((s.shape[0], 2))  # noqa: E731
    traj = rollout(scenario, policy, config, "cascaded", round(seconds / config.dt))
    h0 = float(traj.barriers[0].min())
    status = _status_counts(traj)
    return UnsafeStartRow(
        case=case,
        seed=seed,
        barrier=barrier,
        n_agents=scenario.n_agents,
        initial_min_barrier=h0,
        initial_min_distance=float(traj.min_distance[0]),
        recovery_time=recovery_time(traj, config),
        exponential_reference=math.log(max(-h0, BARRIER_TOLERANCE) / BARRIER_TOLERANCE) / config.alpha,
        final_min_barrier=float(traj.barriers[-1].min()),
        qp2_relaxed=status["qp2_relaxed"],
        qp2_failed=status["qp2_failed"],
        finite=bool(np.isfinite(traj.states).all()),
    )


# --- soak --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SoakResult:
    """A long env run: steps, episodes, resident memory over the run and traced memory over a window."""

    steps: int
    episodes: int
    seconds: float
    rss_samples: tuple  # ((step, resident bytes), ...) after the warm-up; empty where /proc is missing
    rss_growth_bytes: int  # last sample - first sample
    traced_steps: int  # length of the tracemalloc window
    traced_growth_bytes: int  # traced memory still alive at the window's end minus its start
    traced_slope_bytes_per_kstep: float  # least-squares slope of the traced samples
    total_cost: float  # summed violation cost (the env's info["cost"])


def _rss_bytes() -> int | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * _page_size()
    except (OSError, ValueError, IndexError):
        return None


def _page_size() -> int:
    import os

    return os.sysconf("SC_PAGE_SIZE")


def soak(
    steps: int, traced_steps: int | None = None, samples: int = 10, warmup: int = 2000, seed: int = 0, **env_options
):
    """Step one env ``steps`` times with seeded random actions (reset at each episode end).

    Resident memory (/proc/self/statm) is sampled over the whole run; ``tracemalloc``, which counts
    every Python and numpy allocation still alive but slows the loop about 4x, is on for the last
    ``traced_steps`` (default: all). A leak of one small array per step grows either by ~100 B x steps.
    """
    import tracemalloc

    from safe_swarm_env import parallel_env

    traced_steps = steps if traced_steps is None else traced_steps
    if steps < 1 or samples < 2 or warmup < 0 or not 0 <= traced_steps <= steps:
        raise ValueError(
            f"need steps >= 1, samples >= 2, warmup >= 0, 0 <= traced_steps <= steps; "
            f"got {steps}, {samples}, {warmup}, {traced_steps}"
        )
    env = parallel_env(**env_options)
    rng = np.random.default_rng(seed)
    space = env.action_space(env.possible_agents[0])  # every robot has the same box
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    env.reset(seed=seed)
    episodes, cost, rss, traced = 1, 0.0, [], []
    trace_from = steps - traced_steps
    every = max(1, steps // (samples - 1))
    trace_every = max(1, traced_steps // (samples - 1))
    t0 = time.perf_counter()
    for k in range(-warmup, steps):
        if k >= 0 and k % every == 0 and (r := _rss_bytes()) is not None:
            rss.append((k, r))
        if traced_steps and k == trace_from:
            tracemalloc.start()
        if traced_steps and k >= trace_from and (k - trace_from) % trace_every == 0:
            traced.append((k - trace_from, tracemalloc.get_traced_memory()[0]))
        actions = {a: rng.uniform(low, high) for a in env.agents}
        _, _, _, _, infos = env.step(actions)
        cost += sum(i["cost"] for i in infos.values())
        if not env.agents:
            env.reset()
            episodes += 1
    if traced_steps:
        traced.append((traced_steps, tracemalloc.get_traced_memory()[0]))
        tracemalloc.stop()
    if (r := _rss_bytes()) is not None:
        rss.append((steps, r))
    seconds = time.perf_counter() - t0
    slope = 0.0
    if len(traced) >= 2:
        x = np.array([p[0] for p in traced], dtype=float) / 1000
        slope = float(np.polyfit(x, np.array([p[1] for p in traced], dtype=float), 1)[0])
    return SoakResult(
        steps=steps,
        episodes=episodes,
        seconds=seconds,
        rss_samples=tuple(rss),
        rss_growth_bytes=int(rss[-1][1] - rss[0][1]) if len(rss) >= 2 else 0,
        traced_steps=traced_steps,
        traced_growth_bytes=int(traced[-1][1] - traced[0][1]) if len(traced) >= 2 else 0,
        traced_slope_bytes_per_kstep=slope,
        total_cost=cost,
    )


def as_dicts(rows) -> list[dict]:
    """Rows as plain dicts (inf/nan kept as floats; json.dumps writes Infinity/NaN)."""
    return [asdict(r) for r in rows]


@dataclass(frozen=True)
class DtScalingRow:
    """One stress episode re-run at another sample period: the slack should shrink about like T_s."""

    index: int
    dt: float  # [s]
    min_barrier: float  # [m]
    min_distance_margin: float  # [m]
    fallback_steps: int


def dt_scaling(indices: Iterable[int], root: int = 2024, dts=(0.04, 0.02, 0.01, 0.005), seconds: float = 12.0):
    """Re-run stress episodes ``indices`` (same scene and command) at each sample period in ``dts``."""
    out = []
    for index in indices:
        for dt in dts:
            rng = episode_generators(root, 1, index)[0]
            row = stress_episode(index, rng, ShieldConfig(dt=dt), seconds)
            out.append(DtScalingRow(index, dt, row.min_barrier, row.min_distance_margin, row.fallback_steps))
    return out
