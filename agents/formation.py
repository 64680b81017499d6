"""The relative-state PD formation controller (15) on a formation graph (incidence matrix D, z_ref)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def incidence_matrix(edges: np.ndarray, n_agents: int) -> np.ndarray:
    """D (N, E) of a digraph: column k has -1 at the tail and +1 at the head of edge k = (tail, head).

    Then z = D^T x stacks the relative positions x_head - x_tail of every edge.
    """
    edges = np.asarray(edges, dtype=int).reshape(-1, 2)
    if edges.size and (edges.min() < 0 or edges.max() >= n_agents):
        raise ValueError(f"edges must index agents 0..{n_agents - 1}, got {edges.tolist()}")
    if np.any(edges[:, 0] == edges[:, 1]):
        raise ValueError("edges must not be self-loops")
    d = np.zeros((n_agents, edges.shape[0]))
    d[edges[:, 0], np.arange(edges.shape[0])] = -1.0
    d[edges[:, 1], np.arange(edges.shape[0])] = 1.0
    return d


@dataclass(frozen=True)
class FormationGraph:
    """Relative-state specification: edges (E, 2) [tail, head] and desired offsets z_ref (E, 2) [m]."""

    edges: np.ndarray
    offsets: np.ndarray
    n_agents: int

    def __post_init__(self) -> None:
        edges = np.asarray(self.edges, dtype=int).reshape(-1, 2)
        offsets = np.asarray(self.offsets, dtype=float).reshape(-1, 2)
        if edges.shape[0] != offsets.shape[0]:
            raise ValueError(f"offsets must have one row per edge ({edges.shape[0]}), got {offsets.shape[0]}")
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "incidence", incidence_matrix(edges, self.n_agents))

    @classmethod
    def from_positions(cls, positions: np.ndarray, edges) -> FormationGraph:
        """The graph whose z_ref are the relative positions of ``positions`` (N, 2) along ``edges``."""
        positions = np.asarray(positions, dtype=float)
        edges = np.asarray(edges, dtype=int).reshape(-1, 2)
        return cls(edges, positions[edges[:, 1]] - positions[edges[:, 0]], positions.shape[0])

    def error(self, positions: np.ndarray) -> np.ndarray:
        """e = z_ref - z, (E, 2), with z = D^T x."""
        return self.offsets - self.incidence.T @ positions


@dataclass(frozen=True)
class PDFormationController:
    """u_NC = k D (e + e_dot) (15), plus an optional anchor term k_a ((p*_i - p_i) - v_i) and damping.

    The relative term alone leaves the formation's common motion undamped; anchoring one or more
    robots (``anchors``: index -> target position) makes the whole formation come to rest there.
    """

    graph: FormationGraph
    gain: float = 1.0
    """k of (15) [1/s^2 on position error, 1/s on velocity error]."""
    anchors: dict = field(default_factory=dict)
    """Robot index -> target position (2,) [m]."""
    anchor_gain: float = 1.0
    """k_a of the anchor term [1/s^2]."""
    damping: float = 0.0
    """k_d of an optional absolute damping -k_d v_i on every robot [1/s]; 0 is the paper's (15)."""
    max_accel: float | None = None
    """Saturation of each robot's command norm [m/s^2]; None leaves (15) unbounded."""

    def __post_init__(self) -> None:
        if not self.gain > 0 or not self.anchor_gain > 0:
            raise ValueError("gain and anchor_gain must be > 0")
        if not self.damping >= 0:
            raise ValueError(f"damping must be >= 0, got {self.damping}")
        if self.max_accel is not None and not self.max_accel > 0:
            raise ValueError(f"max_accel must be > 0 or None, got {self.max_accel}")
        for index in self.anchors:
            if not 0 <= int(index) < self.graph.n_agents:
                raise ValueError(f"anchor index {index} is not an agent of the graph")

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """Cartesian accelerations (N, 2) for unicycle states (N, 4) [x, y, v, phi]."""
        positions = states[:, :2]
        velocities = states[:, 2:3] * np.stack([np.cos(states[:, 3]), np.sin(states[:, 3])], axis=1)
        d = self.graph.incidence
        e = self.graph.error(positions)  # (E, 2)
        e_dot = -d.T @ velocities  # z_ref is constant
        u = self.gain * d @ (e + e_dot) - self.damping * velocities  # (N, 2)
        for index, target in self.anchors.items():
            u[index] += self.anchor_gain * (np.asarray(target) - positions[index] - velocities[index])
        if self.max_accel is not None:  # scale, not clip, so the direction is kept
            norm = np.hypot(u[:, 0], u[:, 1])
            u *= np.minimum(1.0, self.max_accel / np.maximum(norm, 1e-12))[:, None]
        return u
