"""Observation, formation error, cost and per-robot barrier kernels on batches of swarms.

Pure functions on arrays with a leading swarm axis B: states (B, N, 4) [x, y, v, phi] in, observations
(B, N, obs_dim) out. ``SafeSwarmParallelEnv`` calls them with B = 1, ``vector.SwarmVecEnv`` with B
swarms at once; the observation layout is documented in ``SafeSwarmParallelEnv``'s docstring.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

import numpy as np

from .scenarios import Scenario


@dataclass(frozen=True)
class ObservationLayout:
    """Sizes and bounds of one robot's observation: N robots, k nearest robots and obstacles kept.

    ``speed_bound`` [m/s] bounds |v| (QP2 and the actuator box keep |v| <= v_max); ``position_bound``
    [m] bounds every position, offset and radius: ``observe`` clips the observation to ``bounds()``,
    so the Box is honest even for a disturbed robot or a start state far out.
    """

    n_agents: int
    k_robots: int
    k_obstacles: int
    speed_bound: float = np.inf
    position_bound: float = np.inf

    # fixed columns of the own and anchor blocks, and the width of one entry of each repeated block
    VELOCITY: ClassVar[slice] = slice(2, 4)  # v cos phi, v sin phi [m/s]
    ANCHOR: ClassVar[slice] = slice(7, 9)  # p*_i - p_i [m]
    ANCHOR_FLAG: ClassVar[int] = 9  # 1 if robot i is anchored
    FORMATION_WIDTH: ClassVar[int] = 5  # per other robot: edge error (2), its rate (2), edge flag
    ROBOT_WIDTH: ClassVar[int] = 5  # per near robot: dx, dy, dvx, dvy, flag
    OBSTACLE_WIDTH: ClassVar[int] = 4  # per near obstacle: dx, dy, radius, flag

    @property
    def obs_dim(self) -> int:
        """7 own + 3 anchor + 5 (N - 1) formation + 5 k_robots + 4 k_obstacles."""
        return 10 + 5 * (self.n_agents - 1) + 5 * self.k_robots + 4 * self.k_obstacles

    @property
    def formation(self) -> slice:
        return slice(10, 10 + 5 * (self.n_agents - 1))

    @property
    def robots(self) -> slice:
        start = 10 + 5 * (self.n_agents - 1)
        return slice(start, start + 5 * self.k_robots)

    @property
    def obstacles(self) -> slice:
        return slice(self.obs_dim - 4 * self.k_obstacles, self.obs_dim)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box bounds (obs_dim,) float32 (read-only arrays, computed once); see ``_bounds``."""
        return self._bounds

    @cached_property
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box bounds (obs_dim,) float32, symmetric ``-high, high``, except the 0/1 flags and radii in [0, high].

        Positions and offsets: ``position_bound``; own velocity and speed: ``speed_bound``; relative
        velocities and formation error rates (one edge per robot pair): ``2 speed_bound``; cos, sin: 1.
        """
        position, speed = self.position_bound, self.speed_bound
        high = np.full(self.obs_dim, position, np.float32)
        high[2:5] = speed  # v cos phi, v sin phi, v
        high[5:7] = 1  # cos, sin
        high[self.ANCHOR_FLAG] = 1
        # reshapes of slices are views: the writes land in high
        formation = high[self.formation].reshape(self.n_agents - 1, self.FORMATION_WIDTH)
        formation[:, 2:4], formation[:, 4] = 2 * speed, 1
        robots = high[self.robots].reshape(self.k_robots, self.ROBOT_WIDTH)
        robots[:, 2:4], robots[:, 4] = 2 * speed, 1
        obstacles = high[self.obstacles].reshape(self.k_obstacles, self.OBSTACLE_WIDTH)
        obstacles[:, 3] = 1
        low = -high
        flags = [self.ANCHOR_FLAG, *range(self.formation.start + 4, self.formation.stop, 5)]
        flags += [*range(self.robots.start + 4, self.robots.stop, 5), *range(self.obstacles.start + 3, self.obs_dim, 4)]
        radii = list(range(self.obstacles.start + 2, self.obs_dim, 4))
        low[flags + radii] = 0
        low.flags.writeable = high.flags.writeable = False
        return low, high


@dataclass
class SceneArrays:
    """Index arrays and scatter matrices of B scenes of one layout, so an observation is a few array ops.

    Every scene of a batch has the same N, edge count E, anchor count A and obstacle count M (true
    for the scenarios of one name and size); rows are rewritten in place when a swarm resets.
    """

    tail: np.ndarray  # (B, E) edge tail robot
    head: np.ndarray  # (B, E) edge head robot
    offsets4: np.ndarray  # (B, E, 4) [z*_k, 0, 0]: desired head - tail offset and zero desired rate
    anchor_idx: np.ndarray  # (B, A) anchored robots
    anchor_pos: np.ndarray  # (B, A, 2) their goals p*
    scatter: np.ndarray  # (B, N (N - 1), E): slot (i, j) sums D_ik e_k over the edges k joining i and j
    obstacles: np.ndarray  # (B, M, 3) [x, y, r]
    obstacle_keep: np.ndarray  # (B, M) r + D_s / 2: centre distance of contact
    template: np.ndarray  # (B, N, obs_dim) float32: the 0/1 flags and zero padding, preset

    def assign(self, b: int, other: SceneArrays) -> None:
        """Overwrite swarm b with the single scene ``other`` (B = 1)."""
        for name in self.__dataclass_fields__:
            target, source = getattr(self, name), getattr(other, name)
            if target.shape[1:] != source.shape[1:]:
                raise ValueError(
                    f"scene {name} has shape {source.shape[1:]}, the batch holds {target.shape[1:]}: "
                    "every swarm of a batch needs the same edge, anchor and obstacle counts"
                )
            target[b] = source[0]

    def take(self, swarms: np.ndarray) -> SceneArrays:
        """The scenes of the given swarm indices, as a new batch."""
        return SceneArrays(**{name: getattr(self, name)[swarms] for name in self.__dataclass_fields__})

    @staticmethod
    def stack(scenes: list[SceneArrays]) -> SceneArrays:
        """One batch of single scenes (each B = 1)."""
        return SceneArrays(
            **{name: np.concatenate([getattr(s, name) for s in scenes]) for name in SceneArrays.__dataclass_fields__}
        )


def scene_arrays(scenario: Scenario, layout: ObservationLayout, safe_distance: float) -> SceneArrays:
    """The SceneArrays (B = 1) of one scenario."""
    graph, n = scenario.graph, layout.n_agents
    tail, head = graph.edges[:, 0], graph.edges[:, 1]
    n_edges = graph.edges.shape[0]
    anchor_idx = np.array(sorted(scenario.anchors), dtype=int)
    anchor_pos = np.array([scenario.anchors[k] for k in anchor_idx], dtype=float).reshape(-1, 2)
    offdiag = ~np.eye(n, dtype=bool)
    # robot head of edge (tail, head) sees +e, robot tail sees -e
    slot = np.full((n, n), -1)
    slot[offdiag] = np.arange(n * (n - 1))
    scatter = np.zeros((n * (n - 1), n_edges))
    edges = np.arange(n_edges)
    np.add.at(scatter, (slot[head, tail], edges), 1.0)
    np.add.at(scatter, (slot[tail, head], edges), -1.0)
    present = np.zeros((n, n))
    present[head, tail] = present[tail, head] = 1.0
    offsets4 = np.concatenate([graph.offsets, np.zeros_like(graph.offsets)], axis=1)  # (E, 4)
    obstacles = scenario.obstacles
    near_robots = min(layout.k_robots, n - 1)
    near_obstacles = min(layout.k_obstacles, obstacles.shape[0])
    template = np.zeros((n, layout.obs_dim), dtype=np.float32)
    template[anchor_idx, 9] = 1.0
    template[:, layout.formation].reshape(n, n - 1, 5)[..., 4] = present[offdiag].reshape(n, n - 1)
    template[:, layout.robots].reshape(n, layout.k_robots, 5)[:, :near_robots, 4] = 1.0
    template[:, layout.obstacles].reshape(n, layout.k_obstacles, 4)[:, :near_obstacles, 3] = 1.0
    return SceneArrays(
        tail=tail[None].copy(),
        head=head[None].copy(),
        offsets4=offsets4[None],
        anchor_idx=anchor_idx[None],
        anchor_pos=anchor_pos[None],
        scatter=scatter[None],
        obstacles=np.asarray(obstacles, dtype=float).reshape(1, -1, 3),
        obstacle_keep=(obstacles[:, 2] + safe_distance / 2)[None],
        template=template[None],
    )


@dataclass(frozen=True)
class Observation:
    """What ``observe`` measures on B swarms after a step."""

    obs: np.ndarray  # (B, N, obs_dim) float32
    min_distance: np.ndarray  # (B, N) to the nearest robot [m], inf if alone
    clearance: np.ndarray  # (B, N) centre distance - r - D_s/2 to the nearest obstacle [m], inf without
    formation_error: np.ndarray  # (B,) Phi [m]: mean edge and anchor error
    reached: np.ndarray  # (B,) bool: every error <= goal_tolerance and every |v| <= rest_speed


def observe(
    states: np.ndarray, scene: SceneArrays, layout: ObservationLayout, goal_tolerance: float, rest_speed: float
) -> Observation:
    """Observations of B swarms (the table of ``SafeSwarmParallelEnv``), formation error Phi and arrival.

    states (B, N, 4) [x, y, v, phi]. Relative quantities are other - self, in the world frame.
    """
    n_swarms, n = states.shape[:2]
    swarm = np.arange(n_swarms)[:, None]  # (B, 1) batch index for the gathers
    swarm3, robot3 = swarm[:, :, None], np.arange(n)[None, :, None]  # (B, 1, 1), (1, N, 1)
    v = states[..., 2]  # (B, N)
    c, s = np.cos(states[..., 3]), np.sin(states[..., 3])
    kin = np.empty((n_swarms, n, 4))  # (B, N, 4) [x, y, vx, vy]
    kin[..., :2] = states[..., :2]
    kin[..., 2] = v * c
    kin[..., 3] = v * s
    obs = scene.template.copy()  # (B, N, D)
    obs[..., 0:4], obs[..., 4], obs[..., 5], obs[..., 6] = kin, v, c, s
    anchor_error = scene.anchor_pos - kin[swarm, scene.anchor_idx, :2]  # (B, A, 2)
    obs[swarm, scene.anchor_idx, 7:9] = anchor_error

    # [e, e_dot] of every edge at once: z_ref - (kin_head - kin_tail); a reshape of a column block
    # of obs is a view, so these writes land in obs
    ee = scene.offsets4 - (kin[swarm, scene.head] - kin[swarm, scene.tail])  # (B, E, 4)
    obs[..., layout.formation].reshape(n_swarms, n, n - 1, 5)[..., :4] = (scene.scatter @ ee).reshape(
        n_swarms, n, n - 1, 4
    )

    rel = kin[:, None, :, :] - kin[:, :, None, :]  # (B, N, N, 4) other - self
    dist = np.sqrt(rel[..., 0] ** 2 + rel[..., 1] ** 2)  # (B, N, N)
    dist.reshape(n_swarms, n * n)[:, :: n + 1] = np.inf
    dmin = dist.min(axis=2)
    k = min(layout.k_robots, n - 1)
    if k:
        order = np.argsort(dist, axis=2, kind="stable")[..., :k]  # (B, N, k)
        near = rel[swarm3, robot3, order]  # (B, N, k, 4)
        obs[..., layout.robots].reshape(n_swarms, n, layout.k_robots, 5)[:, :, :k, :4] = near

    m = scene.obstacles.shape[1]
    k = min(layout.k_obstacles, m)
    if m:
        op = scene.obstacles[:, None, :, :2] - kin[:, :, None, :2]  # (B, N, M, 2)
        od = np.sqrt(op[..., 0] ** 2 + op[..., 1] ** 2)  # (B, N, M)
        clearance = (od - scene.obstacle_keep[:, None, :]).min(axis=2)
    else:
        clearance = np.full((n_swarms, n), np.inf)
    if k:
        order = np.argsort(od, axis=2, kind="stable")[..., :k]  # (B, N, k)
        block = obs[..., layout.obstacles].reshape(n_swarms, n, layout.k_obstacles, 4)
        block[:, :, :k, :2] = op[swarm3, robot3, order]
        block[:, :, :k, 2] = scene.obstacles[swarm3, order, 2]

    errors = np.concatenate(
        [np.sqrt(ee[..., 0] ** 2 + ee[..., 1] ** 2), np.sqrt((anchor_error**2).sum(axis=2))], axis=1
    )  # (B, E + A)
    phi = errors.sum(axis=1) / errors.shape[1] if errors.shape[1] else np.zeros(n_swarms)  # = mean, cheaper
    reached = (errors.max(axis=1, initial=0.0) <= goal_tolerance) & (np.abs(v).max(axis=1) <= rest_speed)
    low, high = layout.bounds()
    np.clip(obs, low, high, out=obs)
    return Observation(obs, dmin, clearance, phi, reached)


def violation_cost(
    min_distance: np.ndarray, clearance: np.ndarray, safe_distance: float, tolerance: float
) -> np.ndarray:
    """1.0 where a robot is closer than D_s - tolerance to another or deeper than tolerance in an obstacle."""
    return ((min_distance < safe_distance - tolerance) | (clearance < -tolerance)).astype(np.float64)


def per_agent_min(h: np.ndarray, i: np.ndarray, j: np.ndarray, n: int) -> np.ndarray:
    """Smallest barrier value (n,) over the rows (M,) each robot takes part in; inf for a robot in none.

    i, j (M,) robot indices of each row, j = -1 for an obstacle row.
    """
    out = np.full(n, np.inf)
    np.minimum.at(out, i, h)
    robot = j >= 0
    np.minimum.at(out, j[robot], h[robot])
    return out
