"""Shared pieces of the benchmarks: states sampled from closed-loop rollouts, the QPs they pose, tables.

States come from rollouts of the paper's cascaded shield with the PD formation policy (15), so the
benchmarks time the shield where it works, not on scenes where every QP is skipped by the shortcut.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import sys
import time
from dataclasses import dataclass

import numpy as np

from agents import scenario_policy
from evaluation.rollout import rollout
from safe_swarm_env.scenarios import make_scenario
from shields import CascadedCBFShield, ShieldConfig
from shields.barriers import double_integrator_matrix, unicycle_matrix
from shields.linearization import feedback_linearize
from shields.sampled import class_k_term
from shields.unicycle import input_bounds

SIZES = (6, 20, 100)
LAYERS = ("qp1", "qp2")


def progress(message: str) -> None:
    """One progress line on stderr, so the tables on stdout stay clean."""
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Sample:
    """One shield input taken from a closed-loop rollout."""

    states: np.ndarray  # (N, 4) [x, y, v, phi]
    u_nominal: np.ndarray  # (N, 2) Cartesian acceleration of the PD policy
    obstacles: np.ndarray | None  # (M, 3) [x, y, r]
    source: str  # "<scenario> seed <s> step <t>"


@dataclass(frozen=True)
class LayerProblem:
    """The QP one shield layer poses, in the form ``shields.qp.solve_cbf_qp`` hands to the backend.

    min 1/2 x^T P x + q^T x  s.t.  G x <= h,  lb <= x <= ub, with P = diag(weights),
    q = -weights * reference, G = -A, h = c (the CBF rows A x + c >= 0).
    """

    weights: np.ndarray  # (n,)
    reference: np.ndarray  # (n,)
    A: np.ndarray  # (m, n) dense, as the shield builds it
    c: np.ndarray  # (m,)
    lb: np.ndarray  # (n,), -inf where unbounded
    ub: np.ndarray  # (n,), +inf where unbounded

    @property
    def uses_solver(self) -> bool:
        """False when the clipped reference satisfies every row: the shield's shortcut, no backend call."""
        start = np.clip(self.reference, self.lb, self.ub)
        return bool(self.A.shape[0]) and not bool(np.all(self.A @ start + self.c >= 0.0))

    def violation(self, x: np.ndarray) -> float:
        """Largest CBF-row or bound violation of a candidate solution x (n,)."""
        rows = -(self.A @ x + self.c)
        return float(max(rows.max(initial=0.0), (self.lb - x).max(initial=0.0), (x - self.ub).max(initial=0.0)))


def layer_problems(shield: CascadedCBFShield, sample: Sample) -> dict[str, LayerProblem]:
    """QP1 and QP2 of one ``filter`` call, built with the shield's own kernels (QP1 only when cascaded).

    QP2's reference is the FL of QP1's output for "cascaded" and of the nominal for "fl_qp2",
    exactly as ``CascadedCBFShield.filter`` chains them.
    """
    cfg = shield.config
    n = sample.states.shape[0]
    rows = shield._rows(sample.states, sample.obstacles)  # the lead's internal; same rows as filter()
    c = rows.drift + class_k_term(rows, sample.states, cfg)  # the shield's own row constants
    _, info = shield.filter(sample.states, sample.u_nominal, sample.obstacles)
    problems = {}
    if cfg.mode == "cascaded":
        free = np.full(2 * n, np.inf)
        problems["qp1"] = LayerProblem(
            np.ones(2 * n), sample.u_nominal.ravel(), double_integrator_matrix(rows, n), c, -free, free
        )
    lo, hi = input_bounds(sample.states, cfg)
    u_fl = feedback_linearize(sample.states, info["u_qp1"], cfg)
    problems["qp2"] = LayerProblem(
        np.tile(np.asarray(cfg.H, dtype=float), n),
        u_fl.ravel(),
        unicycle_matrix(rows, sample.states),
        c,
        lo.ravel(),
        hi.ravel(),
    )
    return problems


# Scenes per swarm size: (scenario, seeds, rollout steps, check stride). The random scene cannot
# place 100 robots (scenarios._spread gives up), so N = 100 samples antipodal swaps only.
_SCENES = {
    6: (("antipodal", "random"), (0, 1), 400, 4),
    20: (("antipodal", "random"), (0, 1), 400, 4),
    100: (("antipodal",), (0, 1), 120, 8),
}
_QUICK_STEPS = {6: 200, 20: 200, 100: 40}
# The nominal saturated at a_max (what ``make_policy("pd")`` feeds the env) meets later and softer:
# N = 100 needs a crossing and a longer antipodal rollout (robots meet after about 12 s).
_SCENES_SATURATED = {**_SCENES, 100: (("crossing", "antipodal"), (0, 1), 700, 8)}
_QUICK_STEPS_SATURATED = {**_QUICK_STEPS, 100: 200}
NOMINALS = {
    "pd": "the paper's PD (15) as printed, unbounded",
    "pd_saturated": "the PD with its norm saturated at a_max, as make_policy('pd') feeds the env",
}


@dataclass(frozen=True)
class Window:
    """Consecutive rollout states, as a control loop meets them: step 0 primes the shield, 1.. are timed."""

    states: np.ndarray  # (L + 1, N, 4)
    u_nominal: np.ndarray  # (L + 1, N, 2)
    obstacles: np.ndarray | None
    source: str  # "<scenario> seed <s> steps <t0>-<t1>"


@dataclass(frozen=True)
class Pool:
    """Active samples of one swarm size and how often the rollout states needed a solver at all."""

    n: int
    samples: list[Sample]
    checked: int  # rollout states examined
    active: int  # of which QP1 or QP2 (cascaded) hit the solver
    nominal: str = "pd"  # a key of NOMINALS
    windows: tuple[Window, ...] = ()  # consecutive states that start at some of the samples


# windows per pool and timed steps per window (full run; --quick takes a quarter of the windows)
WINDOWS = {6: (8, 25), 20: (8, 25), 100: (4, 10)}


def sample_pool(n: int, size: int, quick: bool = False, nominal: str = "pd") -> Pool:
    """Up to ``size`` states of N = n robots, evenly spread over the rollout steps where a QP is active.

    ``nominal``: "pd" (unbounded, up to tens of m/s^2 on large circles) or "pd_saturated" (norm <= a_max).
    """
    if nominal not in NOMINALS:
        raise ValueError(f"nominal must be one of {sorted(NOMINALS)}, got {nominal!r}")
    saturated = nominal == "pd_saturated"
    names, seeds, steps, stride = (_SCENES_SATURATED if saturated else _SCENES)[n]
    if quick:
        steps, seeds = (_QUICK_STEPS_SATURATED if saturated else _QUICK_STEPS)[n], seeds[:1]
    config = ShieldConfig()
    shield = CascadedCBFShield(config)
    active, checked, where = [], 0, []
    for name in names:
        for seed in seeds:
            scenario = make_scenario(name, np.random.default_rng(seed), n)
            progress(f"rollout {name} N={n} seed {seed}: {steps} steps, nominal {nominal}")
            policy = scenario_policy(scenario, max_accel=config.a_max if saturated else None)
            traj = rollout(scenario, policy, config, "cascaded", steps=steps)
            obstacles = scenario.obstacles if scenario.obstacles.shape[0] else None
            if scenario.safe_distance is not None:
                raise ValueError(f"scenario {name} overrides D_s; the benchmark assumes the default config")
            for t in range(0, steps, stride):
                sample = Sample(traj.states[t], traj.nominal[t], obstacles, f"{name} seed {seed} step {t}")
                checked += 1
                if any(p.uses_solver for p in layer_problems(shield, sample).values()):
                    active.append(sample)
                    where.append((traj, obstacles, f"{name} seed {seed}", t))
    if not active:
        raise RuntimeError(f"no rollout state at N={n} made a QP active; the benchmark would time shortcuts only")
    keep = np.unique(np.linspace(0, len(active) - 1, min(size, len(active))).round().astype(int))
    count, length = WINDOWS[n]
    count = max(1, count // 4) if quick else count
    windows = []
    for k in keep[:: max(1, len(keep) // count)][:count]:  # windows start at evenly spread samples
        traj, obstacles, source, t = where[k]
        t0 = max(min(t, steps - length) - 1, 0)  # the priming step, then `length` timed ones
        span = slice(t0, t0 + length + 1)
        windows.append(Window(traj.states[span], traj.nominal[span], obstacles, f"{source} steps {t0}-{t0 + length}"))
    return Pool(n, [active[k] for k in keep], checked, len(active), nominal, tuple(windows))


def percentiles(values) -> tuple[float, float]:
    """Median and 90th percentile."""
    values = np.asarray(values, dtype=float)
    return float(np.median(values)), float(np.percentile(values, 90))


def markdown_table(header: list[str], rows: list[list]) -> str:
    """A GitHub Markdown table; cells are rendered with str()."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


_PACKAGES = (
    "numpy",
    "scipy",
    "qpsolvers",
    "clarabel",
    "daqp",
    "highspy",
    "osqp",
    "piqp",
    "proxsuite",
    "quadprog",
    "robotarium-python-simulator",
    "cvxopt",
    "mpe2",
    "vmas",
    "torch",
)


def machine_summary() -> str:
    """Core count, CPU, Python and package versions, as a Markdown paragraph."""
    versions = []
    for package in _PACKAGES:
        try:
            versions.append(f"{package} {importlib.metadata.version(package)}")
        except importlib.metadata.PackageNotFoundError:
            continue
    return (
        f"os.cpu_count() = {os.cpu_count()}; {platform.processor() or platform.machine()}; "
        f"Python {platform.python_version()}; " + ", ".join(versions) + ". "
        "The machine is shared and noisy: read medians, not minima or means."
    )
