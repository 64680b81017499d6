"""Every installed qpsolvers backend on the QP1 and QP2 problems the shield really poses.

Each solve goes through ``shields.qp.backend_solve``, the shield's own adapter, so the times include
what the shield pays for qpsolvers (problem checks, dense-to-sparse conversion). Only problems that
reach the backend are used (the feasible-reference shortcut never calls one), and of those only the
feasible ones (clarabel solves them): an infeasible QP goes to the relaxed rung whatever the backend.
Accuracy is the largest |x - x_clarabel| over the problems, clarabel (interior point, default
tolerances) being the reference; "rejected" counts solutions the shield's feasibility check would
refuse, sending the call down to the relaxed rung of the ladder. Each backend runs in a forked child
killed after TIMEOUT_S, so a backend that never returns is reported as "hung" instead of stalling.
"""

from __future__ import annotations

import gc
import multiprocessing
import time
from dataclasses import dataclass

import numpy as np
import qpsolvers
from scipy.sparse import csc_matrix

from shields.qp import FEASIBILITY_TOL, backend_solve

from .common import LAYERS, SIZES, LayerProblem, Pool, layer_problems, markdown_table, percentiles, progress

REFERENCE = "clarabel"
BUDGET_S = 20.0  # per backend, layer and size: a slow backend is cut off, not waited for
TIMEOUT_S = 90.0  # a backend that does not return at all (seen: proxqp) is killed and reported


@dataclass(frozen=True)
class SolverResult:
    layer: str
    n: int
    solver: str
    matrices: str  # "dense" (what the shield passes today) or "csc"
    problems: int  # feasible problems solved (infeasible ones are left out, see ``infeasible``)
    median: float  # [s]
    p90: float  # [s]
    max_deviation: float  # max |x - x_clarabel|, nan when not available
    max_violation: float  # largest row / bound violation of a returned solution
    failed: int  # backend returned nothing
    rejected: int  # solution above the shield's feasibility tolerance
    hung: bool = False  # killed after TIMEOUT_S inside one solve

    @property
    def usable(self) -> bool:
        return self.failed == 0 and self.rejected == 0 and self.problems > 0 and not self.hung


def solver_problems(pool: Pool) -> tuple[dict[str, list[LayerProblem]], dict[str, int]]:
    """QP1 and QP2 problems of the pool's states that reach a backend (cascaded shield), split off the
    infeasible ones (clarabel finds no solution: the shield then takes the relaxed rung), with their count.
    """
    from shields import CascadedCBFShield, ShieldConfig

    shield = CascadedCBFShield(ShieldConfig(mode="cascaded"))
    out = {layer: [] for layer in LAYERS}
    infeasible = dict.fromkeys(LAYERS, 0)
    for sample in pool.samples:
        for layer, problem in layer_problems(shield, sample).items():
            if not problem.uses_solver:
                continue
            if backend_solve(*_matrices(problem, "dense"), REFERENCE) is None:
                infeasible[layer] += 1
            else:
                out[layer].append(problem)
    return out, infeasible


def _matrices(problem: LayerProblem, kind: str):
    P, G = np.diag(problem.weights), -problem.A
    if kind == "csc":
        P, G = csc_matrix(P), csc_matrix(G)
    return P, -problem.weights * problem.reference, G, problem.c, problem.lb, problem.ub


def bench_solver(
    problems: list[LayerProblem], solver: str, kind: str, repeats: int, reference: list | None
) -> tuple[list, list[float], int, int, float, float]:
    """Solutions, per-call times, failure and rejection counts, max deviation and violation."""
    solutions, times = [], []
    failed = rejected = 0
    deviation = violation = 0.0
    spent = 0.0
    for k, problem in enumerate(problems):
        args = _matrices(problem, kind)
        x = backend_solve(*args, solver)  # warm-up: first-call imports and caches
        solutions.append(x)
        if x is None:
            failed += 1
            continue
        v = problem.violation(x)
        violation = max(violation, v)
        rejected += v > FEASIBILITY_TOL * (1 + np.abs(problem.c).max())
        if reference is not None and reference[k] is not None:
            deviation = max(deviation, float(np.abs(x - reference[k]).max()))
        gc.disable()
        try:
            for _ in range(repeats):
                t0 = time.perf_counter()
                backend_solve(*args, solver)
                times.append(time.perf_counter() - t0)
        finally:
            gc.enable()
        spent += sum(times[-repeats:])
        if spent > BUDGET_S:
            progress(f"  {solver} ({kind}) over its {BUDGET_S:.0f} s budget after {k + 1} problems")
            break
    return solutions, times, failed, rejected, deviation, violation


def _child(conn, problems, solver, kind, repeats, reference) -> None:
    conn.send(bench_solver(problems, solver, kind, repeats, reference))
    conn.close()


def bench_isolated(problems, solver, kind, repeats, reference):
    """``bench_solver`` in a forked child, killed after TIMEOUT_S; None when it hung."""
    context = multiprocessing.get_context("fork")
    parent, child = context.Pipe(duplex=False)
    process = context.Process(target=_child, args=(child, problems, solver, kind, repeats, reference))
    process.start()
    child.close()
    result = parent.recv() if parent.poll(TIMEOUT_S) else None
    if result is None:
        process.kill()
        progress(f"  {solver} ({kind}) did not return within {TIMEOUT_S:.0f} s: killed, reported as hung")
    process.join()
    return result


def repeats_for(n: int, quick: bool) -> int:
    full = {6: 50, 20: 20, 100: 2}
    return max(1, full[n] // (10 if quick else 1))


def run(pools: dict[int, Pool], quick: bool = False) -> list[SolverResult]:
    backends = sorted(qpsolvers.available_solvers)
    if REFERENCE in backends:  # the reference runs first, so every other backend can be compared to it
        backends.remove(REFERENCE)
        backends.insert(0, REFERENCE)
    results = []
    for n in SIZES:
        problems, infeasible = solver_problems(pools[n])
        for layer, count in infeasible.items():
            if count:
                progress(f"solvers {layer} N={n}: {count} infeasible problems left out (clarabel finds none)")
        repeats = repeats_for(n, quick)
        for layer in LAYERS:
            reference = None
            for solver in backends:
                kinds = ["dense"] + (["csc"] if solver in qpsolvers.sparse_solvers else [])
                for kind in kinds:
                    progress(f"solvers {layer} N={n} {solver} ({kind}): {len(problems[layer])} problems x {repeats}")
                    if not problems[layer]:
                        continue
                    outcome = bench_isolated(problems[layer], solver, kind, repeats, reference)
                    if outcome is None:
                        nan = float("nan")
                        results.append(SolverResult(layer, n, solver, kind, 0, nan, nan, nan, nan, 0, 0, hung=True))
                        continue
                    sols, times, failed, rejected, dev, viol = outcome
                    if solver == REFERENCE and kind == "dense":
                        reference = sols
                    med, p90 = percentiles(times) if times else (float("nan"), float("nan"))
                    results.append(
                        SolverResult(
                            layer,
                            n,
                            solver,
                            kind,
                            len(sols),
                            med,
                            p90,
                            dev if reference is not None else float("nan"),
                            viol,
                            failed,
                            rejected,
                        )
                    )
    return results


def _us(seconds: float) -> str:
    return "-" if not np.isfinite(seconds) else f"{seconds * 1e6:,.0f}"


def winners(results: list[SolverResult]) -> dict[tuple[str, int], SolverResult]:
    """Fastest usable backend (no failure, no rejected solution) per layer and size."""
    best = {}
    for r in results:
        key = (r.layer, r.n)
        if r.usable and (key not in best or r.median < best[key].median):
            best[key] = r
    return best


def _find(results, layer, n, solver, matrices="dense"):
    return next((r for r in results if (r.layer, r.n, r.solver, r.matrices) == (layer, n, solver, matrices)), None)


def table(results: list[SolverResult]) -> str:
    header = [
        "layer",
        "N",
        "backend",
        "matrices",
        "problems",
        "median [us]",
        "p90 [us]",
        "max abs dev vs clarabel",
        "max violation",
        "failed",
        "rejected",
    ]
    body = [
        [
            r.layer.upper(),
            r.n,
            r.solver,
            r.matrices,
            r.problems,
            _us(r.median),
            _us(r.p90),
            "ref" if (r.solver, r.matrices) == (REFERENCE, "dense") else f"{r.max_deviation:.1e}",
            f"{r.max_violation:.1e}",
            r.failed,
            "hung" if r.hung else r.rejected,
        ]
        for r in results
    ]
    best = winners(results)
    summary_rows = []
    for (layer, n), w in sorted(best.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        daqp = _find(results, layer, n, "daqp")
        ratio = f"{daqp.median / w.median:.2f}x" if daqp and daqp.usable else "n/a"
        summary_rows.append(
            [layer.upper(), n, f"{w.solver} ({w.matrices})", _us(w.median), _us(daqp.median) if daqp else "-", ratio]
        )
    summary = markdown_table(
        ["layer", "N", "fastest usable backend", "its median [us]", "daqp median [us]", "daqp / fastest"],
        summary_rows,
    )
    verdict = [
        f"- N = {n}: " + "; ".join(f"{w.layer.upper()} {w.solver} ({w.matrices}) {_us(w.median)} us" for w in ws)
        for n in SIZES
        if (ws := [best[(layer, n)] for layer in LAYERS if (layer, n) in best])
    ]
    return "\n".join(
        [
            "Fastest usable backend per size (median solve through the shield's adapter):",
            "",
            *verdict,
            "",
            "Fastest backend per layer and size (usable = no failure and no solution the shield would reject):",
            "",
            summary,
            "",
            "All backends (`dense`: the numpy arrays the shield builds today, which `backend_solve` converts "
            "to CSC itself for the sparse-only backends clarabel, highs and osqp; `csc`: the problem handed "
            "over as scipy CSC matrices, for every sparse-capable backend):",
            "",
            markdown_table(header, body),
        ]
    )
