"""CascadedCBFShield: QP1 (mass point) -> FL (10, 18-19) -> QP2 (unicycle), the paper's Sec. IV."""

from __future__ import annotations

import math
import time
from functools import lru_cache

import numpy as np

from . import kernels
from .barriers import (
    PairConstraints,
    barrier_rows,
    batch_obstacle_pairs,
    candidate_pairs,
    cartesian,
    double_integrator_constraints,
    headway_rows_of_states,
    unicycle_constraints,
)
from .config import MAX_MAGNITUDE, ShieldConfig, real_array
from .decentralized import capability_split, shares, solve_planar_qps
from .linearization import feedback_linearize
from .mass_point import mass_point_problem, mass_point_qp
from .qp import ActiveSetMemory, daqp_remembered, dense_when_warm, row_keys, solve_cbf_qp
from .sampled import class_k_term, far_margin, parameters
from .unicycle import braking_input, clip_to_limits, input_bounds, unicycle_qp


def _checked(name: str, value, columns: int, n_rows: int | None = None, bound: float = np.inf) -> np.ndarray:
    """``value`` as a C-contiguous float array (n, columns), every entry finite and |entry| <= ``bound``."""
    array = np.ascontiguousarray(real_array(name, value), dtype=float)  # one layout: the kernels compile once
    if array.ndim != 2 or array.shape[1] != columns:
        raise ValueError(f"{name} must have shape (n, {columns}), got {array.shape}")
    if n_rows is not None and array.shape[0] != n_rows:
        raise ValueError(f"{name} must have {n_rows} rows (one per robot), got {array.shape[0]}")
    # a sum of squares below bound^2 proves every entry finite (NaN and inf propagate) and within the bound,
    # in one BLAS call that raises no overflow warning; only a failed test needs the full check
    if not np.vdot(array, array) < bound * bound:
        if not np.isfinite(array).all():
            raise ValueError(f"{name} contains NaN or inf")
        if np.abs(array).max() > bound:
            raise ValueError(
                f"{name} has entries beyond the shield's domain |value| <= {bound:g} (README 'Bad input'), "
                f"largest {np.abs(array).max():g}"
            )
    return array


_PER_ROBOT = ("u_nominal", "u_qp1", "u_fl", "u_qp2", "intervention", "intervention_qp1")  # info arrays over robots
# robot x obstacle rows from which only the obstacles within each robot's reach get rows (a k-d tree); below,
# every robot is paired with every obstacle (a cached layout, cheaper than the tree for a few obstacles)
OBSTACLE_TREE_FROM = 2_000
SMALL_ROWS = 64  # fewer rows than this: each QP is one dense daqp problem (as in ``qp.solve_cbf_qp``)


@lru_cache(maxsize=64)
def _unit_weights(n: int) -> np.ndarray:
    """QP1's unit weights over 2n variables (shared between calls, never written)."""
    return np.ones(2 * n)


@lru_cache(maxsize=64)
def _weights(H: tuple[float, float], n: int) -> np.ndarray:
    """QP2's weights [H_a, H_omega] per robot over 2n variables (shared between calls, never written)."""
    return np.tile(np.asarray(H, dtype=float), n)


def _distance(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Per-robot Euclidean distance (N,) between two input arrays (N, 2)."""
    if kernels.ENABLED:
        return kernels.row_distance(u, v)
    d = u - v
    return np.hypot(d[:, 0], d[:, 1])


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
        # QP1's and QP2's active sets of the last call, the next call's first guess (ShieldConfig.warm_start)
        self._memory = (ActiveSetMemory(), ActiveSetMemory()) if self.config.warm_start else (None, None)
        kernels.warm_up()

    def reset(self) -> None:
        """Forget the active sets kept for warm starts: the next call solves as the first one did."""
        for memory in self._memory:
            if memory is not None:
                memory.clear()

    def _keys(self, rows, n: int):
        """``qp.row_keys`` of the rows when the shield warm-starts this call, else None.

        Not below ``SMALL_ROWS`` rows: there daqp needs a few iterations from a cold start, and
        keeping the memory cost more than it saved (measured at N = 6: 56 -> 73 us per call).
        """
        return row_keys(rows.i, rows.j, n) if self.config.warm_start and len(rows) >= SMALL_ROWS else None

    def interaction_reach(self, states: np.ndarray) -> np.ndarray | None:
        """Per-robot reach rho (N,) [m]: a robot pair farther apart than rho_i + rho_j has a row that holds for
        every input QP2 (and the reachable QP1) may choose, so dropping it changes neither answer. None for the
        braking barrier (no such bound is derived for (12)).

        Proof, for the headway barrier (14) and a pair row r = drift + alpha(h) + tau n . (p_ddot_i - p_ddot_j)
        at distance d. Let S = |v_i| + |v_j| >= |dv|. Then h = d - D_s + tau n . dv >= d - D_s - tau S, and
        drift = n . dv + tau (|dv|^2 - (n . dv)^2) / d >= -S. Inside QP2's box, p_ddot_k = a e_k + v_k omega e_k_perp
        with |a| <= a_max, |omega| <= omega_max, so |n . p_ddot_k| <= sqrt(a_max^2 + (omega_max v_k)^2) <= A_k =
        sqrt(a_max^2 + max(omega_max |v_k|, a_max)^2), which also bounds it on QP1's reachable rectangle
        (``mass_point.reachable_half_widths``). Hence r >= -S + alpha(d - D_s - tau S) - tau (A_i + A_j), and with
        alpha(x) = c x^p increasing, r >= 0 once d >= D_s + tau S + ((S + tau (A_i + A_j)) / c)^(1/p). As
        (x + y)^(1/p) <= x^(1/p) + y^(1/p) for p >= 1 (equality at p = 1), that distance is at most rho_i + rho_j
        with rho_k = D_s / 2 + tau |v_k| + ((|v_k| + tau A_k) / c)^(1/p). Only rows that hold for every input in
        the box are dropped, so the QP restricted to the kept rows has the same feasible set and optimum
        (as in ``unicycle.redundant``). The paper's unbounded QP1 (qp1_bounds "none" or "scaled") may still
        violate a dropped row; QP2 enforces it.

        With the sampled-data rows (``shields.sampled``) the row's constant is min(alpha(h'), h'/T_s - mu) with
        h' = h - tau w, w = 2 |w_p| for a pair (|w_p| for an obstacle). The same argument then needs h' >= the
        alpha part above and h' >= T_s (S + tau (A_i + A_j) + mu); with mu <= mu_bar for every pair beyond the
        reach (``sampled.far_margin`` at the smallest alpha-reach, mu falling with the gap), each robot adds
        tau |w_p| and takes the larger of its alpha part and T_s (|v_k| + tau A_k + mu_bar). A reach rho is kept
        only when ``far_margin`` at min(rho) is at most the mu_bar it was built with (then every row beyond it is
        covered); a few such steps tighten mu_bar from its value at the smallest alpha-reach.
        """
        cfg = self.config
        if cfg.barrier != "headway":
            return None
        speed = np.abs(states[:, 2])
        lateral = np.maximum(cfg.omega_max * speed, cfg.a_max)
        reach = np.sqrt(cfg.a_max**2 + lateral**2)
        need = ((speed + cfg.headway * reach) / cfg.alpha) ** (1 / cfg.alpha_exponent)
        if not cfg.sampled_data:
            return cfg.safe_distance / 2 + cfg.headway * speed + need
        base = cfg.safe_distance / 2 + cfg.headway * (speed + math.hypot(*cfg.disturbance[:2]))
        top = float(speed.max(initial=0.0))

        def bound(distance: float) -> float:  # mu_bar for rows at least ``distance`` apart
            return far_margin(distance, top, cfg)

        def reach_for(mu_bar: float) -> np.ndarray:
            return base + np.maximum(need, cfg.dt * (speed + cfg.headway * reach + mu_bar))

        mu_bar = bound(float((base + need).min(initial=cfg.safe_distance)))  # every row beyond is at least this far
        rho = reach_for(mu_bar)
        for _ in range(3):  # tighten: rows beyond a reach are at least min(rho) apart, where mu is smaller
            tighter = bound(float(rho.min(initial=cfg.safe_distance)))
            candidate = reach_for(tighter)
            if bound(float(candidate.min(initial=cfg.safe_distance))) > tighter:
                break  # the smaller reach would let closer rows through than ``tighter`` covers
            rho, mu_bar = candidate, tighter
        return rho

    def interaction_radius(self, states: np.ndarray) -> float:
        """Distance beyond which every pair row holds for every admissible input: 2 max_k rho_k
        (``interaction_reach``), inf for the braking barrier."""
        reach = self.interaction_reach(states)
        return float("inf") if reach is None else 2 * float(reach.max(initial=0.0))

    def _near_obstacles(self, states: np.ndarray, obstacles: np.ndarray, reach: np.ndarray):
        """(robot, obstacle) index pairs (robot-major, as the full layout) within rho_i + r of each other.

        A farther obstacle row holds for every admissible input: ``interaction_reach``'s argument with the
        obstacle at rest (S = |v_i|, A_j = 0) and D_s / 2 + r in place of D_s / 2 + rho_j.
        """
        from scipy.spatial import cKDTree

        limit = float(reach.max(initial=0.0) + obstacles[:, 2].max(initial=0.0))
        near = cKDTree(states[:, :2]).sparse_distance_matrix(
            cKDTree(obstacles[:, :2]), limit, output_type="ndarray"
        )  # (K,) records i, j, v
        robot, obstacle, dist = near["i"].astype(np.intp), near["j"].astype(np.intp), near["v"]
        keep = dist <= reach[robot] + obstacles[obstacle, 2]
        robot, obstacle = robot[keep], obstacle[keep]
        order = np.argsort(robot * obstacles.shape[0] + obstacle, kind="stable")
        return robot[order], obstacle[order]

    def _rows(self, states: np.ndarray, obstacles: np.ndarray | None, n_swarms: int = 1, obstacle_pairs=None):
        cfg = self.config
        dense = states.shape[0] // n_swarms < cfg.dense_below
        reach = None if dense else self.interaction_reach(states)
        many_obstacles = obstacles is not None and states.shape[0] * obstacles.shape[0] >= OBSTACLE_TREE_FROM
        if obstacle_pairs is None and many_obstacles and cfg.barrier == "headway":
            obstacle_pairs = self._near_obstacles(states, obstacles, self.interaction_reach(states))
        radius = None if reach is None else 2 * float(reach.max(initial=0.0))
        if radius is not None and cfg.mode == "decentralized":
            radius = min(radius, cfg.communication_radius)
        i, j = candidate_pairs(states[:, :2], radius, cfg.dense_below, n_swarms)
        if reach is not None and i.shape[0]:  # each pair's own reach (the k-d tree searched the largest)
            d = states[i, :2] - states[j, :2]
            keep = d[:, 0] ** 2 + d[:, 1] ** 2 <= (reach[i] + reach[j]) ** 2
            if not keep.all():
                i, j = i[keep], j[keep]
        if cfg.barrier == "headway":
            return headway_rows_of_states(states, i, j, obstacles, cfg.safe_distance, cfg.headway, obstacle_pairs)
        positions, velocities = cartesian(states)
        return barrier_rows(
            cfg.barrier,
            positions,
            velocities,
            i,
            j,
            obstacles,
            cfg.safe_distance,
            cfg.headway,
            cfg.a_max,
            obstacle_pairs,
        )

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
        t0 = time.perf_counter()
        rows = self._rows(states, obstacles)
        return self._cascade(states, u_nominal, rows, t0)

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
        rows = self._rows(states_flat, flat_obstacles, n_swarms, obstacle_pairs)
        u, info = self._cascade(states_flat, u_flat, rows, t0)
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
            memory, self._memory = self._memory, (None, None)  # the batch's warm starts stay the batch's
            try:
                for b in range(n_swarms):
                    own = swarm_obstacles(b)
                    robots = slice(b * n, (b + 1) * n)
                    rows_b = self._rows(states_flat[robots], own)
                    u_b, info_b = self._cascade(states_flat[robots], u_flat[robots], rows_b, t0)
                    u[robots] = u_b
                    for key in _PER_ROBOT:
                        info[key][robots] = info_b[key]
                    fallback[b], braking[b] = info_b["fallback"], info_b["braking_fallback"]
            finally:
                self._memory = memory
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

    def _cascade(self, states, u_nominal, rows, t0) -> tuple[np.ndarray, dict]:
        """The layers on validated arrays and their rows: QP1 -> FL -> QP2, timed."""
        cfg = self.config
        bounds = input_bounds(states, cfg)
        alpha_h = class_k_term(rows, states, cfg, self._row_parameters)  # every layer's rows: c = drift + this
        if cfg.mode == "decentralized":
            return self._decentralized(states, u_nominal, rows, alpha_h, bounds, t0)
        n = states.shape[0]
        if kernels.ENABLED and n < cfg.dense_below and cfg.solver in ("auto", "daqp") and self._small(len(rows), n):
            return self._cascade_small(states, u_nominal, rows, alpha_h, bounds, t0)
        t_rows = time.perf_counter()
        keys = self._keys(rows, n)
        if cfg.mode == "cascaded":
            memory = self._memory[0] if keys is not None else None
            qp1 = mass_point_qp(rows, u_nominal, cfg, memory=memory, keys=keys, states=states, alpha_values=alpha_h)
            u_qp1 = u_nominal if qp1.x is None else qp1.x
            qp1_status, qp1_slack = qp1.status, qp1.max_slack
        else:
            u_qp1, qp1_status, qp1_slack = u_nominal, "skipped", 0.0
        t_qp1 = time.perf_counter()
        u_fl = feedback_linearize(states, u_qp1, cfg)
        t_fl = time.perf_counter()
        u, qp2_status, qp2_slack = self._qp2(rows, states, u_fl, alpha_h, bounds, keys=keys)
        t_qp2 = time.perf_counter()
        return self._finish(
            states,
            rows,
            bounds,
            (u_nominal, u_qp1, u_fl, u),
            (qp1_status, qp1_slack, qp2_status, qp2_slack),
            (t0, t_rows, t_qp1, t_fl, t_qp2),
        )

    def _small(self, m: int, n: int) -> bool:
        """Whether every QP of this call is one dense daqp problem: few rows, or (as in ``qp.solve_cbf_qp``)
        few enough rows x robots while the shield remembers an active set to start from."""
        memory = self._memory[0] if self.config.mode == "cascaded" else self._memory[1]
        return m < SMALL_ROWS or dense_when_warm(memory, m, n)

    def _cascade_small(self, states, u_nominal, rows, alpha_h, bounds, t0):
        """``_cascade`` for a small swarm: each QP is one dense daqp problem, built and checked by
        kernels, with none of the generic path's layers in between. It returns what the generic path
        returns (the same QPs, the same acceptance test); a layer whose exact solve fails continues
        on the generic ladder from its relaxed rung.
        """
        cfg = self.config
        n = states.shape[0]
        c = rows.drift + alpha_h
        t_rows = time.perf_counter()
        keys = self._keys(rows, n)
        memory1, memory2 = self._memory if keys is not None else (None, None)
        u_qp1, qp1_status, qp1_slack = u_nominal, "skipped", 0.0
        if cfg.mode == "cascaded":
            qp1_status = "optimal"
            problem = mass_point_problem(rows, u_nominal, cfg, states, alpha_h)
            start = problem.start
            u_qp1 = problem.world(start)
            a, b = problem.cons.a, problem.cons.b
            if kernels.any_violated(rows.i, rows.j, a, b, c, start):
                ones = _unit_weights(n)
                low, high = problem.lo.ravel(), problem.hi.ravel()
                r = problem.reference.ravel()
                x = daqp_remembered(rows.i, rows.j, a, b, c, ones, r, low, high, n, memory1, keys)
                if x is not None:
                    u_qp1 = problem.world(x.reshape(n, 2))
                else:  # the rest of the ladder, as the generic path walks it
                    qp1 = mass_point_qp(rows, u_nominal, cfg, exact_failed=True, states=states, alpha_values=alpha_h)
                    u_qp1 = u_nominal if qp1.x is None else qp1.x
                    qp1_status, qp1_slack = qp1.status, qp1.max_slack
        t_qp1 = time.perf_counter()
        u_fl = feedback_linearize(states, u_qp1, cfg)
        t_fl = time.perf_counter()
        lo, hi = bounds
        a, b = kernels.unicycle_coefficients(rows.i, rows.j, rows.normal, states, rows.gain)
        u, qp2_status, qp2_slack = np.minimum(np.maximum(u_fl, lo), hi), "optimal", 0.0
        if kernels.any_violated(rows.i, rows.j, a, b, c, u):
            weights = _weights(tuple(cfg.H), n)
            x = daqp_remembered(
                rows.i, rows.j, a, b, c, weights, u_fl.ravel(), lo.ravel(), hi.ravel(), n, memory2, keys
            )
            if x is not None:
                u = x.reshape(n, 2)
            else:
                u, qp2_status, qp2_slack = self._qp2(rows, states, u_fl, alpha_h, bounds, exact_failed=True)
        t_qp2 = time.perf_counter()
        outputs, statuses = (u_nominal, u_qp1, u_fl, u), (qp1_status, qp1_slack, qp2_status, qp2_slack)
        return self._finish(states, rows, bounds, outputs, statuses, (t0, t_rows, t_qp1, t_fl, t_qp2))

    def _finish(self, states, rows, bounds, outputs, statuses, times) -> tuple[np.ndarray, dict]:
        """The shielded input and ``info`` of a centralized call from each layer's output and status."""
        cfg = self.config
        u_nominal, u_qp1, u_fl, u = outputs
        # intervention is measured against what the unshielded robot would do: FL of the nominal,
        # saturated by its own actuators, so plain limit clipping does not count as the shield acting
        same = u_qp1 is u_nominal or (u_qp1 == u_nominal).all()
        u_fl_nominal = u_fl if same else feedback_linearize(states, u_nominal, cfg)
        u_unshielded = clip_to_limits(states, u_fl_nominal, cfg, bounds)
        info = self._info(rows, u, u_unshielded, *statuses)
        info.update(self._layer_outputs(u_nominal, u_qp1, u_fl, u, times))
        return u, info

    def _decentralized(self, states, u_nominal, rows, alpha_h, bounds, t0) -> tuple[np.ndarray, dict]:
        """Mode "decentralized": per-robot QP1 and QP2 on each robot's share (``shields.decentralized``)."""
        cfg = self.config
        n = states.shape[0]
        robot = rows.j >= 0
        gap = np.hypot(*(states[rows.i, :2] - states[np.maximum(rows.j, 0), :2]).T)
        seen = robot & (gap <= cfg.communication_radius)
        t_rows = time.perf_counter()
        G, c, mask = shares(double_integrator_constraints(rows, alpha_h), n, seen)
        u_qp1, ok1 = solve_planar_qps(u_nominal, G, c, mask)
        t_qp1 = time.perf_counter()
        u_fl = feedback_linearize(states, u_qp1, cfg)
        t_fl = time.perf_counter()
        lo, hi = bounds
        cons2 = unicycle_constraints(rows, states, alpha_h)
        G, c, mask = shares(cons2, n, seen, capability_split(cons2, lo, hi))
        scale = np.sqrt(np.asarray(cfg.H, dtype=float))  # y = sqrt(H) u turns H into the identity
        box = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])  # y_a >= .., -y_a >= .., ...
        box_c = np.column_stack((-scale[0] * lo[:, 0], scale[0] * hi[:, 0], -scale[1] * lo[:, 1], scale[1] * hi[:, 1]))
        G = np.concatenate((G / scale, np.broadcast_to(box, (n, 4, 2))), axis=1)
        c = np.concatenate((c, box_c), axis=1)
        mask = np.concatenate((mask, np.ones((n, 4), dtype=bool)), axis=1)
        y, ok2 = solve_planar_qps(u_fl * scale, G, c, mask, least_violating=False)  # rounds 2-3 re-solve ~ok2
        u = np.clip(y / scale, lo, hi)
        qp2_status = "optimal"
        if not ok2.all():
            u, qp2_status = self._second_round(cons2, seen, ~ok2, u, u_fl, states, bounds)
            if qp2_status != "optimal":  # third round: the stuck robots and their neighbours together
                robot = cons2.j >= 0
                linked = robot & seen
                jr = np.maximum(cons2.j, 0)
                near = ~ok2
                near[jr[linked & ~ok2[cons2.i]]] = True
                near[cons2.i[linked & ~ok2[jr]]] = True
                u, qp2_status = self._second_round(cons2, seen, near, u, u_fl, states, bounds)
        t_qp2 = time.perf_counter()
        u_unshielded = clip_to_limits(states, feedback_linearize(states, u_nominal, cfg), cfg, bounds)
        qp1_status = "optimal" if ok1.all() else "relaxed"
        info = self._info(rows, u, u_unshielded, qp1_status, 0.0, qp2_status, 0.0)
        info.update(self._layer_outputs(u_nominal, u_qp1, u_fl, u, (t0, t_rows, t_qp1, t_fl, t_qp2)))
        info["infeasible_robots"] = ~ok2
        return u, info

    def _second_round(self, cons, seen, stuck, u, u_fl, states, bounds):
        """The robots ``stuck`` re-solve QP2 jointly against the planned inputs of everyone else.

        A row between a re-solving robot i and a settled robot j becomes i's alone with c + b . u_j
        (j's planned input met j's share, so this asks no more of i than its own share did); rows
        between two re-solving robots stay joint. It is one call of the centralized ladder over the
        re-solving robots (relaxed with the box hard, then braking), so a pair is safe whenever that
        QP is feasible. Round 2 re-solves the robots whose share was infeasible; round 3, if still
        needed, those robots together with their neighbours.
        """
        cfg = self.config
        robot = cons.j >= 0
        jr = np.maximum(cons.j, 0)
        touches = (stuck[cons.i] | (robot & stuck[jr])) & (seen | ~robot)
        flip = robot & ~stuck[cons.i] & stuck[jr]  # put the stuck robot first
        i = np.where(flip, jr, cons.i)
        j = np.where(flip, cons.i, cons.j)
        a = np.where(flip[:, None], cons.b, cons.a)
        b = np.where(flip[:, None], cons.a, cons.b)
        settled_partner = robot & ~stuck[np.maximum(j, 0)]
        c = cons.c + np.where(settled_partner, np.einsum("mk,mk->m", b, u[np.maximum(j, 0)]), 0.0)
        j = np.where(settled_partner, -1, j)
        local = PairConstraints(i[touches], j[touches], a[touches], b[touches], c[touches])
        lo, hi = bounds
        weights = np.broadcast_to(np.asarray(cfg.H, dtype=float), u.shape)
        result = solve_cbf_qp(weights, u_fl, local, lo, hi, cfg.solver, cfg.relax_penalty)
        u = u.copy()
        if result.x is None:
            u[stuck] = braking_input(states[stuck], cfg, (lo[stuck], hi[stuck]))
            return u, "failed"
        u[stuck] = result.x[stuck]
        return u, "optimal" if result.status == "optimal" else "relaxed"

    def filter_unicycle(self, states, u_reference, obstacles=None) -> tuple[np.ndarray, dict]:
        """QP2 alone on unicycle commands u_reference (N, 2) [a, omega]: for policies that act in [a, omega]."""
        states, u_reference, obstacles = self._validate(states, u_reference, "u_reference", obstacles)
        t0 = time.perf_counter()
        rows = self._rows(states, obstacles)
        bounds = input_bounds(states, self.config)
        alpha_h = class_k_term(rows, states, self.config, self._row_parameters)
        keys = self._keys(rows, states.shape[0])
        u, status, slack = self._qp2(rows, states, u_reference, alpha_h, bounds, keys=keys)
        unshielded = clip_to_limits(states, u_reference, self.config, bounds)
        info = self._info(rows, u, unshielded, "skipped", 0.0, status, slack)
        info.update(u_reference=u_reference, u_qp2=u, solve_time={"total": time.perf_counter() - t0})
        return u, info

    def _qp2(self, rows, states, u_reference, alpha_h, bounds, exact_failed=False, keys=None):
        memory = self._memory[1] if keys is not None else None
        qp2 = unicycle_qp(rows, states, u_reference, self.config, bounds, exact_failed, memory, keys, alpha_h)
        if qp2.x is None:
            return braking_input(states, self.config, bounds), "failed", qp2.max_slack
        return qp2.x, qp2.status, qp2.max_slack

    @staticmethod
    def _layer_outputs(u_nominal, u_qp1, u_fl, u, times) -> dict:
        """Each layer's output and its time: times = (start, rows built, QP1, FL, QP2 done)."""
        t0, t_rows, t_qp1, t_fl, t_qp2 = times
        return {
            "u_nominal": u_nominal,
            "u_qp1": u_qp1,
            "u_fl": u_fl,
            "u_qp2": u,
            "intervention_qp1": _distance(u_qp1, u_nominal),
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
        return {
            "min_barrier": float(rows.h.min(initial=np.inf)),
            "barrier_values": rows.h,
            "barrier_pairs": kernels.pair_columns(rows.i, rows.j)
            if kernels.ENABLED
            else np.column_stack((rows.i, rows.j)),
            "qp1_status": qp1_status,
            "qp2_status": qp2_status,
            "qp1_slack": qp1_slack,
            "qp2_slack": qp2_slack,
            "feasible": qp1_status in ("optimal", "skipped") and qp2_status == "optimal",
            "fallback": qp1_status in ("relaxed", "failed") or qp2_status in ("relaxed", "failed"),
            "braking_fallback": qp2_status == "failed",
            "intervention": _distance(u, reference),
        }
