"""Named scenes: start states, formation graph and anchors of the nominal controller, obstacles.

Every scenario is built from one ``np.random.Generator`` so a seed fixes the whole scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .formation import FormationGraph

SCENARIOS = ("billiard", "two_robots", "antipodal", "random", "line", "circle", "crossing", "reflection")
REFLECTION_PITCH = 0.8  # [m] grid pitch of the "reflection" crossing (issue 14's grid crossing)
REFLECTION_JITTER = 0.1  # [m] uniform per coordinate


@dataclass(frozen=True)
class Scenario:
    """A scene: states (N, 4) [x, y, v, phi], a formation graph, anchors, obstacles (M, 3) [x, y, r]."""

    name: str
    states: np.ndarray
    graph: FormationGraph
    goals: np.ndarray  # (N, 2) where each robot ends when the formation is reached at its anchors
    anchors: dict = field(default_factory=dict)
    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    safe_distance: float | None = None  # overrides ShieldConfig.safe_distance when set (Fig. 2)

    @property
    def n_agents(self) -> int:
        return self.states.shape[0]


def _rest(positions: np.ndarray, headings: np.ndarray) -> np.ndarray:
    return np.column_stack([positions, np.zeros(len(positions)), headings])


def _chain(n: int) -> np.ndarray:
    return np.column_stack([np.arange(n - 1), np.arange(1, n)])


def billiard_rack(spacing: float = 0.6, apex=(2.0, 0.0)) -> np.ndarray:
    """Six positions (6, 2) of a billiard rack (triangle of rows 1, 2, 3) pointing at -x."""
    dx, dy = spacing * np.sqrt(3) / 2, spacing / 2
    rows = [(0, [0.0]), (1, [-dy, dy]), (2, [-2 * dy, 0.0, 2 * dy])]
    return np.array([[apex[0] + r * dx, apex[1] + y] for r, ys in rows for y in ys])


def billiard(rng: np.random.Generator) -> Scenario:
    """Paper Fig. 4: 6 robots from a column on the left into a billiard rack behind three obstacles."""
    goals = billiard_rack()
    # slots assigned in reverse so paths cross in the middle of the field
    starts = np.column_stack([np.full(6, -3.0), np.linspace(1.5, -1.5, 6)])
    starts = starts + rng.uniform(-0.05, 0.05, starts.shape)
    order = np.array([5, 3, 1, 0, 2, 4])
    goals = goals[order]
    edges = np.array([[0, 1], [0, 2], [1, 2], [1, 3], [1, 4], [2, 4], [2, 5], [3, 4], [4, 5]])
    edges = np.column_stack([np.argsort(order)[edges[:, 0]], np.argsort(order)[edges[:, 1]]])
    graph = FormationGraph.from_positions(goals, edges)
    obstacles = np.array([[-0.5, 0.9, 0.25], [-0.4, -0.7, 0.3], [0.6, 0.1, 0.2]])
    anchor = int(np.argsort(order)[0])
    return Scenario("billiard", _rest(starts, np.zeros(6)), graph, goals, {anchor: goals[anchor]}, obstacles)


def two_robots(rng: np.random.Generator) -> Scenario:
    """Paper Fig. 2: two robots 0.2 m apart with D_s = 0.6, each sent past the other."""
    starts = np.array([[-0.1, 0.0], [0.1, 0.0]])
    starts[:, 1] += rng.uniform(-0.01, 0.01, 2)  # breaks the zero-measure symmetric deadlock
    goals = np.array([[1.5, 0.0], [-1.5, 0.0]])
    graph = FormationGraph.from_positions(goals, np.zeros((0, 2), dtype=int))
    return Scenario(
        "two_robots",
        _rest(starts, np.array([0.0, np.pi])),
        graph,
        goals,
        {0: goals[0], 1: goals[1]},
        safe_distance=0.6,
    )


def antipodal(rng: np.random.Generator, n_agents: int = 8, radius: float | None = None) -> Scenario:
    """Circle swap: N robots on a circle, each anchored to the antipodal point (Sec. IV.C)."""
    if n_agents < 2:
        raise ValueError(f"antipodal needs n_agents >= 2, got {n_agents}")
    radius = radius if radius is not None else max(2.0, 0.12 * n_agents)
    # perturbation: up to 10% of the spacing (and at most 0.05 rad), so neighbours never start overlapping
    jitter = min(0.05, 0.1 * 2 * np.pi / n_agents)
    angles = 2 * np.pi * np.arange(n_agents) / n_agents + rng.uniform(-jitter, jitter, n_agents)
    starts = radius * np.column_stack([np.cos(angles), np.sin(angles)])
    goals = -starts
    graph = FormationGraph.from_positions(goals, np.zeros((0, 2), dtype=int))
    states = _rest(starts, angles + np.pi)
    return Scenario("antipodal", states, graph, goals, {k: goals[k] for k in range(n_agents)})


def random_scene(rng: np.random.Generator, n_agents: int = 6, n_obstacles: int = 2) -> Scenario:
    """Random spanning-tree formation, random obstacles and random start, all at least D_s apart."""
    if n_agents < 1:
        raise ValueError(f"random needs n_agents >= 1, got {n_agents}")
    side = 1.2 * np.sqrt(n_agents) + 2.0
    obstacles = np.column_stack(
        [rng.uniform(-0.4 * side, 0.4 * side, (n_obstacles, 2)), rng.uniform(0.15, 0.35, n_obstacles)]
    )
    starts = _spread(rng, n_agents, side, obstacles, center=(-side / 2, 0.0))
    goals = _spread(rng, n_agents, side, obstacles, center=(side / 2, 0.0))
    parents = np.array([rng.integers(0, k) for k in range(1, n_agents)], dtype=int)
    edges = np.column_stack([parents, np.arange(1, n_agents)]) if n_agents > 1 else np.zeros((0, 2), dtype=int)
    graph = FormationGraph.from_positions(goals, edges)
    return Scenario(
        "random", _rest(starts, rng.uniform(-np.pi, np.pi, n_agents)), graph, goals, {0: goals[0]}, obstacles
    )


def _spread(rng, n, side, obstacles, center, min_gap=0.7, tries=20_000) -> np.ndarray:
    """n points in a square around ``center`` (at least side/2 wide, at most ~25% filled), min_gap apart."""
    points: list[np.ndarray] = []
    half = max(side / 4 + 0.5, 0.5 * min_gap * np.sqrt(4 * n / 0.25) / 2)
    for _ in range(tries):
        p = np.asarray(center) + rng.uniform(-half, half, 2)
        if obstacles.shape[0] and np.any(np.hypot(*(obstacles[:, :2] - p).T) < obstacles[:, 2] + min_gap):
            continue
        if points and np.min(np.hypot(*(np.array(points) - p).T)) < min_gap:
            continue
        points.append(p)
        if len(points) == n:
            return np.array(points)
    raise ValueError(f"could not place {n} robots without overlap; lower n_agents")


def line(rng: np.random.Generator, n_agents: int = 5) -> Scenario:
    """Scattered robots into a line formation 0.6 m apart, chain graph, first robot anchored."""
    goals = np.column_stack([np.linspace(0, 0.6 * (n_agents - 1), n_agents), np.zeros(n_agents)])
    starts = _spread(rng, n_agents, 1.2 * np.sqrt(n_agents) + 2, np.zeros((0, 3)), center=(0.0, -2.5))
    graph = FormationGraph.from_positions(goals, _chain(n_agents))
    return Scenario("line", _rest(starts, rng.uniform(-np.pi, np.pi, n_agents)), graph, goals, {0: goals[0]})


def circle(rng: np.random.Generator, n_agents: int = 6) -> Scenario:
    """Scattered robots into a ring (cycle graph), first robot anchored."""
    radius = max(1.0, 0.15 * n_agents)
    ang = 2 * np.pi * np.arange(n_agents) / n_agents
    goals = radius * np.column_stack([np.cos(ang), np.sin(ang)])
    starts = _spread(rng, n_agents, 1.2 * np.sqrt(n_agents) + 2, np.zeros((0, 3)), center=(0.0, 0.0))
    edges = np.column_stack([np.arange(n_agents), (np.arange(n_agents) + 1) % n_agents])
    graph = FormationGraph.from_positions(goals, edges)
    return Scenario("circle", _rest(starts, rng.uniform(-np.pi, np.pi, n_agents)), graph, goals, {0: goals[0]})


def _anchored(name: str, states: np.ndarray, goals: np.ndarray) -> Scenario:
    """A scene where every robot is anchored to its own goal, with no formation edges."""
    graph = FormationGraph.from_positions(goals, np.zeros((0, 2), dtype=int))
    return Scenario(name, states, graph, goals, {k: goals[k] for k in range(goals.shape[0])})


def crossing(rng: np.random.Generator, n_agents: int = 20) -> Scenario:
    """Dense crossing: random starts in one square, each robot anchored to a random goal in the same square."""
    side = 1.2 * np.sqrt(n_agents) + 2
    starts = _spread(rng, n_agents, side, np.zeros((0, 3)), center=(0.0, 0.0))
    goals = _spread(rng, n_agents, side, np.zeros((0, 3)), center=(0.0, 0.0))
    return _anchored("crossing", _rest(starts, rng.uniform(-np.pi, np.pi, n_agents)), goals)


def reflection_grid(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """States (N, 4) at rest on a jittered ``REFLECTION_PITCH`` grid centred on the origin (random headings) and
    goals (N, 2) = -positions: every robot's path runs through the centre."""
    side = int(np.ceil(np.sqrt(n)))
    cells = np.stack(np.meshgrid(np.arange(side), np.arange(side)), axis=-1).reshape(-1, 2)[:n] * REFLECTION_PITCH
    positions = cells - cells.mean(axis=0) + rng.uniform(-REFLECTION_JITTER, REFLECTION_JITTER, (n, 2))
    return np.column_stack([positions, np.zeros(n), rng.uniform(-np.pi, np.pi, n)]), -positions


def reflection(rng: np.random.Generator, n_agents: int = 25) -> Scenario:
    """Grid crossing through the centre: robots on a jittered ``REFLECTION_PITCH`` grid, each anchored to its
    point reflection through the centre, so the whole swarm meets there (``reflection_grid``)."""
    return _anchored("reflection", *reflection_grid(rng, n_agents))


def make_scenario(name: str, rng: np.random.Generator, n_agents: int | None = None) -> Scenario:
    """Build the named scenario; ``n_agents`` only where the scenario takes it."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose one of {SCENARIOS}")
    if name in ("billiard", "two_robots"):
        if n_agents is not None and n_agents != (6 if name == "billiard" else 2):
            raise ValueError(f"scenario {name!r} has a fixed number of robots; do not pass n_agents={n_agents}")
        return billiard(rng) if name == "billiard" else two_robots(rng)
    builders = {
        "antipodal": antipodal,
        "random": random_scene,
        "line": line,
        "circle": circle,
        "crossing": crossing,
        "reflection": reflection,
    }
    return builders[name](rng) if n_agents is None else builders[name](rng, n_agents=n_agents)
