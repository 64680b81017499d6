"""The task's formation graph: incidence matrix D and desired offsets z_ref of the relative-state spec.

The geometry a swarm must reach is part of the task (scenarios build it); the PD controller (15)
that drives it there lives in ``agents.formation``.
"""

from __future__ import annotations

from dataclasses import dataclass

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
