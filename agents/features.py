"""Per-robot, permutation-invariant features of a swarm and the PD prior, built from the env's state.

The learned policy reads these instead of the env's flat observation, so one network serves every
swarm size and scenario: a robot's features do not depend on N, on the order of the other robots,
or on the observation layout of ``safe_swarm_env`` (only on ``env.state()`` and the scenario's
formation graph, anchors and obstacles).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .formation import PDFormationController
from .prior import PlannerPrior

SWARM_PRIORS = ("pd", "orca_pd")
"""Priors of the swarm-feature policy: PD (15) (``swarm_v1``), or ORCA handing over to PD (``swarm_v2``)."""

K_ROBOTS = 4
"""Nearest robots each robot sees (padded with zeros and a 0 flag)."""
K_OBSTACLES = 3
"""Nearest obstacles each robot sees (padded)."""
FEATURE_CLIP = 5.0
"""Every feature is clipped to [-FEATURE_CLIP, FEATURE_CLIP] (distances in m, speeds in m/s)."""
GATE_TOLERANCE = 0.05
"""The residual is off while every edge and anchor error of the robot is below this [m] (the goal tolerance)."""
GATE_WIDTH = 0.25
"""... and fully on this far above it [m]."""

_OWN = ("vx", "vy", "v", "cos_phi", "sin_phi")
_PRIOR = ("pd_x", "pd_y", "rel_x", "rel_y", "anchor_x", "anchor_y", "anchored", "degree", "gate")
_ROBOT = ("dx", "dy", "dvx", "dvy", "gap", "flag")
_OBSTACLE = ("dx", "dy", "radius", "clearance", "flag")
_PLANNER = ("pd_cmd_x", "pd_cmd_y", "handed_over")
"""Columns the planner prior adds (``planner=True``): PD's own command and the prior's phase flag."""


def feature_names(k_robots: int = K_ROBOTS, k_obstacles: int = K_OBSTACLES, planner: bool = False) -> list[str]:
    """Names of the feature columns, in order (the table of ``robot_features``); ``planner``: the
    ``swarm_v2`` features of a policy on the ORCA->PD prior (``pd_x, pd_y`` are then the prior's command)."""
    names = [*_OWN, *_PRIOR, *(_PLANNER if planner else ())]
    names += [f"robot{k}_{n}" for k in range(k_robots) for n in _ROBOT]
    names += [f"obstacle{k}_{n}" for k in range(k_obstacles) for n in _OBSTACLE]
    return names


def feature_dim(k_robots: int = K_ROBOTS, k_obstacles: int = K_OBSTACLES, planner: bool = False) -> int:
    """Length of one robot's feature vector: 14 + 6 k_robots + 5 k_obstacles (53 with the defaults),
    3 more with ``planner`` (56)."""
    extra = len(_PLANNER) if planner else 0
    return len(_OWN) + len(_PRIOR) + extra + len(_ROBOT) * k_robots + len(_OBSTACLE) * k_obstacles


@dataclass(frozen=True)
class SwarmTask:
    """What the features need of a scene: formation graph, anchors, obstacles, safe distance, action bound."""

    controller: PDFormationController
    """The PD prior (15) with the scenario's graph, anchors, gains and the command norm bound."""
    obstacles: np.ndarray
    """(M, 3) [x, y, r] [m]."""
    safe_distance: float
    """D_s [m]."""
    planner: PlannerPrior | None = None
    """The ORCA->PD prior of this episode (``agents.prior``); None: the prior is PD (``controller``)."""

    @classmethod
    def from_scenario(
        cls, scenario, safe_distance: float, max_accel: float, prior: str = "pd", config=None, **gains
    ) -> SwarmTask:
        """The task of a ``safe_swarm_env`` scenario; PD's gains are ``scenario_policy``'s unless given.
        ``prior="orca_pd"`` adds a fresh ``PlannerPrior`` (one per episode) for the shield's ``config``."""
        from .formation import scenario_policy  # the reference gains live with the PD (15)

        if prior not in SWARM_PRIORS:
            raise ValueError(f"prior must be one of {SWARM_PRIORS}, got {prior!r}")
        controller = scenario_policy(scenario, max_accel=max_accel, **gains)
        planner = None
        if prior == "orca_pd":
            if config is None:
                raise ValueError('prior="orca_pd" needs the shield\'s ShieldConfig (config=)')
            planner = PlannerPrior.for_scenario(scenario, config, controller)
        obstacles = np.asarray(scenario.obstacles, dtype=float).reshape(-1, 3)
        return cls(controller, obstacles, float(safe_distance), planner)

    def prior(self, states: np.ndarray) -> np.ndarray:
        """The prior command (N, 2) [m/s^2]: the planner's if there is one, else PD's."""
        return self.controller(states) if self.planner is None else self.planner(states)


def formation_terms(states: np.ndarray, controller: PDFormationController):
    """Per robot (N,): relative term sum_k D_ik (e_k + e_dot_k) (N, 2), anchor error (N, 2) and flag (N,),
    degree (N,) and the largest edge or anchor error it is part of (N,) [m]."""
    graph = controller.graph
    n = graph.n_agents
    positions = states[:, :2]
    velocities = states[:, 2:3] * np.column_stack([np.cos(states[:, 3]), np.sin(states[:, 3])])
    d = graph.incidence  # (N, E)
    e = graph.error(positions)  # (E, 2)
    relative = d @ (e - d.T @ velocities)  # (N, 2)
    degree = np.abs(d).sum(axis=1)  # (N,)
    largest = (np.abs(d) * np.hypot(e[:, 0], e[:, 1])[None, :]).max(axis=1, initial=0.0)  # (N,)
    anchor = np.zeros((n, 2))
    anchored = np.zeros(n)
    for index, target in controller.anchors.items():
        anchor[index] = np.asarray(target) - positions[index]
        anchored[index] = 1.0
    largest = np.maximum(largest, np.hypot(anchor[:, 0], anchor[:, 1]))
    return relative, anchor, anchored, degree, largest


def residual_gate(largest_error: np.ndarray, tolerance: float = GATE_TOLERANCE, width: float = GATE_WIDTH):
    """Weight (N,) in [0, 1] of the learned residual: clip((e_i - tolerance) / width, 0, 1), e_i the largest
    edge or anchor error robot i is part of [m]. Zero inside the goal tolerance, so the residual can
    neither move the formation's rest point nor keep a robot from stopping there."""
    return np.clip((np.asarray(largest_error) - tolerance) / width, 0.0, 1.0)


def robot_features(
    states: np.ndarray, task: SwarmTask, k_robots: int = K_ROBOTS, k_obstacles: int = K_OBSTACLES
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Features (N, F) float32, PD prior command (N, 2) and residual gate (N,) of every robot.

    Columns (``feature_names``), world frame, relative quantities ``other - self``:

    =================  =====  ================================================================
    group              units  content
    =================  =====  ================================================================
    own (5)            m/s    v cos phi, v sin phi, v; cos phi, sin phi
    prior (9)          m/s^2  the PD command (15) (norm-bounded); its relative term
                       m      sum_k D_ik (e_k + e_dot_k); anchor error p*_i - p_i and 0/1 flag;
                       -      graph degree / 4; residual gate in [0, 1]
    k_robots x 6       m, m/s nearest robots by distance: dx, dy, dvx, dvy, distance - D_s, 1
    k_obstacles x 5    m      nearest obstacles by clearance: dx, dy, r, clearance, 1
    planner (3)        m/s^2  only with the ORCA->PD prior (``task.planner``; then the first two
                              prior columns are that prior's command): PD's command (15), and 1
                              once the prior has handed over to PD
    =================  =====  ================================================================

    Sums over graph neighbours and sorted nearest-k lists make every row invariant to how the
    other robots are numbered and fixed in size for any N; missing neighbours are zero rows.
    """
    states = np.asarray(states, dtype=np.float64)
    n = states.shape[0]
    positions = states[:, :2]
    velocities = states[:, 2:3] * np.column_stack([np.cos(states[:, 3]), np.sin(states[:, 3])])
    prior = task.prior(states)  # (N, 2)
    relative, anchor, anchored, degree, largest = formation_terms(states, task.controller)
    gate = residual_gate(largest)
    own = np.column_stack([velocities, states[:, 2], np.cos(states[:, 3]), np.sin(states[:, 3])])
    head = np.column_stack([prior, relative, anchor, anchored, degree / 4.0, gate])
    if task.planner is not None:  # swarm_v2: PD's own command and the prior's phase
        flag = np.full(n, float(task.planner.handed_over))
        head = np.column_stack([head, task.controller(states), flag])

    robots = np.zeros((n, k_robots, len(_ROBOT)))
    k = min(k_robots, n - 1)
    if k > 0:
        delta = positions[None, :, :] - positions[:, None, :]  # (N, N, 2) other - self
        dist = np.hypot(delta[..., 0], delta[..., 1])
        np.fill_diagonal(dist, np.inf)
        nearest = np.argsort(dist, axis=1, kind="stable")[:, :k]  # (N, k)
        rows = np.arange(n)[:, None]
        robots[:, :k, 0:2] = delta[rows, nearest]
        robots[:, :k, 2:4] = velocities[nearest] - velocities[:, None, :]
        robots[:, :k, 4] = dist[rows, nearest] - task.safe_distance
        robots[:, :k, 5] = 1.0

    obstacles = np.zeros((n, k_obstacles, len(_OBSTACLE)))
    m = min(k_obstacles, task.obstacles.shape[0])
    if m > 0:
        delta = task.obstacles[None, :, :2] - positions[:, None, :]  # (N, M, 2)
        clearance = np.hypot(delta[..., 0], delta[..., 1]) - task.obstacles[None, :, 2] - task.safe_distance / 2
        nearest = np.argsort(clearance, axis=1, kind="stable")[:, :m]
        rows = np.arange(n)[:, None]
        obstacles[:, :m, 0:2] = delta[rows, nearest]
        obstacles[:, :m, 2] = task.obstacles[nearest, 2]
        obstacles[:, :m, 3] = clearance[rows, nearest]
        obstacles[:, :m, 4] = 1.0

    features = np.concatenate([own, head, robots.reshape(n, -1), obstacles.reshape(n, -1)], axis=1)
    return np.clip(features, -FEATURE_CLIP, FEATURE_CLIP).astype(np.float32), prior, gate


def residual_command(prior: np.ndarray, gate: np.ndarray, actions: np.ndarray, scale: float, bound: float):
    """Command (N, 2) = bound_norm(prior + scale * gate * clip(actions, -1, 1)), the norm scaled down to
    ``bound`` (keeping the direction, as ``PDPolicy`` does) [m/s^2]."""
    residual = scale * np.asarray(gate)[:, None] * np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
    command = np.asarray(prior, dtype=np.float64) + residual
    norm = np.hypot(command[:, 0], command[:, 1])
    return command * np.minimum(1.0, bound / np.maximum(norm, 1e-12))[:, None]


__all__ = [
    "FEATURE_CLIP",
    "K_OBSTACLES",
    "K_ROBOTS",
    "SWARM_PRIORS",
    "SwarmTask",
    "feature_dim",
    "feature_names",
    "formation_terms",
    "residual_command",
    "residual_gate",
    "robot_features",
]
