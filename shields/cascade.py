"""CascadedCBFShield: QP1 (mass point) -> FL (10, 18-19) -> QP2 (unicycle), the paper's Sec. IV."""

from __future__ import annotations

import math
import time

import numpy as np

from ._compile import jit, registers_warm_up, warm_up
from .barriers import batch_obstacle_pairs, double_integrator_constraints, unicycle_constraints
from .config import MAX_MAGNITUDE, ShieldConfig, real_array
from .decentralized import Decentralized
from .linearization import feedback_linearize
from .mass_point import MassPointQP
from .neighbours import answer_acceleration, box_acceleration, interaction_reach, shield_rows
from .passes import Pass
from .qp.backends import FEASIBILITY_TOL
from .sampled import class_k_term, parameters
from .unicycle import UnicycleQP, clip_to_limits, input_bounds, unshielded_input


def _checked(name: str, value, columns: int, n_rows: int | None = None, bound: float = np.inf) -> np.ndarray:
    """``value`` as a C-contiguous float array (n, columns), every entry finite and |entry| <= ``bound``."""
    array = np.ascontiguousarray(real_array(name, value), dtype=float)  # one layout: the kernels compile once
    if array.ndim != 2 or array.shape[1] != columns:
        raise ValueError(f"{name} must have shape (n, {columns}), got {array.shape}")
    if n_rows is not None and array.shape[0] != n_rows:
        raise ValueError(f"{name} must have {n_rows} rows (one per robot), got {array.shape[0]}")
    # one compiled pass (no BLAS call: a threaded dot of 40,000 entries took 8 ms on a loaded 2-core machine, and
    # no overflow warning); only a failed test needs the full check
    if not _within(array.ravel(), bound):
        if not np.isfinite(array).all():
            raise ValueError(f"{name} contains NaN or inf")
        if np.abs(array).max() > bound:
            raise ValueError(
                f"{name} has entries beyond the shield's domain |value| <= {bound:g} (README 'Bad input'), "
                f"largest {np.abs(array).max():g}"
            )
    return array


@jit
def _within(values, bound):
    """Whether every entry of values (K,) is finite with |entry| <= bound (NaN fails every comparison)."""
    for k in range(values.shape[0]):
        size = abs(values[k])
        if not size <= bound or size == math.inf:
            return False
    return True


# the rows are posed for the pairs within the reach of each robot's expected acceleration (``interaction_reach``
# with ``accel``), not its box's: the last call's answer times this, at least a_max (what a robot at rest can do:
# |p_ddot| = |a|, omega v = 0), or on a first call the nominal command times this, at least the box of a robot at
# rest (sqrt(2) a_max, QP1's reachable corner); a robot whose answer exceeds it gets this times its answer
# (``CascadedCBFShield._posed``). Session 12 lowered the floor after a remembered answer from the resting box to
# a_max: 63,000 rows instead of 77,000 on the N = 1000 crossing once the robots meet, the same answers, 11% faster
# (paired calls on the same states), no more re-posed calls there, from rest or at N = 10,000. On a first call the
# answer is guessed from the nominal, and a_max there re-posed the rows of a coincident crowd (11 -> 16 ms)
REACH_GROWTH = 1.5
# cascade runs with answer-bounded reaches before every robot takes its box's reach (the rows a box-only shield poses)
REACH_PASSES = 2
_PER_ROBOT = ("u_nominal", "u_qp1", "u_fl", "u_qp2", "intervention", "intervention_qp1")  # info arrays over robots


@jit
def _row_distance(u, v):
    """Per-robot Euclidean distance (N,) between two input arrays (N, 2): the info's intervention."""
    out = np.empty(u.shape[0])
    for k in range(u.shape[0]):
        out[k] = math.sqrt((u[k, 0] - v[k, 0]) ** 2 + (u[k, 1] - v[k, 1]) ** 2)
    return out


@jit
def _row_summary(i, j, h, u, reference):
    """The info's barrier_pairs ``np.column_stack((i, j))`` (M, 2), min h (inf without rows) and
    intervention ``_row_distance(u, reference)`` (N,), in one pass."""
    pairs = np.empty((i.shape[0], 2), dtype=np.int64)
    lowest = np.inf
    for r in range(i.shape[0]):
        pairs[r, 0], pairs[r, 1] = i[r], j[r]
        lowest = min(lowest, h[r])
    return pairs, lowest, _row_distance(u, reference)


@registers_warm_up
def _warm_up() -> None:
    _row_distance(np.ones((2, 2)), np.zeros((2, 2)))
    _within(np.ones(4), 1.0)
    _row_summary(
        np.array([0, 0], dtype=np.intp), np.array([1, -1], dtype=np.intp), np.ones(2), np.ones((2, 2)), np.ones((2, 2))
    )


class Centralized:
    """Modes "cascaded" and "fl_qp2": QP1 (mass point, skipped for fl_qp2) -> FL (10), (18)-(19) -> QP2 (unicycle),
    each QP a layer object that keeps its own active set (``ShieldConfig.warm_start``)."""

    def __init__(self, config: ShieldConfig, warm_start: bool | None = None) -> None:
        self.config = config
        self.qp1 = MassPointQP(config, warm_start) if config.mode == "cascaded" else None
        self.qp2 = UnicycleQP(config, warm_start)

    def reset(self) -> None:
        if self.qp1 is not None:
            self.qp1.reset()
        self.qp2.reset()

    def solve(self, states, u_nominal, rows, alpha_h, bounds) -> Pass:
        cfg = self.config
        # the rows' identity across calls, computed once for both layers' memories (``CBFQP.keys_for``)
        keys = self.qp2.qp.keys_for(rows, states.shape[0])
        u_qp1, qp1_status, qp1_slack = u_nominal, "skipped", 0.0
        if self.qp1 is not None:
            qp1 = self.qp1.solve(rows, states, u_nominal, alpha_h, keys)
            u_qp1, qp1_status, qp1_slack = qp1.x, qp1.status, qp1.max_slack
        t_qp1 = time.perf_counter()
        u_fl = feedback_linearize(states, u_qp1, cfg)
        t_fl = time.perf_counter()
        qp2 = self.qp2.solve(rows, states, u_fl, alpha_h, bounds, keys)
        unshielded = unshielded_input(states, u_nominal, cfg, bounds)  # what the intervention is measured against
        return Pass(u_qp1, qp1_status, qp1_slack, u_fl, qp2.x, qp2.status, qp2.max_slack, unshielded, t_qp1, t_fl, {})


class CascadedCBFShield:
    """Safety filter for a swarm of unicycles [x, y, v, phi] driven by Cartesian acceleration commands.

    ``filter(states, u_nominal, obstacles)`` returns unicycle inputs ``u`` (N, 2) = [a, omega] that
    satisfy, for every robot pair and robot-obstacle pair, h_dot + alpha(h) >= 0 with h the
    configured barrier, and the limits |a| <= a_max, |omega| <= omega_max, |v + a dt| <= v_max.
    The shield never raises inside the loop once its inputs are valid, and never returns NaN:
    when a QP fails it walks the ladder documented in ``shields.qp`` and reports it in ``info``.
    """

    def __init__(self, config: ShieldConfig | None = None) -> None:
        self.config = config if config is not None else ShieldConfig()
        self._row_parameters = parameters(self.config)  # the sampled-data kernel's scalars (shields.sampled)
        strategy = Decentralized if self.config.mode == "decentralized" else Centralized
        self._strategy = strategy(self.config)
        # filter_batch's per-swarm re-solves, without the batch's memory
        self._cold: Centralized | Decentralized | None = None
        self._qp2_alone: UnicycleQP | None = None  # filter_unicycle's layer
        self._accel: np.ndarray | None = None  # the last answer's accelerations (``answer_acceleration``)
        warm_up()

    def reset(self) -> None:
        """Forget the active sets kept for warm starts and the last answer's accelerations: the next call solves
        as the first one did."""
        self._strategy.reset()
        self._accel = None
        if self._qp2_alone is not None:
            self._qp2_alone.reset()

    def interaction_reach(self, states: np.ndarray) -> np.ndarray | None:
        """Per-robot reach rho (N,) [m] beyond which no pair row can bind (``neighbours.interaction_reach``)."""
        return interaction_reach(states, self.config)

    def interaction_radius(self, states: np.ndarray) -> float:
        """Distance beyond which every pair row holds for every admissible input: 2 max_k rho_k
        (``interaction_reach``), inf for the braking barrier."""
        reach = self.interaction_reach(states)
        return float("inf") if reach is None else 2 * float(reach.max(initial=0.0))

    def _rows(self, states, obstacles, n_swarms: int = 1, obstacle_pairs=None, reach=None):
        return shield_rows(states, obstacles, self.config, n_swarms, obstacle_pairs, reach)

    def _reach_guess(self, states, u_nominal, n_swarms: int = 1) -> np.ndarray | None:
        """Each robot's expected |p_ddot| (N,) for the reach the rows are posed in: ``REACH_GROWTH`` times the last
        answer's (a swarm of the same size, with warm starts; at least a_max, a robot at rest) or the nominal
        command's (at least the box of a robot at rest); None where the box's reach is used (decentralized mode, a
        swarm small enough for every pair, the braking barrier, and an unbounded QP1, whose answer may leave the
        box: its rows stay those of the box's reach)."""
        cfg = self.config
        unbounded_qp1 = cfg.mode == "cascaded" and cfg.qp1_bounds != "reachable"
        if cfg.mode == "decentralized" or cfg.barrier != "headway" or unbounded_qp1:
            return None
        if states.shape[0] // n_swarms < cfg.dense_below:
            return None
        remembered = cfg.warm_start and self._accel is not None and self._accel.shape[0] == states.shape[0]
        last = self._accel if remembered else None  # warm_start=False: every call independent
        if last is None:  # the nominal command guesses: a robot at rest may take its box's corner (QP1's answer)
            resting = box_acceleration(np.zeros((1, 4)), cfg)[0]
            return np.maximum(REACH_GROWTH * np.hypot(u_nominal[:, 0], u_nominal[:, 1]), resting)
        return np.maximum(REACH_GROWTH * last, cfg.a_max)  # at rest, |p_ddot| = |a| <= a_max (omega v = 0)

    def _posed(self, states, u_nominal, obstacles, n_swarms=1, obstacle_pairs=None):
        """Rows and the cascade on validated arrays, the rows in answer-bounded reaches (``_reach_guess``).

        A robot whose answer accelerates beyond its bound gets ``REACH_GROWTH`` times that acceleration (its box's,
        after ``REACH_PASSES`` runs) and the rows are posed again in reaches no smaller than before, so the new rows
        include the old: when the answer violates no more of them than of the old (no added row fails; a relaxed
        layer's own rows may), it stands, else the cascade runs again on them. On return every robot's answer is
        within its bound (or its box's), so every row left out holds at the answer (``interaction_reach``) and
        every added one does: the answer is the optimum (exact or relaxed) with every row within the box's reach,
        the same QPs' answer. Returns (u, info, rows); info["reach_passes"] counts the cascade's runs."""
        t0 = time.perf_counter()
        cfg = self.config
        accel = self._reach_guess(states, u_nominal, n_swarms)
        reach = None if accel is None else interaction_reach(states, cfg, accel)
        rows = self._rows(states, obstacles, n_swarms, obstacle_pairs, reach)
        u, info = self._cascade(states, u_nominal, rows, t0)
        passes = 1
        if accel is not None:
            box = box_acceleration(states, cfg)
            violated = None  # rows the answer violates, per layer, among those it was solved on or checked
            while True:
                u_qp1 = info["u_qp1"] if cfg.mode == "cascaded" else np.zeros((0, 2))  # none: QP1 skipped
                used = answer_acceleration(states, u_qp1, u)
                beyond = (used > accel) & (accel < box)
                if not beyond.any():
                    self._accel = used
                    break
                accel = box.copy() if passes >= REACH_PASSES else np.where(beyond, REACH_GROWTH * used, accel)
                reach = np.maximum(interaction_reach(states, cfg, accel), reach)
                wider = self._rows(states, obstacles, n_swarms, obstacle_pairs, reach)
                if violated is None:
                    violated = self._violated(rows, states, u_qp1, u)
                rows = wider
                now = self._violated(rows, states, u_qp1, u)
                if now == violated:  # no added row fails at the answer: it stands
                    pairs, lowest, _ = _row_summary(rows.i, rows.j, rows.h, u, u)
                    info.update(min_barrier=lowest, barrier_values=rows.h, barrier_pairs=pairs)
                    continue
                u, info = self._cascade(states, u_nominal, rows, time.perf_counter())
                passes += 1
                violated = None
        info["reach_passes"] = passes
        info["solve_time"]["total"] = time.perf_counter() - t0
        return u, info, rows

    def _violated(self, rows, states, u_qp1, u) -> tuple[int, int]:
        """How many of ``rows`` QP2's answer u and QP1's u_qp1 (none: QP1 skipped) violate beyond the acceptance
        test's tolerance (row r's value below -FEASIBILITY_TOL (1 + |c_r|))."""
        alpha_h = class_k_term(rows, states, self.config, self._row_parameters)
        layers = [(unicycle_constraints(rows, states, alpha_h), u)]
        if u_qp1.shape[0]:
            layers.append((double_integrator_constraints(rows, alpha_h), u_qp1))
        counts = [
            int(np.count_nonzero(cons.residual(x) < -FEASIBILITY_TOL * (1.0 + np.abs(cons.c)))) for cons, x in layers
        ]
        return counts[0], counts[1] if len(counts) > 1 else 0

    def _validate(self, states, command, command_name, obstacles):
        states = _checked("states", states, 4, bound=MAX_MAGNITUDE)
        if states.shape[0] == 0:
            raise ValueError("states must hold at least one robot, got an empty swarm")
        # a copy: info returns it, and the caller's array stays the caller's to change
        command = _checked(command_name, command, 2, states.shape[0], MAX_MAGNITUDE).copy()
        if obstacles is not None:
            obstacles = _checked("obstacles", obstacles, 3, bound=MAX_MAGNITUDE)
            if np.any(obstacles[:, 2] < 0):
                raise ValueError("obstacles radii (column 2) must be >= 0")
        return states, command, obstacles

    def filter(self, states, u_nominal, obstacles=None) -> tuple[np.ndarray, dict]:
        """Shield Cartesian acceleration commands u_nominal (N, 2); returns [a, omega] (N, 2) and info.

        states (N, 4) [x, y, v, phi]; obstacles (M, 3) [x, y, r] or None.
        """
        states, u_nominal, obstacles = self._validate(states, u_nominal, "u_nominal", obstacles)
        u, info, _ = self._posed(states, u_nominal, obstacles)
        return u, info

    def filter_batch(self, states, u_nominal, obstacles=None) -> tuple[np.ndarray, dict]:
        """Shield B independent swarms in one call: states (B, N, 4), u_nominal (B, N, 2) -> u (B, N, 2).

        obstacles: None, (M, 3) shared by every swarm, or (B, M, 3) one set per swarm. The swarms are
        one block-diagonal problem (pairs never cross swarms), so only the rows that bind reach a QP
        backend. Each swarm's answer equals its own ``filter`` call within solver tolerance.
        info: per swarm "min_barrier" (B,), "intervention" (B, N), "fallback" (B,) (the swarm's own QPs
        needed slack or braking), "braking_fallback" (B,); the combined "qp1_status", "qp2_status" and
        "solve_time" of the joint call. When the joint call is not exact (one swarm infeasible), every
        swarm is re-solved alone, so the others' answers are not perturbed by its slack.
        """
        states = real_array("states", states)
        u_nominal = real_array("u_nominal", u_nominal)
        if states.ndim != 3 or states.shape[2] != 4 or states.shape[0] == 0 or states.shape[1] == 0:
            raise ValueError(f"states must have shape (B, N, 4) with B, N >= 1, got {states.shape}")
        if u_nominal.shape != (*states.shape[:2], 2):
            raise ValueError(f"u_nominal must have shape {(*states.shape[:2], 2)}, got {u_nominal.shape}")
        n_swarms, n = states.shape[:2]
        flat_obstacles, obstacle_pairs = None, None

        def swarm_obstacles(b):  # swarm b's own obstacles, (M, 3) or None
            return obstacles if obstacles is None or obstacles.ndim == 2 else obstacles[b]

        if obstacles is not None:
            obstacles = real_array("obstacles", obstacles)
            if obstacles.ndim == 3:
                if obstacles.shape[0] != n_swarms or obstacles.shape[2] != 3:
                    raise ValueError(f"obstacles must have shape (M, 3) or ({n_swarms}, M, 3), got {obstacles.shape}")
                obstacle_pairs = batch_obstacle_pairs(n_swarms, n, obstacles.shape[1])  # each swarm's own set
                flat_obstacles = obstacles.reshape(-1, 3)
            else:
                flat_obstacles = obstacles
        states_flat, u_flat, flat_obstacles = self._validate(
            states.reshape(-1, 4), u_nominal.reshape(-1, 2), "u_nominal", flat_obstacles
        )
        t0 = time.perf_counter()
        u, info, rows = self._posed(states_flat, u_flat, flat_obstacles, n_swarms, obstacle_pairs)
        swarm_of_row = rows.i // n
        min_barrier = np.full(n_swarms, np.inf)
        np.minimum.at(min_barrier, swarm_of_row, rows.h)
        fallback = np.zeros(n_swarms, dtype=bool)
        braking = np.zeros(n_swarms, dtype=bool)
        if not info["feasible"]:
            # the joint relaxed QP spreads slack over every swarm's rows: re-solve each swarm alone, so a
            # swarm's answer is its own ``filter`` call's and its flags say what its own QPs needed
            info = {key: (value.copy() if key in _PER_ROBOT else value) for key, value in info.items()}
            u = u.copy()
            if self._cold is None:  # the batch's warm starts stay the batch's (the decentralized one keeps none)
                stateless = isinstance(self._strategy, Decentralized)
                self._cold = self._strategy if stateless else Centralized(self.config, warm_start=False)
            for b in range(n_swarms):
                own = swarm_obstacles(b)
                robots = slice(b * n, (b + 1) * n)
                rows_b = self._rows(states_flat[robots], own)
                u_b, info_b = self._cascade(states_flat[robots], u_flat[robots], rows_b, t0, self._cold)
                u[robots] = u_b
                for key in _PER_ROBOT:
                    info[key][robots] = info_b[key]
                fallback[b], braking[b] = info_b["fallback"], info_b["braking_fallback"]
        batch_info = dict(info)
        batch_info.update(
            min_barrier=min_barrier,
            intervention=info["intervention"].reshape(n_swarms, n),
            fallback=fallback,
            braking_fallback=braking,
            barrier_swarm=swarm_of_row,
        )
        for key in ("u_nominal", "u_qp1", "u_fl", "u_qp2"):
            batch_info[key] = info[key].reshape(n_swarms, n, 2)
        batch_info["intervention_qp1"] = info["intervention_qp1"].reshape(n_swarms, n)
        return u.reshape(n_swarms, n, 2), batch_info

    def _cascade(self, states, u_nominal, rows, t0, strategy=None) -> tuple[np.ndarray, dict]:
        """The layers on validated arrays and their rows (``strategy``: the shield's own unless given), timed."""
        cfg = self.config
        bounds = input_bounds(states, cfg)
        alpha_h = class_k_term(rows, states, cfg, self._row_parameters)  # every layer's rows: c = drift + this
        t_rows = time.perf_counter()
        p = (self._strategy if strategy is None else strategy).solve(states, u_nominal, rows, alpha_h, bounds)
        t_qp2 = time.perf_counter()
        info = self._info(rows, p.u, p.u_unshielded, p.qp1_status, p.qp1_slack, p.qp2_status, p.qp2_slack)
        info.update(self._layer_outputs(u_nominal, p.u_qp1, p.u_fl, p.u, (t0, t_rows, p.t_qp1, p.t_fl, t_qp2)))
        if p.extra:
            info.update(p.extra)
        return p.u, info

    def filter_unicycle(self, states, u_reference, obstacles=None) -> tuple[np.ndarray, dict]:
        """QP2 alone on unicycle commands u_reference (N, 2) [a, omega]: for policies that act in [a, omega]."""
        states, u_reference, obstacles = self._validate(states, u_reference, "u_reference", obstacles)
        t0 = time.perf_counter()
        rows = self._rows(states, obstacles)
        bounds = input_bounds(states, self.config)
        alpha_h = class_k_term(rows, states, self.config, self._row_parameters)
        if self._qp2_alone is None:  # the centralized QP2 layer, whatever the mode, with its own memory
            self._qp2_alone = UnicycleQP(self.config)
        qp2 = self._qp2_alone.solve(rows, states, u_reference, alpha_h, bounds)
        unshielded = clip_to_limits(states, u_reference, self.config, bounds)
        info = self._info(rows, qp2.x, unshielded, "skipped", 0.0, qp2.status, qp2.max_slack)
        info.update(u_reference=u_reference, u_qp2=qp2.x, solve_time={"total": time.perf_counter() - t0})
        return qp2.x, info

    @staticmethod
    def _layer_outputs(u_nominal, u_qp1, u_fl, u, times) -> dict:
        """Each layer's output and its time: times = (start, rows built, QP1, FL, QP2 done)."""
        t0, t_rows, t_qp1, t_fl, t_qp2 = times
        return {
            "u_nominal": u_nominal,
            "u_qp1": u_qp1,
            "u_fl": u_fl,
            "u_qp2": u,
            "intervention_qp1": _row_distance(u_qp1, u_nominal),
            "solve_time": {
                "rows": t_rows - t0,
                "qp1": t_qp1 - t_rows,
                "fl": t_fl - t_qp1,
                "qp2": t_qp2 - t_fl,
                "total": t_qp2 - t0,
            },
        }

    @staticmethod
    def _info(rows, u, reference, qp1_status, qp1_slack, qp2_status, qp2_slack) -> dict:
        pairs, min_barrier, intervention = _row_summary(rows.i, rows.j, rows.h, u, reference)
        return {
            "min_barrier": min_barrier,
            "barrier_values": rows.h,
            "barrier_pairs": pairs,
            "qp1_status": qp1_status,
            "qp2_status": qp2_status,
            "qp1_slack": qp1_slack,
            "qp2_slack": qp2_slack,
            "feasible": qp1_status in ("optimal", "skipped") and qp2_status == "optimal",
            "fallback": qp1_status in ("relaxed", "failed") or qp2_status in ("relaxed", "failed"),
            "braking_fallback": qp2_status == "failed",
            "intervention": intervention,
        }
