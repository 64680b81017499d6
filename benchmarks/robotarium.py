"""One shield call beside the Robotarium unicycle barrier certificate, on the same states, N = 6, 20, 100.

The reference is ``rps.utilities.barrier_certificates.create_unicycle_barrier_certificate`` from
PyPI ``robotarium-python-simulator`` (cvxopt underneath, with the tolerances it sets at import).
Both get the poses of the rollout states of ``common.sample_pool``; the Robotarium certificate takes
unicycle velocity commands [v, omega], so its command is the velocity our nominal acceleration
reaches in one step, p_dot + dt u_nominal, mapped to [v, omega] with Robotarium's own si-to-unicycle
map. It filters robot pairs only (one QP, single integrator, no obstacles, no acceleration limits);
ours runs two QPs on the unicycle with actuator limits and the scene's obstacles, so it does more work.
Calls alternate ours / theirs per state so machine noise hits both alike.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass

import numpy as np

from shields import CascadedCBFShield, ShieldConfig

from .common import NOMINALS, SIZES, Pool, markdown_table, progress

TARGETS = {6: 10.0, 20: 20.0, 100: 100.0}  # issue 5: ours must be this many times faster
MODES = ("cascaded", "fl_qp2")
PROJECTION_DISTANCE = 0.05  # [m] Robotarium's default look-ahead point of its unicycle map


def robotarium_available() -> bool:
    try:
        import rps.utilities.barrier_certificates  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass(frozen=True)
class Comparison:
    n: int
    nominal: str  # a key of common.NOMINALS
    calls: int  # timed calls per contender
    ours: dict[str, float]  # mode -> median call [s]
    robotarium: float  # median call [s]


def _robotarium_inputs(states: np.ndarray, u_nominal: np.ndarray, dt: float, si_to_uni):
    """Poses (3, N) [x, y, theta] and unicycle commands (2, N) [v, omega] for the Robotarium certificate."""
    poses = np.ascontiguousarray(states[:, [0, 1, 3]].T)
    v, phi = states[:, 2], states[:, 3]
    velocity = np.stack([v * np.cos(phi), v * np.sin(phi)]) + dt * u_nominal.T  # (2, N)
    return poses, si_to_uni(velocity, poses)


def compare(pool: Pool, repeats: int) -> Comparison:
    from rps.utilities.barrier_certificates import create_unicycle_barrier_certificate
    from rps.utilities.transformations import create_si_to_uni_mapping

    config = ShieldConfig()
    shields = {mode: CascadedCBFShield(ShieldConfig(mode=mode)) for mode in MODES}
    # safety_radius: centre distance D_s, as ours; the certificate adds its projection distance itself
    certificate = create_unicycle_barrier_certificate(
        safety_radius=config.safe_distance, projection_distance=PROJECTION_DISTANCE
    )
    si_to_uni, _ = create_si_to_uni_mapping(projection_distance=PROJECTION_DISTANCE)
    times: dict[str, list[float]] = {**{m: [] for m in MODES}, "robotarium": []}
    for sample in pool.samples:
        poses, dxu = _robotarium_inputs(sample.states, sample.u_nominal, config.dt, si_to_uni)
        calls = {
            **{m: (lambda s=shields[m], x=sample: s.filter(x.states, x.u_nominal, x.obstacles)) for m in MODES},
            "robotarium": lambda p=poses, d=dxu: certificate(d.copy(), p),
        }
        for call in calls.values():  # warm-up
            call()
        gc.disable()
        try:
            for _ in range(repeats):
                for name, call in calls.items():
                    t0 = time.perf_counter()
                    call()
                    times[name].append(time.perf_counter() - t0)
        finally:
            gc.enable()
    return Comparison(
        pool.n,
        pool.nominal,
        len(times["robotarium"]),
        {m: float(np.median(times[m])) for m in MODES},
        float(np.median(times["robotarium"])),
    )


def run(pool_sets: list[dict[int, Pool]], quick: bool = False) -> list[Comparison]:
    """One comparison per pool: every size of every pool set (one set per nominal policy)."""
    if not robotarium_available():
        progress("robotarium: robotarium-python-simulator not installed, skipped")
        return []
    results = []
    for pools in pool_sets:
        for n in SIZES:
            repeats = {6: 40, 20: 15, 100: 2}[n] // (4 if quick else 1) or 1
            pool = pools[n]
            progress(f"robotarium N={n} ({pool.nominal}): {len(pool.samples)} states x {repeats} alternating calls")
            results.append(compare(pool, repeats))
    return results


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:,.3f}" if seconds < 0.01 else f"{seconds * 1e3:,.1f}"


def table(results: list[Comparison]) -> str:
    if not results:
        return "Robotarium not installed (`pip install robotarium-python-simulator`): no comparison."
    header = [
        "N",
        "nominal",
        "calls each",
        "Robotarium [ms]",
        "ours cascaded [ms]",
        "ours fl_qp2 [ms]",
        "speed-up cascaded",
        "speed-up fl_qp2",
        "target",
        "met (cascaded)",
    ]
    body = []
    for r in results:
        up = {m: r.robotarium / r.ours[m] for m in MODES}
        target = TARGETS.get(r.n)
        body.append(
            [
                r.n,
                f"`{r.nominal}`",
                r.calls,
                _ms(r.robotarium),
                _ms(r.ours["cascaded"]),
                _ms(r.ours["fl_qp2"]),
                f"{up['cascaded']:.1f}x",
                f"{up['fl_qp2']:.1f}x",
                f">= {target:.0f}x" if target else "-",
                ("yes" if up["cascaded"] >= target else "**no**") if target else "-",
            ]
        )
    return "\n".join(
        [
            markdown_table(header, body),
            "",
            "Medians of the wall time around one call, alternating ours and Robotarium's on the same rollout "
            "states (`common.sample_pool`: states where our QPs are active). Robotarium: "
            "`create_unicycle_barrier_certificate(safety_radius=D_s, projection_distance=0.05)`, pairs only; "
            "ours: `CascadedCBFShield(ShieldConfig(mode=...)).filter` with default `solver='auto'`, pairs and "
            "the scene's obstacles, two QPs for `cascaded`. Nominal policies of the rollouts (the Robotarium "
            "certificate gets the velocity each one commands): "
            + "; ".join(f"`{k}`: {v}" for k, v in NOMINALS.items())
            + ".",
        ]
    )
