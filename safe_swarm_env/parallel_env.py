"""PettingZoo parallel environment of the shielded unicycle swarm: actions -> shield -> exact dynamics.

Parallel from the start (no AEC conversion); the AEC view in ``aec.py`` wraps this class.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from shields import DISTANCE_TOLERANCE, CascadedCBFShield, ShieldConfig

from . import DEFAULT_MAX_STEPS
from .core import (
    SHIELD_STATUSES,
    SingleSwarm,
    SwarmLoop,
    reset_states_option,
    state_barriers,
    unshielded,
)
from .observations import ObservationLayout
from .scenarios import SCENARIOS, Scenario, make_scenario

SHIELDS = ("cascaded", "fl_qp2", "none")
ACTION_TYPES = ("acceleration", "unicycle")
DISTURBANCES = ("none", "bounded", "lag")
AGENT_PREFIX = "robot_"
# a command filter maps (states (N, 4), commands (N, 2), obstacles (M, 3) | None) to
# (inputs (N, 2) [a, omega], info) with at least the info keys of ``_unshielded_info``
CommandFilter = Callable[[np.ndarray, np.ndarray, "np.ndarray | None"], tuple[np.ndarray, dict]]

_SHIELD_FIELDS = frozenset(f.name for f in fields(ShieldConfig)) - {"mode"}


@dataclass(frozen=True)
class EnvOptions:
    """Options of ``SafeSwarmParallelEnv`` besides ``render_mode`` and the ``ShieldConfig`` overrides."""

    scenario: str = "billiard"
    """Named scene of SCENARIOS: billiard (Fig. 4), two_robots (Fig. 2), antipodal, random, line, circle."""
    n_agents: int | None = None
    """Number of robots for the scenarios that take it (not billiard, two_robots); None = scenario default."""
    shield: str = "cascaded"
    """"cascaded" (QP1 -> FL -> QP2), "fl_qp2" (FL -> QP2) or "none" (FL and actuator limits only)."""
    action_type: str = "acceleration"
    """"acceleration": Cartesian [a_x, a_y] [m/s^2] shielded by ``shield``; "unicycle": [a, omega] shielded by QP2."""
    accel_bound: float | None = None
    """|a_x|, |a_y| <= accel_bound [m/s^2] for acceleration actions; None = the shield's a_max."""
    disturbance: str = "none"
    """"none"; "bounded": additive w on x_dot, uniform in +-disturbance_bound; "lag": first-order actuator lag."""
    disturbance_bound: tuple[float, float, float, float] = (0.05, 0.05, 0.05, 0.05)
    """Bound of w = [w_x, w_y (m/s), w_v (m/s^2), w_phi (rad/s)]; a number applies to all four. With
    ``disturbance="bounded"`` the shield is told it too (``ShieldConfig.disturbance_bound``), so its rows cover it."""
    lag_time: float = 0.1
    """Time constant of the actuator lag [s]: applied input follows the command as 1 - exp(-t / lag_time)."""
    max_cycles: int = DEFAULT_MAX_STEPS
    """Truncation after this many steps (80 s of simulated time at dt = 0.02 s); PettingZoo's name,
    ``max_steps`` is accepted as an alias."""
    k_robots: int = 4
    """Nearest robots in each observation (padded with zeros and a 0 flag)."""
    k_obstacles: int = 3
    """Nearest obstacles in each observation (padded)."""
    goal_tolerance: float = 0.05
    """Formation reached when every edge error and anchor error is at most this [m] ..."""
    rest_speed: float = 0.05
    """... and every robot is slower than this [m/s]."""
    collision_tolerance: float = DISTANCE_TOLERANCE
    """A pair closer than D_s - tolerance, or a robot deeper than tolerance in an obstacle, costs 1 [m]."""
    success_bonus: float = 1.0
    """Reward added on the step the formation is reached."""

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            hint = _did_you_mean(self.scenario, SCENARIOS)
            raise ValueError(f"unknown scenario {self.scenario!r}{hint}; choose one of {SCENARIOS}")
        for name, value, choices in (
            ("shield", self.shield, SHIELDS),
            ("action_type", self.action_type, ACTION_TYPES),
            ("disturbance", self.disturbance, DISTURBANCES),
        ):
            if value not in choices:
                raise ValueError(
                    f"option {name} must be one of {choices}, got {value!r}{_did_you_mean(value, choices)}"
                )
        if self.n_agents is not None and (
            not isinstance(self.n_agents, (int, np.integer)) or isinstance(self.n_agents, bool) or self.n_agents < 1
        ):
            raise ValueError(f"option n_agents must be a positive integer or None, got {self.n_agents!r}")
        for name in ("max_cycles", "k_robots", "k_obstacles"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < (name == "max_cycles"):
                label = "max_cycles (alias max_steps)" if name == "max_cycles" else name
                raise ValueError(f"option {label} must be an integer >= {int(name == 'max_cycles')}, got {value!r}")
        positive = ["lag_time", "goal_tolerance", "rest_speed"] + ([] if self.accel_bound is None else ["accel_bound"])
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"option {name} must be a finite number > 0, got {value!r}")
        for name in ("collision_tolerance", "success_bonus"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"option {name} must be a finite number >= 0, got {value!r}")
        bound = (
            np.broadcast_to(np.asarray(self.disturbance_bound, dtype=float), (4,))
            if _is_numeric(self.disturbance_bound)
            else None
        )
        if bound is None or not np.all(np.isfinite(bound)) or np.any(bound < 0):
            raise ValueError(
                f"option disturbance_bound must be one or four finite numbers >= 0, got {self.disturbance_bound!r}"
            )
        object.__setattr__(self, "disturbance_bound", tuple(float(b) for b in bound))

    @property
    def max_steps(self) -> int:
        """Alias of ``max_cycles``."""
        return self.max_cycles


def _did_you_mean(value, choices) -> str:
    """`` (did you mean 'x'?)`` for a string close to one of ``choices``, else empty."""
    close = difflib.get_close_matches(value, choices, n=1) if isinstance(value, str) else []
    return f" (did you mean {close[0]!r}?)" if close else ""


def _is_numeric(value) -> bool:
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return False
    return array.ndim == 0 or array.shape == (4,)


# other names accepted for an option: alias -> option
OPTION_ALIASES = {"max_steps": "max_cycles"}


def parse_options(options: dict) -> tuple[EnvOptions, ShieldConfig]:
    """Split keyword options into EnvOptions and ShieldConfig overrides.

    An unknown keyword is a ``TypeError`` with a did-you-mean (Python's convention for an unexpected
    keyword, which wrappers such as TorchRL's ``GymEnv`` probe for); a bad value is a ``ValueError``.
    """
    env_names = {f.name for f in fields(EnvOptions)}
    for alias, name in OPTION_ALIASES.items():
        if alias in options:
            value = options.pop(alias)
            if name in options and options[name] != value:
                raise ValueError(f"option {alias} is an alias of {name}: pass one, got {value!r} and {options[name]!r}")
            options.setdefault(name, value)
    base = options.pop("shield_config", None)
    if base is not None and not isinstance(base, ShieldConfig):
        raise ValueError(f"option shield_config must be a ShieldConfig, got {type(base).__name__}")
    if "mode" in options:
        raise ValueError("option 'mode' is not accepted: choose the shield with shield='cascaded'|'fl_qp2'|'none'")
    unknown = [k for k in options if k not in env_names and k not in _SHIELD_FIELDS]
    if unknown:
        known = sorted(env_names | _SHIELD_FIELDS | set(OPTION_ALIASES) | {"shield_config", "render_mode"})
        hints = {k: difflib.get_close_matches(str(k), known, n=1) for k in unknown}
        # Python's own wording for an unexpected keyword (3.13 style), which wrappers match on
        detail = "; ".join(
            f"got an unexpected keyword argument {k!r}" + (f". Did you mean {h[0]!r}?" if h else "")
            for k, h in hints.items()
        )
        raise TypeError(f"SafeSwarmParallelEnv() {detail} Known options: {known}")
    env_options = EnvOptions(**{k: v for k, v in options.items() if k in env_names})
    overrides = {k: v for k, v in options.items() if k in _SHIELD_FIELDS}
    config = replace(base if base is not None else ShieldConfig(), **overrides)
    return env_options, config


class SafeSwarmParallelEnv(ParallelEnv):
    """N unicycle robots reach a formation; every command passes a cascaded CBF shield (paper Sec. IV).

    Build with ``safe_swarm_env.parallel_env(**options)``; options are the fields of ``EnvOptions``
    (scenario, n_agents, shield, action_type, accel_bound, disturbance, disturbance_bound, lag_time,
    max_cycles (alias max_steps), k_robots, k_obstacles, goal_tolerance, rest_speed, collision_tolerance,
    success_bonus), any ``ShieldConfig`` field except ``mode`` (e.g. ``headway=1.0``, ``dt=0.05``),
    ``shield_config`` (a base ShieldConfig) and ``render_mode``. A misspelt option is a ``TypeError``
    with a did-you-mean (what Python raises for an unexpected keyword); a bad value is a ``ValueError``
    naming the option.
    The scenario's own ``safe_distance`` (two_robots: 0.6 m) applies unless ``safe_distance`` is passed.

    **Agents**: ``robot_0 .. robot_{N-1}``, all acting every step; they end together.

    **State** (``state()``, ``state_space``): (N, 4) float64 rows ``[x, y, v, phi]``, agent order,
    x, y [m], v [m/s] (signed, reversing allowed), phi [rad] in [-pi, pi).

    **Observation** of robot i, float32, world frame, relative quantities are ``other - self``:

    ======================  ==========  ==========================================================
    slice                   units       content
    ======================  ==========  ==========================================================
    0:7     own             m, m/s, -   x, y, v cos phi, v sin phi, v, cos phi, sin phi
    7:10    anchor          m, -        p*_i - p_i (x, y), 1 if i is anchored else 0 (then 0, 0)
    10:10+5(N-1) formation  m, m/s, -   per other robot j (index order, j != i): the summed signed
                                        edge error sum_k D_ik e_k (2), its rate sum_k D_ik e_dot_k
                                        (2) over edges k joining i and j, and 1 if such an edge
                                        exists; then u_PD_i = k (sum of the errors and rates) + the
                                        anchor term reproduces (15)
    next 5 k_robots         m, m/s, -   k nearest robots by distance: dx, dy, dvx, dvy, 1 (padding 0)
    next 4 k_obstacles      m, -        k nearest obstacles by centre distance: dx, dy, radius, 1
    ======================  ==========  ==========================================================

    Size ``7 + 3 + 5 (N - 1) + 5 k_robots + 4 k_obstacles`` (billiard with defaults: 67). Bounds are
    finite (``observations.ObservationLayout.bounds``): own velocity and speed in ``+-v_max``,
    relative velocities and formation error rates in ``+-2 v_max``, cos/sin in [-1, 1], the flags in
    [0, 1], and every position, offset and radius in ``+-position_bound`` (``position_bound``: twice
    the scene's extent plus the ``v_max dt max_cycles`` a robot can travel). The observation is
    clipped to them, which changes nothing in an undisturbed episode.

    **Action** (float32 Box, per robot): ``action_type="acceleration"``: the nominal Cartesian
    acceleration ``[a_x, a_y]`` [m/s^2] in ``[-accel_bound, accel_bound]^2`` (default a_max), passed
    through the shield; ``"unicycle"``: ``[a, omega]`` [m/s^2, rad/s] in ``[-a_max, a_max] x
    [-omega_max, omega_max]``, shielded by QP2 alone ("cascaded" and "fl_qp2" coincide there; no
    mass-point layer exists for unicycle commands). With ``shield="none"`` acceleration commands go
    through feedback linearization (10), (18)-(19) and every command through the actuator box only.
    Out-of-bounds values are clipped to the action space; any finite float array of shape (2,) is
    accepted; NaN/inf, a wrong shape, a missing or an unknown agent is a ``ValueError`` naming it.

    **Dynamics**: exact zero-order-hold unicycle step (``dynamics.step``) of length dt; disturbance
    "bounded" adds w ~ U(-b, b) (N, 4) to x_dot, drawn each step from the env's generator; "lag"
    applies u_applied += (1 - exp(-dt / lag_time)) (u_shield - u_applied) (the shield does not know).

    **Reward** (shared by all robots, cooperative): ``-dt * Phi`` with the formation error
    ``Phi = (sum_k |e_k| + sum_a |p*_a - p_a|) / (E + A)`` [m] over the E formation edges and A
    anchors after the step, plus ``success_bonus`` on the step the formation is reached. Safety is
    not in the reward: it is the cost (safety-gymnasium convention).

    **Termination**: every edge error and anchor error <= ``goal_tolerance`` (0.05 m) and every
    ``|v| <= rest_speed`` (0.05 m/s); all robots terminate together. **Truncation**: ``max_cycles``.

    **infos[agent]** after each step: ``cost`` (1.0 if the robot is in a violation after the step:
    a robot closer than D_s - collision_tolerance, or its centre within r + D_s/2 - tolerance of an
    obstacle), ``min_distance`` (to the nearest robot, m, inf if alone), ``obstacle_clearance``
    (centre distance - r - D_s/2 to the nearest obstacle, m, inf without obstacles),
    ``min_barrier`` (smallest barrier h over the shield rows of the robot, at the state the shield
    filtered), ``shield_intervention`` (|u - unshielded u|), ``shield_fallback`` (bool: the QP
    ladder relaxed or braked this step), ``shield_status`` (int: the QP2 status as an index of
    ``SHIELD_STATUSES``: 0 skipped, 1 optimal, 2 relaxed, 3 failed), ``nominal_action`` (clipped
    action, float64 (2,)), ``applied_action`` ([a, omega] applied, float64 (2,)). Every value is a
    float, int, bool or float64 array, so array-only clients (TorchRL, BenchMARL) can stack them.
    ``reset`` gives the same keys.

    **Randomness**: one ``np.random.Generator`` made by ``reset(seed=...)`` (kept when seed is None)
    builds the scenario and draws every disturbance. ``reset(options={"states": (N, 4)})`` starts
    from given states; other reset options are ignored (PettingZoo's API test passes arbitrary ones).

    **Shield hook**: ``command_filter`` is the callable the env applies each step (see
    ``CommandFilter``); ``shields.ShieldWrapper`` installs a shield there in an env built with
    ``shield="none"``. When it is a method of an object with ``reset()`` (a ``CascadedCBFShield``,
    whose warm-start memory spans steps, or a ``DeadlockResolver``), ``reset`` calls that too, so
    an episode never depends on the one before it.

    **Rendering**: ``"rgb_array"``: ``render()`` returns a (400, 640, 3) uint8 frame of robots with
    heading and safety radius D_s/2, obstacles, formation edges, goals, trails and a panel of the
    minimum barrier and the largest intervention; ``"human"``: the same figure drawn every step
    (in a window on an interactive matplotlib backend; headless it only draws).

    **Version history**: v0 (initial).
    """

    metadata: ClassVar[dict] = {
        "name": "safe_swarm_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 25,
        "is_parallelizable": True,
    }

    def __init__(self, render_mode: str | None = None, **options) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        explicit_safe_distance = "safe_distance" in options
        self.options, config = parse_options(dict(options))
        opts = self.options
        # a probe scene fixes N, the obstacle count and any scenario safe distance; reset rebuilds it seeded
        probe = make_scenario(opts.scenario, np.random.default_rng(0), opts.n_agents)
        if probe.safe_distance is not None and not explicit_safe_distance:
            config = replace(config, safe_distance=probe.safe_distance)
        if opts.disturbance == "bounded" and "shield_config" not in options:
            # the env knows its own disturbance: the shield's sampled-data rows cover it (docs/sampled_data.md)
            config = replace(config, disturbance_bound=opts.disturbance_bound)
        if opts.shield != "none":
            config = replace(config, mode=opts.shield)
        self.shield_config = config
        self.shield = opts.shield
        self.action_type = opts.action_type
        self.dt = config.dt
        self.n = probe.n_agents
        self.possible_agents = [f"{AGENT_PREFIX}{k}" for k in range(self.n)]
        self.agents: list[str] = []

        if opts.action_type == "acceleration":
            bound = opts.accel_bound if opts.accel_bound is not None else config.a_max
            low, high = np.array([-bound, -bound]), np.array([bound, bound])
        else:
            low, high = np.array([-config.a_max, -config.omega_max]), np.array([config.a_max, config.omega_max])
        self.action_low, self.action_high = low, high  # (2,) the action box, float64
        self._action_spaces = {
            a: spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
            for a in self.possible_agents
        }
        self.observation_layout = ObservationLayout(
            self.n, opts.k_robots, opts.k_obstacles, config.v_max, position_bound(probe, config, opts.max_cycles)
        )
        self.obs_dim = self.observation_layout.obs_dim
        obs_low, obs_high = self._observation_bounds()
        self._observation_spaces = {a: spaces.Box(obs_low, obs_high, dtype=np.float32) for a in self.possible_agents}
        inf = np.inf
        self.state_space = spaces.Box(
            np.tile([-inf, -inf, -inf, -np.pi], (self.n, 1)),
            np.tile([inf, inf, inf, np.pi], (self.n, 1)),
            dtype=np.float64,
        )
        # the closed loop (safe_swarm_env.core) with B = 1: state, held input, generator, scene arrays
        self._loop = SwarmLoop(1, opts, config, self.observation_layout, self.n)
        self._loop.states[0] = probe.states
        self.command_filter = self._default_filter()
        self.scenario: Scenario | None = None
        self._renderer = None
        self._history: dict[str, list] = {}

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._action_spaces[agent]

    def _observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.observation_layout.bounds()

    # ------------------------------------------------------------------ filter
    @property
    def command_filter(self) -> CommandFilter:
        """The one-swarm filter applied each step (the shield hook; ``shields.ShieldWrapper`` sets it)."""
        return self._command_filter

    @command_filter.setter
    def command_filter(self, value: CommandFilter) -> None:
        self._command_filter = value
        self._loop.command_filter = SingleSwarm(value)

    def _default_filter(self) -> CommandFilter:
        if self.shield == "none":
            return UnshieldedFilter(self.shield_config, self.n, linearize=self.action_type == "acceleration")
        shield = CascadedCBFShield(self.shield_config)
        return shield.filter if self.action_type == "acceleration" else shield.filter_unicycle

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None, options: dict | None = None):
        self.scenario = self._loop.reset_swarm(0, seed, options)
        reset_filter = getattr(getattr(self.command_filter, "__self__", None), "reset", None)
        if callable(reset_filter):
            reset_filter()
        self.agents = self.possible_agents[:]
        self._live = set(self.agents)
        seen, cost, h_agent = self._loop.reset_measures(np.array([0]))
        zeros = np.zeros((self.n, 2))
        infos = self._infos(
            cost[0], seen.min_distance[0], seen.clearance[0], h_agent[0], np.zeros(self.n), False, 0, zeros, zeros
        )
        if self.render_mode is not None:
            # t = 0 included, so a frame of the reset state already has a point in each panel
            self._history = {
                "positions": [self._loop.states[0, :, :2].copy()],
                "min_barrier": [float(np.min(h_agent))],
                "intervention": [0.0],
            }
        return {a: seen.obs[0, k] for k, a in enumerate(self.agents)}, infos

    def step(self, actions: dict):
        if not self.agents:
            raise RuntimeError("step() called without a running episode: call reset() first")
        commands = self._commands(actions)
        result = self._loop.step(commands[None])
        seen, h_agent = result.seen, result.min_barrier[0]
        reached, truncated = bool(seen.reached[0]), bool(result.truncated[0])
        infos = self._infos(
            result.cost[0],
            seen.min_distance[0],
            seen.clearance[0],
            h_agent,
            result.intervention[0],
            bool(result.fallback[0]),
            result.status,
            commands,
            result.applied[0],
        )
        agents = self.agents
        observations = {a: seen.obs[0, k] for k, a in enumerate(agents)}
        rewards = dict.fromkeys(agents, float(result.reward[0]))
        terminations = dict.fromkeys(agents, reached)
        truncations = dict.fromkeys(agents, truncated)
        if reached or truncated:
            self.agents = []
        if self.render_mode is not None:
            self._history["positions"].append(self._loop.states[0, :, :2].copy())
            self._history["min_barrier"].append(float(np.min(h_agent)))
            self._history["intervention"].append(float(np.max(result.intervention[0])))
            if self.render_mode == "human":
                self.render()
        return observations, rewards, terminations, truncations, infos

    def _commands(self, actions: dict) -> np.ndarray:
        """Stack, check and clip the per-agent actions into commands (N, 2) float64."""
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> action, got {type(actions).__name__}")
        if actions.keys() != self._live:
            missing = [a for a in self.agents if a not in actions]
            extra = [a for a in actions if a not in self._live]
            raise ValueError(f"actions must cover exactly the live agents; missing {missing}, unknown {extra}")
        try:  # fast path: one conversion; a failure is diagnosed per agent below
            commands = np.array([actions[a] for a in self.agents])
        except (TypeError, ValueError):
            commands = None
        if (
            commands is None
            or commands.dtype.kind not in "biuf"  # words, objects, complex (its imaginary part would be dropped)
            or commands.shape != (self.n, 2)
            or not np.isfinite(commands).all()
        ):
            self._diagnose(actions)
        return np.clip(commands.astype(np.float64, copy=False), self.action_low, self.action_high)

    def _diagnose(self, actions: dict) -> None:
        """Raise the ValueError that names the first agent with a bad action."""
        for agent in self.agents:
            try:
                action = np.asarray(actions[agent])
            except (TypeError, ValueError) as err:
                raise ValueError(f"action of {agent!r} is not a numeric array: {actions[agent]!r}") from err
            if action.dtype.kind not in "biuf":
                raise ValueError(f"action of {agent!r} must be real numbers, got {action.dtype}: {actions[agent]!r}")
            if action.shape != (2,):
                raise ValueError(f"action of {agent!r} must have shape (2,), got {action.shape}")
            if not np.all(np.isfinite(action)):
                raise ValueError(f"action of {agent!r} contains NaN or inf: {actions[agent]!r}")
        raise ValueError("actions could not be stacked into (N, 2)")  # unreachable for valid single actions

    # ------------------------------------------------------------------ measurements
    def _infos(self, cost, dmin, clearance, h_agent, intervention, fallback, status: int, nominal, applied) -> dict:
        return {
            a: {
                "cost": float(cost[k]),
                "min_distance": float(dmin[k]),
                "obstacle_clearance": float(clearance[k]),
                "min_barrier": float(h_agent[k]),
                "shield_intervention": float(intervention[k]),
                "shield_fallback": fallback,
                "shield_status": status,
                "nominal_action": nominal[k].copy(),
                "applied_action": applied[k].copy(),
            }
            for k, a in enumerate(self.possible_agents)
        }

    # ------------------------------------------------------------------ API
    def state(self) -> np.ndarray:
        """Joint state (N, 4) float64, rows [x, y, v, phi] in agent order (a copy)."""
        return self._loop.states[0].copy()

    @property
    def rng(self) -> np.random.Generator | None:
        """The one generator of the env (made by ``reset(seed=...)``): scenes and disturbances."""
        return self._loop.rngs[0]

    @property
    def steps(self) -> int:
        """Steps taken in the running episode."""
        return int(self._loop.steps[0])

    @property
    def obstacles(self) -> np.ndarray:
        """Obstacles (M, 3) [x, y, r] of the current scene."""
        return self.scenario.obstacles if self.scenario is not None else np.zeros((0, 3))

    @property
    def history(self) -> dict:
        """Positions, min barrier and max intervention at reset and after every step, kept only when rendering."""
        return self._history

    def render(self):
        if self.render_mode is None:
            return None
        if self._renderer is None:
            from .render import SwarmRenderer

            self._renderer = SwarmRenderer(human=self.render_mode == "human", fps=self.metadata["render_fps"])
        frame = self._renderer.draw(self)
        return frame if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def position_bound(scenario: Scenario, config: ShieldConfig, max_cycles: int) -> float:
    """Bound [m] of the positions and offsets in observations: twice the farthest a robot gets from the
    origin in an episode (the scene's extent plus v_max dt max_cycles), so offsets between robots fit too."""
    points = [scenario.states[:, :2], scenario.goals, scenario.obstacles[:, :2] + scenario.obstacles[:, 2:]]
    extent = max(float(np.abs(p).max(initial=0.0)) for p in points)
    return float(np.ceil(2.0 * (extent + config.v_max * config.dt * max_cycles)))


class UnshieldedFilter:
    """The ``shield="none"`` command filter: FL (10), (18)-(19) for acceleration commands, then the
    actuator box; no safety. Its info has the shield's keys, nothing solved, barriers measured."""

    def __init__(self, config: ShieldConfig, n_agents: int, linearize: bool = True) -> None:
        self.config, self.linearize = config, linearize
        self.n_agents = n_agents

    def __call__(self, states: np.ndarray, commands: np.ndarray, obstacles: np.ndarray | None):
        batch_obstacles = None if obstacles is None else np.asarray(obstacles, dtype=float).reshape(1, -1, 3)
        u, info = unshielded(self.config, states[None], commands[None], batch_obstacles, self.linearize)
        info.update(fallback=False, braking_fallback=False, intervention=info["intervention"][0])
        return u[0], info


__all__ = [
    "ACTION_TYPES",
    "DISTURBANCES",
    "OPTION_ALIASES",
    "SHIELDS",
    "SHIELD_STATUSES",
    "EnvOptions",
    "SafeSwarmParallelEnv",
    "UnshieldedFilter",
    "parse_options",
    "position_bound",
    "reset_states_option",
    "state_barriers",
]
