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
    calls: int  # timed calls per contender, independent calls
    ours: dict[str, float]  # mode -> median independent call [s] (warm_start=False: nothing carried over)
    robotarium: float  # median call [s], same states
    loop_calls: int = 0  # timed calls per contender in the control loop
    loop: dict[str, float] | None = None  # mode -> median call [s] on consecutive states, warm-started
    loop_robotarium: float = float("nan")  # median call [s] on the same consecutive states


def _robotarium_inputs(states: np.ndarray, u_nominal: np.ndarray, dt: float, si_to_uni):
    """Poses (3, N) [x, y, theta] and unicycle commands (2, N) [v, omega] for the Robotarium certificate."""
    poses = np.ascontiguousarray(states[:, [0, 1, 3]].T)
    v, phi = states[:, 2], states[:, 3]
    velocity = np.stack([v * np.cos(phi), v * np.sin(phi)]) + dt * u_nominal.T  # (2, N)
    return poses, si_to_uni(velocity, poses)


def compare(pool: Pool, repeats: int, loop_repeats: int = 1) -> Comparison:
    """Independent calls on the pool's samples, then a control loop over its windows, alternating
    ours and Robotarium's per state.

    Independent calls use ``warm_start=False``, so repeating a state cannot warm-start from itself.
    In the loop each window is run in order by a warm-starting shield, reset and primed with the
    step before the window (as the loop's previous call would have), ``loop_repeats`` times.
    """
    from rps.utilities.barrier_certificates import create_unicycle_barrier_certificate
    from rps.utilities.transformations import create_si_to_uni_mapping

    config = ShieldConfig()
    cold = {mode: CascadedCBFShield(ShieldConfig(mode=mode, warm_start=False)) for mode in MODES}
    warm = {mode: CascadedCBFShield(ShieldConfig(mode=mode)) for mode in MODES}
    # safety_radius: centre distance D_s, as ours; the certificate adds its projection distance itself
    certificate = create_unicycle_barrier_certificate(
        safety_radius=config.safe_distance, projection_distance=PROJECTION_DISTANCE
    )
    si_to_uni, _ = create_si_to_uni_mapping(projection_distance=PROJECTION_DISTANCE)

    def theirs(states, u_nominal):
        poses, dxu = _robotarium_inputs(states, u_nominal, config.dt, si_to_uni)
        return lambda: certificate(dxu.copy(), poses)

    def timed(calls, times):
        for name, call in calls.items():
            t0 = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - t0)

    times: dict[str, list[float]] = {**{m: [] for m in MODES}, "robotarium": []}
    for sample in pool.samples:
        calls = {
            **{m: (lambda s=cold[m], x=sample: s.filter(x.states, x.u_nominal, x.obstacles)) for m in MODES},
            "robotarium": theirs(sample.states, sample.u_nominal),
        }
        for call in calls.values():  # warm-up
            call()
        gc.disable()
        try:
            for _ in range(repeats):
                timed(calls, times)
        finally:
            gc.enable()
    loop: dict[str, list[float]] = {**{m: [] for m in MODES}, "robotarium": []}
    for window in pool.windows:
        certificates = [theirs(s, u) for s, u in zip(window.states[1:], window.u_nominal[1:], strict=True)]
        for _ in range(loop_repeats):
            for shield in warm.values():
                shield.reset()
                shield.filter(window.states[0], window.u_nominal[0], window.obstacles)  # the loop's previous call
            gc.disable()
            try:
                for t, certificate_call in enumerate(certificates, start=1):
                    x, u, o = window.states[t], window.u_nominal[t], window.obstacles
                    calls = {m: (lambda s=warm[m], x=x, u=u, o=o: s.filter(x, u, o)) for m in MODES}
                    calls["robotarium"] = certificate_call
                    timed(calls, loop)
            finally:
                gc.enable()
    return Comparison(
        pool.n,
        pool.nominal,
        len(times["robotarium"]),
        {m: float(np.median(times[m])) for m in MODES},
        float(np.median(times["robotarium"])),
        len(loop["robotarium"]),
        {m: float(np.median(loop[m])) for m in MODES} if loop["robotarium"] else None,
        float(np.median(loop["robotarium"])) if loop["robotarium"] else float("nan"),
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
            loop_repeats = {6: 8, 20: 4, 100: 1}[n] // (4 if quick else 1) or 1
            pool = pools[n]
            steps = sum(w.states.shape[0] - 1 for w in pool.windows)
            progress(
                f"robotarium N={n} ({pool.nominal}): {len(pool.samples)} states x {repeats} alternating calls, "
                f"then a control loop over {len(pool.windows)} windows ({steps} steps) x {loop_repeats}"
            )
            results.append(compare(pool, repeats, loop_repeats))
    return results


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:,.3f}" if seconds < 0.01 else f"{seconds * 1e3:,.1f}"


def table(results: list[Comparison]) -> str:
    if not results:
        return "Robotarium not installed (`pip install robotarium-python-simulator`): no comparison."
    header = [
        "N",
        "nominal",
        "calls",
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
        for label, calls, theirs, ours in (
            ("control loop", r.loop_calls, r.loop_robotarium, r.loop),
            ("independent calls", r.calls, r.robotarium, r.ours),
        ):
            if ours is None:
                continue
            up = {m: theirs / ours[m] for m in MODES}
            target = TARGETS.get(r.n)
            body.append(
                [
                    r.n,
                    f"`{r.nominal}`, {label}",
                    calls,
                    _ms(theirs),
                    _ms(ours["cascaded"]),
                    _ms(ours["fl_qp2"]),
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
            "states (`common.sample_pool`: states where our QPs are active). **Control loop**: consecutive "
            "states (`common.Window`), each window run in order by a shield with the default "
            "`warm_start=True`, which starts each QP from the active set of its previous call, as it does "
            "inside a control loop; the shield is reset and primed with the step before the window. "
            "**Independent calls**: single states spread over the rollouts, `warm_start=False`, so nothing "
            "carries over between calls. Robotarium's certificate keeps no state between calls. Robotarium: "
            "`create_unicycle_barrier_certificate(safety_radius=D_s, projection_distance=0.05)`, pairs only; "
            "ours: `CascadedCBFShield(ShieldConfig(mode=...)).filter` with default `solver='auto'`, pairs and "
            "the scene's obstacles, two QPs for `cascaded`. Nominal policies of the rollouts (the Robotarium "
            "certificate gets the velocity each one commands): "
            + "; ".join(f"`{k}`: {v}" for k, v in NOMINALS.items())
            + ".",
        ]
    )
