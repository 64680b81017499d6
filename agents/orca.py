"""A velocity-obstacle nominal planner (ORCA, van den Berg et al. 2011) for unicycle swarms, compiled with numba.

Each robot picks the velocity closest to its preferred one (towards its goal) among those that
take at most half of the avoidance of every neighbour within ``neighbor_distance`` for
``time_horizon`` seconds (the ORCA half-planes, built as RVO2's ``Agent::computeNewVelocity``
builds them), and inside a polygon of radius ``max_speed``. ORCA's reciprocal share of every
pair, with the preferred velocity turned consistently to the right when a neighbour is ahead,
lets symmetric swarms unwind where a goal-seeking PD jams (ORCA alone stalls here: the robots lag
its velocities, README "Decentralized shield and deadlock resolution"). The velocity becomes a
Cartesian acceleration command ``k_v (v_orca - v)``; the shield underneath keeps the unicycle's
limits and its guarantee, so this planner needs to be good, not safe.

Every robot decides from its own goal and the positions and velocities of the robots it sees:
the planner is decentralized. The per-robot velocity QPs are the planar QPs of the
decentralized shield (``shields.decentralized.solve_planar_qps``); an infeasible robot takes
the least-violating velocity, as ORCA's fallback linear program does. The neighbour scan, the
half-planes, the preferred velocities with their bias and the command are numba kernels (``_nearest``,
``_orca_rows``, ``_towards``, ``_biased``, ``_command``; ``preferred_velocity`` stays a method a planner
around obstacles overrides, ``agents.prior.ObstacleAwareORCA``);
``orca_half_planes`` is their numpy reference, checked against RVO2's own lines in the tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from shields._compile import jit, registers_warm_up
from shields.config import ShieldConfig, real_number
from shields.decentralized import solve_planar_qps

RADIUS_MARGIN = 0.1  # [m] ORCA's radius beyond D_s / 2: room for the unicycle's lag before the barrier binds
# Crowd settings (issue 15, README "Decentralized shield and deadlock resolution"): the shield's class-K gain c of
# alpha(h) = c h and its headway (``crowd_config``, chosen on seeds 0-9 of the 100 and 200 robot crossings, checked
# on seeds 10-29), and the planner's options (tuned on seeds 1-6 of the 50-200 robot swaps and crossings; the bias
# re-chosen on seeds 0-29 under the new headway and gain, checked on seeds 30-39). With the headway at (13)'s
# minimum, crossings of 100 / 200 robots within 1.5x RVO2: c = 8 on 59 of 60 (seeds 0-29; bias 0.25 rad: 55), c = 10
# on 54 (bias 0.25, 5 relaxed steps); 12 and 15 on 18 of 20 (seeds 0-9). The earlier crowd settings (headway 0.8 s,
# c = 15, bias 0.25 rad) met it on 37 of 60.
CROWD_ALPHA = 8.0  # [1/s]
CROWD_TIME_HORIZON = 1.0  # [s] ORCA's tau; RVO2's 2 s until session 9 (1 s: crossings 40 of 40, reflections 20 of 20)
CROWD_RIGHT_BIAS = 0.15  # [rad] enough to unwind the swaps, less detour on the crossings (0.25 until session 5)
CROWD_BLOCKED_TURN = math.pi / 2  # [rad] a robot ORCA blocks re-plans sideways (the narrower bias alone left jams)
CROWD_BIAS_DISTANCE = 1.0  # [m] bias only farther from the goal (2 m until session 9; the blocked turn: from D_s)
BLOCKED_FRACTION = 0.1  # ORCA velocity under this share of the preferred speed: the robot is blocked (blocked_turn)
SPEED_POLYGON_SIDES = 12  # the speed disc |v| <= max_speed as a circumscribed polygon (at most 3.5% over)
_POLYGON_NORMALS = np.column_stack(
    (
        np.cos(2 * np.pi * np.arange(SPEED_POLYGON_SIDES) / SPEED_POLYGON_SIDES),
        np.sin(2 * np.pi * np.arange(SPEED_POLYGON_SIDES) / SPEED_POLYGON_SIDES),
    )
)
BRUTE_FORCE_ROBOTS = 512  # up to this many robots the neighbours are found by the compiled O(N^2) scan, else a k-d tree


def orca_half_planes(positions, velocities, i, j, radius, time_horizon, dt):
    """ORCA half-planes of robot i against robot j, for pairs (M,): G (M, 2), c (M,) with G . v + c >= 0.

    positions, velocities (N, 2) [m, m/s]; radius [m] of each robot (so 2 radius is the pair's
    combined radius); time_horizon [s]; dt [s] the step, used once a pair already overlaps. Robot i
    takes half of the velocity change u that leaves the truncated velocity obstacle (RVO2's
    ``Agent::computeNewVelocity``): the line through v_i + u / 2 with normal u.
    """
    rel_pos = positions[j] - positions[i]  # (M, 2)
    rel_vel = velocities[i] - velocities[j]
    dist_sq = np.einsum("md,md->m", rel_pos, rel_pos)
    r = 2.0 * radius
    r_sq = r * r
    apart = dist_sq > r_sq
    # cut-off circle (or, overlapping, the one-step circle): w from its centre, u pushes v out radially
    inv = np.where(apart, 1.0 / time_horizon, 1.0 / dt)[:, None]
    w = rel_vel - inv * rel_pos
    w_len = np.maximum(np.hypot(w[:, 0], w[:, 1]), 1e-12)
    unit_w = w / w_len[:, None]
    circle_dir = np.column_stack((unit_w[:, 1], -unit_w[:, 0]))
    circle_u = (r * inv[:, 0] - w_len)[:, None] * unit_w
    dot1 = np.einsum("md,md->m", w, rel_pos)
    on_circle = ~apart | ((dot1 < 0) & (dot1 * dot1 > r_sq * w_len * w_len))
    # otherwise project on the nearer leg of the cone
    leg = np.sqrt(np.maximum(dist_sq - r_sq, 0.0))
    safe_sq = np.maximum(dist_sq, 1e-12)
    x, y = rel_pos[:, 0], rel_pos[:, 1]
    left = x * w[:, 1] - y * w[:, 0] > 0
    left_dir = np.column_stack((x * leg - y * r, x * r + y * leg)) / safe_sq[:, None]
    right_dir = -np.column_stack((x * leg + y * r, -x * r + y * leg)) / safe_sq[:, None]
    leg_dir = np.where(left[:, None], left_dir, right_dir)
    leg_u = np.einsum("md,md->m", rel_vel, leg_dir)[:, None] * leg_dir - rel_vel
    direction = np.where(on_circle[:, None], circle_dir, leg_dir)
    u = np.where(on_circle[:, None], circle_u, leg_u)
    point = velocities[i] + 0.5 * u
    # allowed: left of the directed line, det(direction, v - point) >= 0
    G = np.column_stack((-direction[:, 1], direction[:, 0]))
    c = direction[:, 1] * point[:, 0] - direction[:, 0] * point[:, 1]
    return G, c


@jit
def _nearest(positions, k, max_distance):
    """The k nearest other robots within max_distance of each robot, nearest first: index (N, k), count (N,).

    A compiled O(N^2) scan with an insertion into each robot's k best (cKDTree's query costs more than the
    whole scan below a few hundred robots); slots past count are -1.
    """
    n = positions.shape[0]
    index = np.full((n, k), -1, dtype=np.int64)
    best = np.empty(k)
    count = np.zeros(n, dtype=np.int64)
    limit = max_distance * max_distance
    for i in range(n):
        m = 0
        xi, yi = positions[i, 0], positions[i, 1]
        for j in range(n):
            if j == i:
                continue
            dx, dy = positions[j, 0] - xi, positions[j, 1] - yi
            d = dx * dx + dy * dy
            if d >= limit or (m == k and d >= best[k - 1]):
                continue
            slot = m if m < k else k - 1
            while slot > 0 and best[slot - 1] > d:
                best[slot] = best[slot - 1]
                index[i, slot] = index[i, slot - 1]
                slot -= 1
            best[slot] = d
            index[i, slot] = j
            if m < k:
                m += 1
        count[i] = m
    return index, count


@jit
def _orca_rows(positions, velocities, index, count, radius, time_horizon, dt, G, c, mask):
    """``orca_half_planes`` of every robot against its neighbours index[i, :count[i]], into G, c, mask[:, :k].

    The same arithmetic as the numpy version (RVO2's ``Agent::computeNewVelocity``), pair by pair.
    """
    r = 2.0 * radius
    r_sq = r * r
    for i in range(index.shape[0]):
        vix, viy = velocities[i, 0], velocities[i, 1]
        for s in range(count[i]):
            j = index[i, s]
            x, y = positions[j, 0] - positions[i, 0], positions[j, 1] - positions[i, 1]
            rvx, rvy = vix - velocities[j, 0], viy - velocities[j, 1]
            dist_sq = x * x + y * y
            apart = dist_sq > r_sq
            inv = 1.0 / time_horizon if apart else 1.0 / dt
            wx, wy = rvx - inv * x, rvy - inv * y
            w_len = max(math.sqrt(wx * wx + wy * wy), 1e-12)
            dot1 = wx * x + wy * y
            if not apart or (dot1 < 0 and dot1 * dot1 > r_sq * w_len * w_len):
                ux, uy = wx / w_len, wy / w_len
                dx, dy = uy, -ux
                scale = r * inv - w_len
                ux, uy = scale * ux, scale * uy
            else:
                leg = math.sqrt(max(dist_sq - r_sq, 0.0))
                safe_sq = max(dist_sq, 1e-12)
                if x * wy - y * wx > 0:
                    dx, dy = (x * leg - y * r) / safe_sq, (x * r + y * leg) / safe_sq
                else:
                    dx, dy = -(x * leg + y * r) / safe_sq, -(-x * r + y * leg) / safe_sq
                along = rvx * dx + rvy * dy
                ux, uy = along * dx - rvx, along * dy - rvy
            px, py = vix + 0.5 * ux, viy + 0.5 * uy
            G[i, s, 0], G[i, s, 1] = -dy, dx
            c[i, s] = dy * px - dx * py
            mask[i, s] = True


@jit
def _cartesian(states):
    """Positions (N, 2) [m] and velocities v (cos phi, sin phi) (N, 2) [m/s] of unicycle states (N, 4), contiguous."""
    n = states.shape[0]
    positions, velocities = np.empty((n, 2)), np.empty((n, 2))
    for i in range(n):
        positions[i, 0], positions[i, 1] = states[i, 0], states[i, 1]
        speed, heading = states[i, 2], states[i, 3]
        velocities[i, 0], velocities[i, 1] = speed * math.cos(heading), speed * math.sin(heading)
    return positions, velocities


@jit
def _towards(positions, goals, max_speed, goal_gain):
    """Preferred velocities (N, 2) [m/s]: towards the goal at min(max_speed, goal_gain * distance)."""
    n = positions.shape[0]
    out = np.empty((n, 2))
    for i in range(n):
        gx, gy = goals[i, 0] - positions[i, 0], goals[i, 1] - positions[i, 1]
        distance = math.hypot(gx, gy)
        scale = min(max_speed, goal_gain * distance) / max(distance, 1e-12)
        out[i, 0], out[i, 1] = gx * scale, gy * scale
    return out


@jit
def _biased(positions, preferred, goals, index, count, bias, bias_distance, reach):
    """The preferred velocities (N, 2) turned clockwise by ``bias`` [rad] where a neighbour index[i, :count[i]]
    lies ahead and in the way (its distance along the unturned velocity in (0, distance to goal + reach), reach =
    the pair's combined radius) and the goal is farther than bias_distance (``ORCAPlanner.right_bias``)."""
    n = positions.shape[0]
    out = preferred.copy()
    cos, sin = math.cos(bias), math.sin(bias)
    for i in range(n):
        to_goal = math.hypot(goals[i, 0] - positions[i, 0], goals[i, 1] - positions[i, 1])
        if to_goal <= bias_distance:
            continue
        px, py = preferred[i, 0], preferred[i, 1]
        speed = math.hypot(px, py)
        if speed == 0.0:
            continue
        for s in range(count[i]):
            j = index[i, s]
            ahead = ((positions[j, 0] - positions[i, 0]) * px + (positions[j, 1] - positions[i, 1]) * py) / speed
            if 0 < ahead < to_goal + reach:
                out[i, 0], out[i, 1] = px * cos + py * sin, py * cos - px * sin
                break
    return out


@jit
def _command(velocities, planned, gain, max_accel):
    """Cartesian accelerations (N, 2) [m/s^2]: gain (planned - velocities), each scaled down to norm max_accel."""
    n = velocities.shape[0]
    out = np.empty((n, 2))
    for i in range(n):
        ux, uy = gain * (planned[i, 0] - velocities[i, 0]), gain * (planned[i, 1] - velocities[i, 1])
        scale = min(1.0, max_accel / max(math.hypot(ux, uy), 1e-12))
        out[i, 0], out[i, 1] = ux * scale, uy * scale
    return out


@registers_warm_up
def _warm_up() -> None:
    positions = np.array([[0.0, 0.0], [1.0, 0.0], [0.2, 0.1]])
    velocities = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]])
    index, count = _nearest(positions, 2, 1.5)
    G, c, mask = np.zeros((3, 2, 2)), np.zeros((3, 2)), np.zeros((3, 2), dtype=bool)
    _orca_rows(positions, velocities, index, count, 0.25, 1.0, 0.02, G, c, mask)
    _biased(positions, _towards(positions, velocities, 1.0, 1.5), velocities, index, count, 0.5, 1.0, 0.5)
    _command(*_cartesian(np.zeros((3, 4))), 4.0, 1.0)


@dataclass(frozen=True)
class ORCAPlanner:
    """``ORCAPlanner(goals)(states)``: Cartesian accelerations (N, 2) towards goals (N, 2) [m] via ORCA.

    The neighbourhood is RVO2's of the issue-15 comparison (10 neighbours within 1.5 m); ``radius``
    is D_s / 2 plus a margin, so ORCA keeps pairs clear of the shield's barrier most of the time;
    the horizon, gains and bias are those measured best on the swaps and crossings of
    ``examples/decentralized_scaling.py``. ``for_shield`` takes the limits from a ``ShieldConfig``;
    ``for_crowd`` adds the crowd settings, for a shield under ``crowd_config``.
    """

    goals: np.ndarray
    """Goal position (N, 2) of each robot [m]."""
    radius: float = 0.25
    """ORCA's agent radius [m]; at least D_s / 2 (``for_shield``: D_s / 2 + ``RADIUS_MARGIN``)."""
    max_speed: float = 1.0
    """Speed of the preferred velocity and radius of the speed polygon [m/s]."""
    neighbor_distance: float = 1.5
    """A robot plans against the robots within this distance [m]."""
    max_neighbors: int = 10
    """... the nearest that many of them."""
    time_horizon: float = 1.0
    """ORCA's tau: velocities are collision-free for this long [s]."""
    dt: float = 0.02
    """Control period [s] (ORCA's step, used when a pair already overlaps)."""
    velocity_gain: float = 4.0
    """k_v of the command k_v (v_orca - v) [1/s]."""
    goal_gain: float = 1.5
    """Preferred speed is min(max_speed, goal_gain * distance to goal) [1/s], so robots stop there."""
    max_accel: float = 1.0
    """Each command's norm is scaled down to this [m/s^2]."""
    right_bias: float = 0.5
    """Clockwise turn [rad] of the preferred velocity of a robot with a neighbour in the way (within
    ``neighbor_distance``, ahead towards its goal and not beyond it) that is farther than ``bias_distance``
    from its goal: every robot yielding to the same side turns a symmetric jam into a roundabout."""
    bias_distance: float = 1.0
    """Within this distance of its goal [m] a robot heads straight for it (no bias)."""
    blocked_turn: float = 0.0
    """Further clockwise turn [rad] for a robot that ORCA blocks: farther than ``blocked_distance`` from its goal, its
    ORCA velocity under ``BLOCKED_FRACTION`` of its preferred speed. It re-plans once with its preferred velocity
    turned by this much more (0: off), so a jam whose half-planes admit only standing still unwinds sideways."""
    blocked_distance: float = 1.0
    """The blocked turn acts only farther than this from the goal [m] (``for_crowd``: D_s): a jam at the centre of
    a swarm crossing through it is within a metre or two of most of its robots' goals."""

    def __post_init__(self) -> None:
        goals = np.asarray(self.goals, dtype=float)
        if goals.ndim != 2 or goals.shape[1] != 2 or not np.all(np.isfinite(goals)):
            raise ValueError(f"ORCAPlanner.goals must be a finite (N, 2) array, got shape {goals.shape}")
        object.__setattr__(self, "goals", goals)
        positive = ("radius", "max_speed", "neighbor_distance", "time_horizon", "dt", "velocity_gain", "goal_gain")
        for name in (*positive, "max_accel"):
            number = real_number(getattr(self, name))
            if number is None or not np.isfinite(number) or number <= 0:
                raise ValueError(f"ORCAPlanner.{name} must be a finite number > 0, got {getattr(self, name)!r:.80}")
        bias = real_number(self.right_bias)
        if bias is None or not 0 <= bias < np.pi / 2:
            raise ValueError(f"ORCAPlanner.right_bias must be in [0, pi/2) rad, got {self.right_bias!r:.80}")
        turn = real_number(self.blocked_turn)
        if turn is None or not 0 <= turn <= np.pi:
            raise ValueError(f"ORCAPlanner.blocked_turn must be in [0, pi] rad, got {self.blocked_turn!r:.80}")
        for name in ("bias_distance", "blocked_distance"):
            number = real_number(getattr(self, name))
            if number is None or not 0 <= number < np.inf:
                raise ValueError(f"ORCAPlanner.{name} must be a finite number >= 0, got {getattr(self, name)!r:.80}")
        count = self.max_neighbors
        if isinstance(count, bool) or real_number(count) is None or int(count) != count or count < 1:
            raise ValueError(f"ORCAPlanner.max_neighbors must be an integer >= 1, got {self.max_neighbors!r}")

    @classmethod
    def for_shield(cls, goals, config, **options) -> ORCAPlanner:
        """The planner for a shield's ``ShieldConfig``: radius D_s / 2 + RADIUS_MARGIN, its v_max, a_max, T_s."""
        limits = {
            "radius": config.safe_distance / 2 + RADIUS_MARGIN,
            "max_speed": config.v_max,
            "max_accel": config.a_max,
            "dt": config.dt,
        }
        return cls(goals, **(limits | options))

    @classmethod
    def for_crowd(cls, goals, config, **options) -> ORCAPlanner:
        """The crowd settings for a shield's ``ShieldConfig`` (use it with ``crowd_config(config)``): RVO2's radius
        D_s / 2, the horizon ``CROWD_TIME_HORIZON``, bias ``CROWD_RIGHT_BIAS`` beyond ``CROWD_BIAS_DISTANCE`` of the
        goal and blocked turn ``CROWD_BLOCKED_TURN`` beyond D_s of it, the shield's limits (``for_shield``). The
        radius has no margin: under the larger class-K gain the barrier, not the planner, keeps pairs apart."""
        crowd = {
            "radius": config.safe_distance / 2,
            "time_horizon": CROWD_TIME_HORIZON,
            "right_bias": CROWD_RIGHT_BIAS,
            "blocked_turn": CROWD_BLOCKED_TURN,
            "bias_distance": CROWD_BIAS_DISTANCE,
            "blocked_distance": config.safe_distance,
        }
        return cls.for_shield(goals, config, **(crowd | options))

    def preferred_velocity(self, positions: np.ndarray) -> np.ndarray:
        """Towards the goal at min(max_speed, goal_gain * distance), (N, 2) [m/s] (no bias: no neighbours)."""
        positions = np.ascontiguousarray(positions, dtype=float)
        return _towards(positions, self.goals, float(self.max_speed), float(self.goal_gain))

    def velocities(self, states: np.ndarray) -> np.ndarray:
        """ORCA's new velocity (N, 2) [m/s] for unicycle states (N, 4) [x, y, v, phi]."""
        return self._plan(states)[0]

    def _plan(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ORCA's new velocities and the robots' current ones, both (N, 2) [m/s]."""
        n = states.shape[0]
        if self.goals.shape[0] != n:
            raise ValueError(f"states has {n} robots, the planner's goals {self.goals.shape[0]}")
        positions, velocities = _cartesian(np.asarray(states, dtype=float))
        k = int(min(self.max_neighbors, max(n - 1, 0)))
        sides = SPEED_POLYGON_SIDES
        G = np.empty((n, k + sides, 2))
        c = np.empty((n, k + sides))
        mask = np.zeros((n, k + sides), dtype=bool)
        G[:, k:] = -_POLYGON_NORMALS  # n . v <= max_speed
        c[:, k:] = self.max_speed
        mask[:, k:] = True
        if k:
            index, count = self.neighbors(positions, k)
            _orca_rows(positions, velocities, index, count, self.radius, self.time_horizon, self.dt, G, c, mask)
        preferred = self.preferred_velocity(positions)  # a subclass may plan around obstacles (agents.prior)
        if k and self.right_bias:
            bias = (float(self.right_bias), float(self.bias_distance), 2.0 * float(self.radius))
            preferred = _biased(positions, preferred, self.goals, index, count, *bias)
        planned = solve_planar_qps(preferred, G, c, mask)[0]
        if k and self.blocked_turn:
            wanted = np.hypot(preferred[:, 0], preferred[:, 1])
            far = np.hypot(*(self.goals - positions).T) > self.blocked_distance
            blocked = np.flatnonzero(far & (np.hypot(planned[:, 0], planned[:, 1]) < BLOCKED_FRACTION * wanted))
            if blocked.size:
                cos, sin = math.cos(self.blocked_turn), math.sin(self.blocked_turn)
                px, py = preferred[blocked, 0], preferred[blocked, 1]
                turned = np.column_stack((px * cos + py * sin, py * cos - px * sin))
                planned[blocked] = solve_planar_qps(turned, G[blocked], c[blocked], mask[blocked])[0]
        return planned, velocities

    def neighbors(self, positions: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest other robots within ``neighbor_distance``, nearest first: index (N, k), count (N,)."""
        positions = np.ascontiguousarray(positions, dtype=float)
        if positions.shape[0] <= BRUTE_FORCE_ROBOTS:
            return _nearest(positions, k, float(self.neighbor_distance))
        distance, index = cKDTree(positions).query(positions, k=k + 1, distance_upper_bound=self.neighbor_distance)
        seen = np.isfinite(distance[:, 1:])
        return np.where(seen, index[:, 1:], -1), seen.sum(axis=1)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """Cartesian accelerations (N, 2) [m/s^2]: k_v (v_orca - v), norm-limited to max_accel."""
        planned, velocities = self._plan(states)
        return _command(velocities, planned, float(self.velocity_gain), float(self.max_accel))


def crowd_config(config: ShieldConfig) -> ShieldConfig:
    """``config`` in mode "decentralized", the class-K gain ``CROWD_ALPHA`` and the headway at condition (13)'s minimum.

    The headway becomes ``config.min_headway`` = v_max / (2 a_max) (0.5 s at the paper's limits, against its 0.8 s):
    (13) holds with equality, so Proposition 1 (h^II >= 0 implies room to brake) still holds, and the barrier (14)
    and its sampled-data rows (derived for any headway, tested from (13) up) keep h >= 0 forward invariant, so
    |dp| >= D_s. A shorter headway narrows the barrier: two robots meeting head-on at 1 m/s each keep h >= 0 on a
    straight pass from 0.73 m apart (centre to centre) instead of 1.02 m at 0.8 s. The larger gain only lets h fall
    towards 0 faster, so a robot may close on a neighbour at up to (d - D_s) / (tau + 1 / c) instead of
    (d - D_s) / (tau + 1 s) at the default c = 1 (README). A smaller headway also lowers
    ``min_communication_radius``, so a radius valid for ``config`` stays valid.
    """
    return replace(config, mode="decentralized", alpha=CROWD_ALPHA, headway=config.min_headway)
