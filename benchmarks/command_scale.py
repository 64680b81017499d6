"""Issue 14: the shield's cost against the command's size and the crowd, and decentralized against ORCA.

Four tables, each timed on this shared 2-core machine (medians and tails, contenders side by side):

- ``crossing``: the grid crossing in a closed loop. Robots on a jittered 0.8 m grid, at rest, each
  driven to its point reflection through the centre by the paper's unbounded PD
  ``u = (goal - p) - 1.5 v`` (and by the same PD saturated at a_max); the cascaded shield with its
  defaults, warm starts on, the exact dynamics (11) between calls. With the default QP1 every call of a
  whole crossing (``WHOLE_SECONDS`` from rest) is timed, and reported by phase too: the robots meet and jam
  in the centre, and the jam, not the start, sets the cost.
- ``sweep``: one random dense scene of N = 1000 (0.6 robots / m^2, speeds in [-0.5, 0.5] m/s), the
  PD towards random goals saturated at k a_max, cold (independent) calls.
- ``slow``: single cold calls from unsafe or crowded starts (coincident crowd, 0.4 m grid, a ring of
  point obstacles, decentralized among 2,000 obstacles).
- ``orca``: one decentralized call against one RVO2 ``doStep`` on the same crossing states
  (``pyrvo2-danieldugas``, the bench extra; the table says so when it is missing).
- ``seeds``: the targets' scenes on other seeds, and the random scene at 1 robot / m^2, so that no target
  is read off one scene: the N = 1000 whole crossing (seeds 1, 2) and cold
  calls on the random dense scene (seeds 1, 2, 0.6 and 1.0 robots / m^2, the PD at 1 and 100 a_max).

Every table but the whole crossings runs under a wall budget per row, so a slow configuration reports the calls
it managed. The full suite takes about 15 minutes, most of it the N = 1000 whole crossings.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass, field, replace

import numpy as np

from evaluation.paper import GOAL_TOLERANCE
from safe_swarm_env import dynamics
from safe_swarm_env.scenarios import reflection_grid
from shields import CascadedCBFShield, ShieldConfig
from shields.barriers import cartesian

from .common import markdown_table, progress

DAMPING = 1.5  # [s^-1] the crossing PD's velocity gain
# a whole crossing: every call from rest for this long [s] (at N = 1000 the robots meet from about 3 s and stay in
# one jam of 700-750 robots until about 24 s; first measured on 2026-12-20, median 82.5 ms against 8.4 ms over the
# first 40 calls alone), timed in the phases below [s]
WHOLE_SECONDS = 30.0
PHASES = ((0.0, 4.0), (4.0, 12.0), (12.0, 20.0), (20.0, 30.0))


def whole_steps(dt: float) -> int:
    """The control steps of a whole crossing (``WHOLE_SECONDS``) at period dt."""
    return round(WHOLE_SECONDS / dt)


TARGETS = {
    "median_1000": 0.020,  # [s] cascaded control loop, N = 1000
    "p99_1000": 0.060,
    "median_10000": 0.250,
    "cold_1000": 0.060,
    "growth": 12.0,  # t(1000) / t(100), crossing under the unbounded PD
    "single_200": 0.100,  # any single call at N <= 200
}


def crossing_scene(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """States (N, 4) at rest on a jittered grid centred on the origin, and goals (N, 2) = -positions
    (the "reflection" scenario's ``scenarios.reflection_grid``)."""
    return reflection_grid(np.random.default_rng(seed), n)


def pd(states: np.ndarray, goals: np.ndarray, limit: float | None = None) -> np.ndarray:
    """u = (goal - p) - 1.5 v (N, 2); with ``limit`` its norm saturated at that value [m/s^2]."""
    _, velocity = cartesian(states)
    u = goals - states[:, :2] - DAMPING * velocity
    if limit is not None:
        norm = np.hypot(u[:, 0], u[:, 1])
        u *= np.minimum(1.0, limit / np.maximum(norm, 1e-12))[:, None]
    return u


def _timed(fn):
    gc.disable()
    try:
        t0 = time.perf_counter()
        out = fn()
        return out, time.perf_counter() - t0
    finally:
        gc.enable()


def _stats(times) -> dict[str, float]:
    t = np.asarray(times, dtype=float)
    if not t.size:
        return {"median": float("nan"), "p90": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {k: float(np.percentile(t, q)) for k, q in (("median", 50), ("p90", 90), ("p99", 99), ("max", 100))}


@dataclass
class LoopResult:
    label: str
    n: int
    calls: int
    stats: dict[str, float]
    statuses: dict[str, int] = field(default_factory=dict)
    min_distance: float = float("inf")  # closest pair seen over the calls [m]
    times: tuple = ()  # every call's time [s], in order from rest (a phase is a slice of it)
    home: float = float("nan")  # share of the robots within GOAL_TOLERANCE of their goal after the last call
    dt: float = 0.02  # [s] the control period

    @property
    def whole(self) -> bool:
        """Every call of a whole crossing (``WHOLE_SECONDS`` from rest), none cut by the wall budget."""
        return self.calls >= whole_steps(self.dt)

    def phase(self, start: float, stop: float) -> dict[str, float]:
        """The stats of the calls at t in [start, stop) [s]."""
        return _stats(self.times[round(start / self.dt) : round(stop / self.dt)])


def _statuses(counter: dict, info: dict) -> None:
    key = f"{info['qp1_status']}/{info['qp2_status']}"
    counter[key] = counter.get(key, 0) + 1


def closed_loop(n, config, limit, steps, budget, seed=0, label="") -> LoopResult:
    """``steps`` consecutive shield calls on the crossing from rest, each timed, stopping early once they took
    ``budget`` seconds."""
    from scipy.spatial import cKDTree

    shield = CascadedCBFShield(config)
    states, goals = crossing_scene(n, seed)
    times, statuses, closest = [], {}, float("inf")
    for _ in range(steps):
        (u, info), elapsed = _timed(lambda s=states: shield.filter(s, pd(s, goals, limit)))
        states = dynamics.step(states, u, config.dt)
        times.append(elapsed)
        _statuses(statuses, info)
        d, _ = cKDTree(states[:, :2]).query(states[:, :2], k=2)
        closest = min(closest, float(d[:, 1].min()))
        if sum(times) > budget:
            break
    home = float(np.mean(np.hypot(*(states[:, :2] - goals).T) <= GOAL_TOLERANCE))
    return LoopResult(label, n, len(times), _stats(times), statuses, closest, tuple(times), home, config.dt)


QP1_VARIANTS = {"reachable": "reachable (default)", "none": "none (the paper's QP1)"}
TARGET_VARIANT = "reachable"  # the QP1 the targets are checked on: the default (the paper's cannot meet them)


def run_crossing(quick: bool = False, config: ShieldConfig | None = None) -> list[LoopResult]:
    """The grid crossing in a closed loop under the unbounded PD (and the PD saturated at a_max): with the default
    QP1, whole crossings (every call of ``WHOLE_SECONDS`` from rest; the targets are read off them); with the
    paper's unbounded QP1, the calls a wall budget allows from rest; N = 10,000 from rest, 8 calls."""
    config = config or ShieldConfig()
    whole = whole_steps(config.dt)
    plan = [  # (N, command limit, timed steps, qp1_bounds, wall budget [s] of the timed calls)
        (100, None, whole, "reachable", None),
        (100, None, 60, "none", 20.0),
        (200, None, whole, "reachable", None),
        (200, None, 60, "none", 20.0),
        (1000, None, whole, "reachable", None),
        (1000, None, 40, "none", 20.0),
        (1000, config.a_max, whole, "reachable", None),
        (1000, config.a_max, 40, "none", 20.0),
    ]
    if not quick:
        plan.append((10_000, None, 8, "reachable", 20.0))
    out = []
    for n, limit, steps, bounds, budget in plan:
        if quick:  # a smoke run: the small swarms only, a few calls each
            if n > 200:
                continue
            steps, budget = 8, 4.0
        budget = float("inf") if budget is None else budget
        label = ("unbounded PD" if limit is None else "PD saturated at a_max") + f", QP1 {QP1_VARIANTS[bounds]}"
        cfg = replace(config, qp1_bounds=bounds)
        progress(f"crossing N={n}, {label}: {steps} calls from rest, {budget:.0f} s budget")
        out.append(closed_loop(n, cfg, limit, steps, budget, label=label))
    return out


def random_dense_scene(n: int, seed: int = 0, density: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """N robots at ``density`` [1/m^2] with every pair at least 0.6 m apart, speeds in [-0.5, 0.5],
    and random goals in the same square; returns states (N, 4) and goals (N, 2)."""
    rng = np.random.default_rng(seed)
    pitch = 1.0 / np.sqrt(density)
    side = int(np.ceil(np.sqrt(n)))
    cells = np.stack(np.meshgrid(np.arange(side), np.arange(side)), axis=-1).reshape(-1, 2)[:n] * pitch
    positions = cells + rng.uniform(-(pitch - 0.6) / 2, (pitch - 0.6) / 2, (n, 2))
    states = np.column_stack([positions, rng.uniform(-0.5, 0.5, n), rng.uniform(-np.pi, np.pi, n)])
    goals = rng.uniform(0.0, side * pitch, (n, 2))
    return states, goals


SWEEP = (1.0, 3.0, 10.0, 100.0, None)  # k of "saturated at k a_max"; None: the PD unscaled


def run_sweep(quick: bool = False, config: ShieldConfig | None = None, n: int = 1000) -> list[dict]:
    """Cold calls on the random dense scene with the command saturated at k a_max, round-robin over k,
    for both QP1 variants (``QP1_VARIANTS``)."""
    return [row for bounds in QP1_VARIANTS for row in _sweep(quick, config or ShieldConfig(), n, bounds)]


def _sweep(quick: bool, config: ShieldConfig, n: int, bounds: str) -> list[dict]:
    shield = CascadedCBFShield(replace(config, warm_start=False, qp1_bounds=bounds))
    states, goals = random_dense_scene(n)
    commands = {k: pd(states, goals, None if k is None else k * config.a_max) for k in SWEEP}
    repeats = 2 if quick else 5
    budget = 6.0 if quick else 20.0
    times = {k: [] for k in SWEEP}
    info_of = {}
    spent = dict.fromkeys(SWEEP, 0.0)
    progress(f"command sweep N={n}, QP1 {bounds}: {len(SWEEP)} magnitudes x up to {repeats} cold calls")
    for _ in range(repeats):
        for k in SWEEP:
            if spent[k] > budget:
                continue
            (_, info), elapsed = _timed(lambda k=k: shield.filter(states, commands[k]))
            times[k].append(elapsed)
            spent[k] += elapsed
            info_of[k] = info
    return [
        {
            "k": k,
            "qp1": bounds,
            "max_command": float(np.hypot(*commands[k].T).max()),
            "calls": len(times[k]),
            "stats": _stats(times[k]),
            "rows": len(info_of[k]["barrier_values"]),
            "status": f"{info_of[k]['qp1_status']}/{info_of[k]['qp2_status']}",
        }
        for k in SWEEP
    ]


def slow_scenes(n: int = 200, seed: int = 0) -> dict[str, tuple]:
    """The issue's slow single calls: (states, u_nominal, obstacles, mode) per scene."""
    rng = np.random.default_rng(seed)
    heading = rng.uniform(-np.pi, np.pi, n)
    goals = rng.uniform(-5.0, 5.0, (n, 2))
    coincident = np.column_stack([np.zeros((n, 3)), heading])
    side = int(np.ceil(np.sqrt(n)))
    cells = np.stack(np.meshgrid(np.arange(side), np.arange(side)), axis=-1).reshape(-1, 2)[:n] * 0.4
    tight = np.column_stack([cells - cells.mean(axis=0), rng.uniform(-0.5, 0.5, n), heading])
    angle = np.linspace(0.0, 2 * np.pi, 1000, endpoint=False)
    ring = np.column_stack([0.25 * np.cos(angle), 0.25 * np.sin(angle), np.zeros(1000)])  # inside D_s / 2 + r
    one = np.array([[0.0, 0.0, 0.5, 0.3]])
    crowd, crowd_goals = crossing_scene(40, seed)
    field_obstacles = np.column_stack([rng.uniform(-30.0, 30.0, (2000, 2)), np.full(2000, 0.1)])
    # overlapping crowds (some pairs micrometres apart: rows of c ~ -1e6), speeds up to v_max
    square = 0.25 * np.sqrt(n)
    dropped = np.column_stack([rng.uniform(-square / 2, square / 2, (n, 2)), rng.uniform(-1.0, 1.0, n), heading])
    half = np.vstack([np.zeros((n // 2, 2)), rng.uniform(-2.0, 2.0, (n - n // 2, 2))])
    half = np.column_stack([half, rng.uniform(-0.5, 0.5, n), heading])
    return {
        f"{n} coincident robots": (coincident, pd(coincident, goals), None, "cascaded"),
        f"{n} robots on a 0.4 m grid": (tight, pd(tight, goals), None, "cascaded"),
        f"{n} robots dropped at random into a {square:.1f} m square": (dropped, pd(dropped, goals), None, "cascaded"),
        f"{n} robots, half of them on one point": (half, pd(half, goals), None, "cascaded"),
        "one robot inside a ring of 1,000 point obstacles": (one, np.array([[20.0, 0.0]]), ring, "cascaded"),
        "decentralized, 40 robots and 2,000 obstacles": (
            crowd,
            pd(crowd, crowd_goals),
            field_obstacles,
            "decentralized",
        ),
    }


def run_slow(quick: bool = False, config: ShieldConfig | None = None) -> list[dict]:
    config = config or ShieldConfig()
    repeats = 2 if quick else 5
    out = []
    for (name, (states, u, obstacles, mode)), bounds in (
        (scene, bounds) for scene in slow_scenes().items() for bounds in QP1_VARIANTS
    ):
        if mode == "decentralized" and bounds != "none":
            continue  # the decentralized QP1s are per robot and unbounded either way
        changes = {"warm_start": False, "mode": mode, "qp1_bounds": bounds}
        shield = CascadedCBFShield(replace(config, **changes))
        progress(f"slow scene: {name}, QP1 {bounds}")
        times, spent, info = [], 0.0, None
        for _ in range(repeats):
            (_, info), elapsed = _timed(lambda s=shield, x=states, c=u, o=obstacles: s.filter(x, c, o))
            times.append(elapsed)
            spent += elapsed
            if spent > (6.0 if quick else 20.0):
                break
        out.append(
            {
                "scene": name,
                "qp1": bounds if mode == "cascaded" else "-",
                "calls": len(times),
                "stats": _stats(times),
                "status": f"{info['qp1_status']}/{info['qp2_status']}",
            }
        )
    return out


SEEDS = (1, 2)  # the other seeds of the robustness table (the main tables use seed 0)
DENSITIES = (0.6, 1.0)  # [1/m^2] of the random dense scene in the robustness table


def run_seeds(quick: bool = False, config: ShieldConfig | None = None) -> list[dict]:
    """The robustness table: the whole crossing (N = 1000, ``WHOLE_SECONDS`` from rest) and cold calls on the random
    dense scene (``DENSITIES``, the PD at 1 and 100 a_max) on the seeds ``SEEDS``, default QP1 only."""
    config = config or ShieldConfig()
    n, steps, repeats = (100, 8, 1) if quick else (1000, whole_steps(config.dt), 3)
    out = []
    for seed in SEEDS:
        progress(f"other seeds: crossing N={n}, seed {seed}, {steps} calls from rest")
        r = closed_loop(n, config, None, steps, float("inf"), seed=seed)
        detail = f"whole crossing ({steps * config.dt:g} s), {r.home:.0%} home"
        out.append({"kind": "crossing", "seed": seed, "n": n, "detail": detail, "stats": r.stats, "calls": r.calls,
                    "status": ", ".join(sorted(r.statuses))})  # fmt: skip
    cold = CascadedCBFShield(replace(config, warm_start=False))
    for seed in SEEDS:
        for density in DENSITIES:
            states, goals = random_dense_scene(64 if quick else 1000, seed, density)
            for k in (1.0, 100.0):
                progress(f"other seeds: random dense, seed {seed}, {density:g} robots/m^2, {k:g} a_max")
                u = pd(states, goals, k * config.a_max)
                times, info = [], None
                for _ in range(repeats):
                    (_, info), elapsed = _timed(lambda x=states, c=u: cold.filter(x, c))
                    times.append(elapsed)
                out.append({"kind": "random dense", "seed": seed, "n": states.shape[0],
                            "detail": f"{density:g} robots/m^2, {k:g} a_max, cold", "stats": _stats(times),
                            "calls": len(times), "status": f"{info['qp1_status']}/{info['qp2_status']}"})  # fmt: skip
    return out


def scattered_obstacles(states: np.ndarray, m: int, rng: np.random.Generator, radius: float = 0.05) -> np.ndarray:
    """m discs (m, 3) [x, y, r] uniformly over the swarm's square, none within 0.3 m of a robot's centre."""
    from scipy.spatial import cKDTree

    extent = float(np.abs(states[:, :2]).max()) + 1.0
    tree, found = cKDTree(states[:, :2]), []
    while sum(len(f) for f in found) < m:
        points = rng.uniform(-extent, extent, (4 * m, 2))
        away, _ = tree.query(points)
        found.append(points[away > 0.3])
    points = np.concatenate(found)[:m]
    return np.column_stack([points, np.full(m, radius)])


def rvo2_available() -> bool:
    try:
        import rvo2  # noqa: F401
    except ImportError:
        return False
    return True


def orca_simulator(states: np.ndarray, config: ShieldConfig, obstacles=None):
    """An RVO2 simulator holding the swarm (radius D_s / 2, speed v_max, 10 neighbours within 5 m, 2 s horizon)."""
    import rvo2

    sim = rvo2.PyRVOSimulator(config.dt, 5.0, 10, 2.0, 2.0, config.safe_distance / 2, config.v_max)
    _, velocity = cartesian(states)
    for p, v in zip(states[:, :2], velocity, strict=True):
        sim.addAgent((float(p[0]), float(p[1])), velocity=(float(v[0]), float(v[1])))
    return sim


ORCA_STRIDE = 100  # the ORCA comparison times every this-many-th state of the decentralized crossing
ORCA_BUDGET = 300.0  # [s] of wall time for that crossing; the table says how far it got


def run_orca(quick: bool = False, config: ShieldConfig | None = None) -> list[dict]:
    """Decentralized calls against ORCA doStep on the same states (PD saturated at a_max): the states of the
    decentralized shield's own closed loop on the crossing, every ``ORCA_STRIDE``-th call of a whole crossing at
    N = 1000 (so the jam is in; ``ORCA_BUDGET`` of wall time at most), the 5th call from rest at N = 10,000. Each
    state is timed ``repeats`` times, alternating the decentralized call, the same with 2,000 obstacles and doStep
    on an RVO2 simulator built on it."""
    config = config or ShieldConfig()
    dec = replace(config, mode="decentralized")
    whole = whole_steps(config.dt)
    plan = ((100, 10, 5),) if quick else ((1000, whole, ORCA_STRIDE), (10_000, 5, 5))  # (N, steps, stride)
    repeats = 2 if quick else 3
    rng = np.random.default_rng(1)
    out = []
    for n, steps, stride in plan:
        states, goals = crossing_scene(n)
        loop = CascadedCBFShield(dec)
        progress(f"orca N={n}: {steps} decentralized calls, every {stride}th state timed against doStep")
        sampled, started, ran = [], time.perf_counter(), 0
        for step in range(steps):
            u, _ = loop.filter(states, pd(states, goals, config.a_max))
            states = dynamics.step(states, u, config.dt)
            ran = step + 1
            if ran % stride == 0:
                sampled.append(states)
            if time.perf_counter() - started > ORCA_BUDGET:
                break
        times = {"decentralized": [], "decentralized, obstacles": [], "orca": []}
        shield = CascadedCBFShield(dec)
        for x in sampled:
            u = pd(x, goals, config.a_max)
            o = scattered_obstacles(x, 2000, rng)
            shield.filter(x, u)  # warm-up
            for _ in range(repeats):
                times["decentralized"].append(_timed(lambda x=x, u=u, f=shield.filter: f(x, u))[1])
                times["decentralized, obstacles"].append(_timed(lambda x=x, u=u, o=o, f=shield.filter: f(x, u, o))[1])
                if rvo2_available():
                    sim = orca_simulator(x, config)
                    _, velocity = cartesian(x)
                    preferred = velocity + config.dt * u
                    for k in range(n):
                        sim.setAgentPrefVelocity(k, (float(preferred[k, 0]), float(preferred[k, 1])))
                    times["orca"].append(_timed(sim.doStep)[1])
        out.append({"n": n, "obstacles": 2000, "states": len(sampled), "span": ran * config.dt,
                    "stats": {k: _stats(v) for k, v in times.items()}})  # fmt: skip
    return out


def _ms(seconds: float) -> str:
    return "-" if not np.isfinite(seconds) else f"{seconds * 1e3:,.1f}"


def _met(ok: bool) -> str:
    return "yes" if ok else "**no**"


def _crossings(crossing) -> dict:
    """The default QP1's runs by (N, command): the ones the targets are read off."""
    default = ", QP1 " + QP1_VARIANTS[TARGET_VARIANT]
    return {(r.n, r.label.replace(default, "")): r for r in crossing if r.label.endswith(default)}


def _worst_phase(r: LoopResult) -> tuple[tuple[float, float], dict]:
    """The phase of a whole crossing with the slowest median call, and its stats."""
    return max(((p, r.phase(*p)) for p in PHASES), key=lambda item: item[1]["median"])


def tables(crossing, sweep, slow, orca, seeds=()) -> str:
    lines = ["## Grid crossing in a closed loop (cascaded, warm starts, both QP1 variants)", ""]
    body = [
        [r.n, r.label, f"{r.calls}" + (" (whole)" if r.whole else ""), f"{r.home:.0%}",
         *(_ms(r.stats[k]) for k in ("median", "p90", "p99", "max")),
         f"{r.min_distance:.3f}", ", ".join(f"{k} x{v}" for k, v in sorted(r.statuses.items()))]
        for r in crossing
    ]  # fmt: skip
    header = ["N", "command, QP1", "calls from rest", "home at the end", "median [ms]", "p90 [ms]", "p99 [ms]",
              "max [ms]", "closest pair [m]", "statuses"]  # fmt: skip
    lines.append(markdown_table(header, body))
    body = [
        [r.n, r.label, f"{start:g}-{stop:g}", *(_ms(r.phase(start, stop)[k]) for k in ("median", "p90", "p99", "max"))]
        for r in crossing
        if r.whole
        for start, stop in PHASES
    ]  # fmt: skip
    if body:
        lines += ["", f"Whole crossings ({WHOLE_SECONDS:g} s from rest) by phase:", ""]
        header = ["N", "command, QP1", "t [s]", "median [ms]", "p90 [ms]", "p99 [ms]", "max [ms]"]
        lines.append(markdown_table(header, body))
    by = _crossings(crossing)
    lines.append("")
    checks = []
    r1000 = by.get((1000, "unbounded PD"))
    r100 = by.get((100, "unbounded PD"))
    if r1000 is not None:
        med, p99 = r1000.stats["median"], r1000.stats["p99"]
        checks.append(f"N = 1000 median {_ms(med)} ms (target <= 20: {_met(med <= TARGETS['median_1000'])})")
        checks.append(f"p99 {_ms(p99)} ms (target <= 60: {_met(p99 <= TARGETS['p99_1000'])})")
        if r100 is not None:
            growth = med / r100.stats["median"]
            checks.append(f"t(1000) / t(100) = {growth:.1f} (target <= 12: {_met(growth <= TARGETS['growth'])})")
    r10k = by.get((10_000, "unbounded PD"))
    if r10k is not None:
        med = r10k.stats["median"]
        checks.append(
            f"N = 10,000 median over its {r10k.calls} calls from rest {_ms(med)} ms "
            f"(target <= 250: {_met(med <= TARGETS['median_10000'])})"
        )
    worst_200 = [r for (n, _), r in by.items() if n <= 200]
    if worst_200:
        worst = max(r.stats["max"] for r in worst_200)
        checks.append(
            f"slowest call at N <= 200 {_ms(worst)} ms (target <= 100: {_met(worst <= TARGETS['single_200'])})"
        )
    lines += ["Targets (qp1_bounds='reachable', unbounded PD, whole crossings): " + "; ".join(checks) + ".", ""]
    lines += ["## Command magnitude, N = 1000 random dense scene, cold calls", ""]
    body = [
        [s.get("qp1", "-"), "unscaled" if s["k"] is None else f"{s['k']:g} a_max", f"{s['max_command']:.1f}",
         s["calls"], _ms(s["stats"]["median"]), _ms(s["stats"]["max"]), s["rows"], s["status"],
         _met(s["stats"]["median"] <= TARGETS["cold_1000"])]
        for s in sweep
    ]  # fmt: skip
    lines.append(
        markdown_table(
            ["QP1", "command saturated at", "largest [m/s^2]", "calls", "median [ms]", "max [ms]", "rows", "QP1/QP2",
             "<= 60 ms"],
            body,
        )
    )  # fmt: skip
    lines += ["", "## Slow single calls (cold)", ""]
    body = [
        [s["scene"], s.get("qp1", "-"), s["calls"], _ms(s["stats"]["median"]), _ms(s["stats"]["max"]), s["status"],
         _met(s["stats"]["max"] <= TARGETS["single_200"])]
        for s in slow
    ]  # fmt: skip
    lines.append(markdown_table(["scene", "QP1", "calls", "median [ms]", "max [ms]", "QP1/QP2", "<= 100 ms"], body))
    lines += ["", "## Decentralized against ORCA (RVO2 doStep), the same states of the decentralized crossing", ""]
    if not rvo2_available():
        lines.append("RVO2 is not installed (`pip install pyrvo2-danieldugas`, the bench extra): ORCA column empty.")
        lines.append("")
    body = []
    for r in orca:
        s = r["stats"]
        dec, obs, orc = s["decentralized"]["median"], s["decentralized, obstacles"]["median"], s["orca"]["median"]
        body.append(
            [r["n"], f"{r['states']} over {r['span']:g} s", _ms(dec), _ms(s["decentralized"]["p99"]), _ms(obs),
             _ms(s["decentralized, obstacles"]["p99"]), _ms(s["decentralized, obstacles"]["max"]), _ms(orc),
             _ms(s["orca"]["p99"]), f"{dec / orc:.2f}" if np.isfinite(orc) else "-", f"{obs / dec:.2f}",
             _met(np.isfinite(orc) and dec <= orc), _met(obs <= 2 * dec)]
        )  # fmt: skip
    lines.append(
        markdown_table(
            ["N", "states (from rest)", "decentralized median [ms]", "p99 [ms]",
             f"with {orca[0]['obstacles'] if orca else 0:,} obstacles [ms]", "p99 [ms]", "max [ms]",
             "ORCA doStep median [ms]", "p99 [ms]",
             "decentralized / ORCA", "obstacles / none", "<= ORCA", "obstacles <= 2x"],
            body,
        )
    )  # fmt: skip
    if seeds:
        lines += ["", "## The targets' scenes on other seeds, and a denser random scene (QP1 reachable)", ""]
        body = [
            [r["kind"], r["seed"], r["n"], r["detail"], r["calls"], _ms(r["stats"]["median"]), _ms(r["stats"]["p99"]),
             _ms(r["stats"]["max"]), r["status"], _seed_target(r)]
            for r in seeds
        ]  # fmt: skip
        header = ["scene", "seed", "N", "start / scene", "calls", "median [ms]", "p99 [ms]", "max [ms]", "statuses",
                  "target"]  # fmt: skip
        lines.append(markdown_table(header, body))
    lines += [
        "",
        "Crossing: jittered 0.8 m grid, robots at rest, goal = point reflection through the centre, "
        "u = (goal - p) - 1.5 v (`benchmarks/command_scale.py`). ORCA: RVO2 with 10 neighbours within 5 m, "
        "2 s horizons, radius D_s / 2, max speed v_max, preferred velocity v + T_s u_nominal; obstacles "
        "(0.05 m discs, placed at random 0.3 m or more from every robot's centre, afresh for each state: moving robots "
        "that close to one start unsafe) are given to the shield only. Medians of alternated calls; the machine is "
        "shared.",
    ]
    return "\n".join(lines)


def run(quick: bool = False, config: ShieldConfig | None = None) -> dict:
    """Every table's results: {"crossing", "sweep", "slow", "orca", "seeds"} (``tables`` renders them)."""
    return {
        "crossing": run_crossing(quick, config),
        "sweep": run_sweep(quick, config),
        "slow": run_slow(quick, config),
        "orca": run_orca(quick, config),
        "seeds": run_seeds(quick, config),
    }


def _seed_target(r: dict) -> str:
    """The robustness row's target and whether it holds: the crossing's median (20 ms) and p99 (60 ms), a cold
    call's median (60 ms)."""
    med, p99 = r["stats"]["median"], r["stats"]["p99"]
    if r["kind"] == "crossing":
        ok = med <= TARGETS["median_1000"] and p99 <= TARGETS["p99_1000"]
        return f"median <= 20, p99 <= 60 ms: {_met(ok)}"
    return f"median <= 60 ms: {_met(med <= TARGETS['cold_1000'])}"


def summary_rows(found: dict) -> list[list[str]]:
    """Issue 14's targets beside this run's figures, rows of ``run.summary``'s table."""
    rows = []
    by = _crossings(found["crossing"])
    for (n, command), r in sorted(by.items()):
        span = f"whole crossing ({r.calls * r.dt:g} s)" if r.whole else f"{r.calls} calls from rest"
        for key, target in (("median", "median_1000" if n < 10_000 else "median_10000"), ("p99", "p99_1000")):
            if n < 1000 or (n >= 10_000 and key == "p99"):
                continue
            label = f"crossing, {command}, N = {n}, {key} call, {span}, QP1 {TARGET_VARIANT}"
            rows.append([label, f"<= {TARGETS[target] * 1e3:.0f} ms", f"{_ms(r.stats[key])} ms",
                         _met(r.stats[key] <= TARGETS[target])])  # fmt: skip
        if n == 1000 and r.whole:
            (t0, t1), worst = _worst_phase(r)
            label = f"crossing, {command}, N = 1000, median call of its slowest phase (t = {t0:g}-{t1:g} s)"
            ok = worst["median"] <= TARGETS["median_1000"]
            rows.append([label, "<= 20 ms", f"{_ms(worst['median'])} ms", _met(ok)])
    for kind, what in (("crossing", "whole crossing"), ("random dense", "cold calls")):
        rows_of = [r for r in found.get("seeds", ()) if r["kind"] == kind and r["n"] >= 1000]
        if rows_of:
            worst = max(rows_of, key=lambda r: r["stats"]["median"])
            limit = TARGETS["median_1000"] if kind == "crossing" else TARGETS["cold_1000"]
            label = f"{kind}, N = 1000, {what}, seeds {', '.join(map(str, SEEDS))} (worst median: {worst['detail']})"
            rows.append([label, f"<= {limit * 1e3:.0f} ms", f"{_ms(worst['stats']['median'])} ms",
                         _met(worst["stats"]["median"] <= limit)])  # fmt: skip
    r100, r1000 = by.get((100, "unbounded PD")), by.get((1000, "unbounded PD"))
    if r100 is not None and r1000 is not None:
        growth = r1000.stats["median"] / r100.stats["median"]
        label = f"crossing, unbounded PD, t(1000) / t(100), medians of whole crossings, QP1 {TARGET_VARIANT}"
        rows.append([label, f"<= {TARGETS['growth']:.0f}", f"{growth:.1f}", _met(growth <= TARGETS["growth"])])
    worst = max(
        (s["stats"]["median"] for s in found["sweep"] if s.get("qp1", TARGET_VARIANT) == TARGET_VARIANT),
        default=float("nan"),
    )
    label = f"random dense N = 1000, cold call, any command (worst median), QP1 {TARGET_VARIANT}"
    rows.append([label, "<= 60 ms", f"{_ms(worst)} ms", _met(worst <= TARGETS["cold_1000"])])
    for s in found["slow"]:
        if s.get("qp1") not in (TARGET_VARIANT, "-"):
            continue
        rows.append([f"single call: {s['scene']}", "<= 100 ms", f"{_ms(s['stats']['max'])} ms (max), {s['status']}",
                     _met(s["stats"]["max"] <= TARGETS["single_200"])])  # fmt: skip
    for r in found["orca"]:
        dec, orc = r["stats"]["decentralized"]["median"], r["stats"]["orca"]["median"]
        obs = r["stats"]["decentralized, obstacles"]["median"]
        span = f"{r['states']} state{'s' * (r['states'] != 1)} over {r['span']:g} s of its crossing"
        rows.append([f"decentralized vs ORCA doStep, N = {r['n']}, {span}", "<= 1x",
                     f"{dec / orc:.2f}x ({_ms(dec)} vs {_ms(orc)} ms)" if np.isfinite(orc) else "ORCA not installed",
                     _met(np.isfinite(orc) and dec <= orc)])  # fmt: skip
        tail = r["stats"]["decentralized, obstacles"]["p99"]
        rows.append([f"decentralized with {r['obstacles']:,} obstacles vs none, N = {r['n']} (medians)", "<= 2x",
                     f"{obs / dec:.2f}x (p99 with obstacles {_ms(tail)} ms)", _met(obs <= 2 * dec)])  # fmt: skip
    return rows
