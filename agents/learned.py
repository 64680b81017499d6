"""Learned nominal policies: a saved stable-baselines3 model behind the same call as ``make_policy("pd", env)``.

``SwarmPolicy`` (the shipped ``swarm_ppo.zip``) reads ``agents.features`` built from the env's state and
scene, so one checkpoint serves any supported swarm; ``LearnedPolicy`` (the legacy ``billiard_ppo.zip``)
reads the env's flat observation of one scenario.

Security: an SB3 ``.zip`` holds pickled Python objects, and loading one runs code from it. Load only
model files you trust (the shipped checkpoint, or ones you trained yourself).
"""

from __future__ import annotations

import json
import zipfile
from importlib import resources
from pathlib import Path

import numpy as np

from agents.formation import PD_ANCHOR_GAIN, PD_DAMPING, PD_GAIN
from safe_swarm_env.observations import ObservationLayout
from shields import ShieldConfig

SHIPPED_CHECKPOINT = "swarm_ppo.zip"
"""The checkpoint ``make_policy("learned", env)`` loads: the swarm-feature residual policy (``SwarmPolicy``)."""
LEGACY_CHECKPOINT = "billiard_ppo.zip"
"""The earlier billiard-only checkpoint (observation (67,), ``LearnedPolicy``), kept loadable by path."""
SWARM_FEATURES = "swarm_v1"
"""``features`` value in a model's metadata: it reads ``agents.features.robot_features``, not the env's observation."""
SWARM_PLANNER_FEATURES = "swarm_v2"
"""``features`` of a model on the ORCA->PD prior (``agents.prior``): ``robot_features`` with ``planner=True``."""
META_KEY = "safe_swarm_meta"
"""Attribute of a saved model (kept in its zip by SB3) that says how its action is used; see ``LearnedPolicy``."""

# the policy module of a saved model names the algorithm that can load it
_ALGORITHMS = {
    "stable_baselines3.common.policies": "PPO",  # ActorCriticPolicy: PPO or A2C share the layout
    "stable_baselines3.ppo.policies": "PPO",
    "stable_baselines3.a2c.policies": "A2C",
    "stable_baselines3.sac.policies": "SAC",
    "stable_baselines3.td3.policies": "TD3",
    "stable_baselines3.ddpg.policies": "DDPG",
}


def pd_from_observation(
    obs: np.ndarray,
    n_agents: int,
    gain: float = PD_GAIN,
    anchor_gain: float = PD_ANCHOR_GAIN,
    damping: float = PD_DAMPING,
) -> np.ndarray:
    """The PD formation command (15) of each robot (B, 2) from its own observation (B, obs_dim) alone.

    u_i = k sum_j (sum_k D_ik e_k + sum_k D_ik e_dot_k) - k_d v_i + [anchored] k_a ((p*_i - p_i) - v_i),
    read off the parallel env's ``ObservationLayout``: own velocity, anchor error and flag, and the
    per-neighbour edge errors and rates. Equal to ``PDPolicy`` up to float32 rounding of the
    observation, so the learned residual sits on a decentralized prior.
    """
    obs = np.asarray(obs, dtype=np.float64)
    layout = ObservationLayout(n_agents, 0, 0)
    velocity = obs[:, layout.VELOCITY]  # (B, 2)
    formation = _formation_block(obs, layout)  # (B, N-1, 5)
    relative = (formation[..., 0:2] + formation[..., 2:4]).sum(axis=1)  # (B, 2)
    anchored = obs[:, layout.ANCHOR_FLAG, None]  # (B, 1)
    return gain * relative - damping * velocity + anchored * anchor_gain * (obs[:, layout.ANCHOR] - velocity)


def _formation_block(obs: np.ndarray, layout: ObservationLayout) -> np.ndarray:
    """(B, N - 1, 5) per other robot: summed edge error (2), its rate (2), edge flag."""
    return obs[:, layout.formation].reshape(-1, layout.n_agents - 1, layout.FORMATION_WIDTH)


PRIORS = ("pd_pass_right", "pd", "none")
"""Hand-written priors a learned residual sits on: ``prior_from_observation``."""
PASS_RIGHT_GAIN = 0.5
"""k_t of the pass-on-the-right term [m/s^2]."""
PASS_RIGHT_RADIUS = 0.55
"""The term acts on neighbours closer than this [m], below the billiard rack's 0.6 m spacing."""
PASS_RIGHT_CONTACT = ShieldConfig().safe_distance
"""... and is at full strength at this distance [m]: D_s of the default ``ShieldConfig`` (the checkpoints'),
fixed so a prior does not change with the scene's D_s."""


def pass_right(
    obs: np.ndarray,
    command: np.ndarray,
    n_agents: int,
    k_robots: int,
    gain: float = PASS_RIGHT_GAIN,
    radius: float = PASS_RIGHT_RADIUS,
    contact: float = PASS_RIGHT_CONTACT,
) -> np.ndarray:
    """A deadlock breaker (B, 2): for each near neighbour j the command pushes towards, a push to the
    right of the line of sight, gain * w_j * rot(-90 deg) d_ij / |d_ij|, w_j = (radius - |d_ij|) / (radius - contact)
    clipped to [0, 1]. Two robots meeting head-on then both veer right and pass, where the shield alone
    stops them face to face; at rest in the formation (neighbours >= 0.6 m away) it is zero.
    """
    layout = ObservationLayout(n_agents, k_robots, 0)
    robots = obs[:, layout.robots].reshape(-1, k_robots, layout.ROBOT_WIDTH)  # (B, k, 5) dx, dy, dvx, dvy, flag
    d = robots[..., 0:2]
    dist = np.hypot(d[..., 0], d[..., 1]) + 1e-9  # (B, k)
    unit = d / dist[..., None]
    towards = (command[:, None, :] * unit).sum(axis=-1) > 0  # (B, k)
    weight = robots[..., 4] * np.clip((radius - dist) / (radius - contact), 0.0, 1.0) * towards
    right = np.stack([unit[..., 1], -unit[..., 0]], axis=-1)  # (B, k, 2)
    return gain * (weight[..., None] * right).sum(axis=1)


def prior_from_observation(obs: np.ndarray, n_agents: int, k_robots: int, prior: str, gains: dict | None = None):
    """The prior command (B, 2): "pd" (15) from the observation, "pd_pass_right" that plus ``pass_right``,
    "none" zeros. ``gains`` may set gain, anchor_gain, damping of the PD part."""
    obs = np.asarray(obs, dtype=np.float64)
    if prior == "none":
        return np.zeros((obs.shape[0], 2))
    if prior not in PRIORS:
        raise ValueError(f"prior must be one of {PRIORS}, got {prior!r}")
    command = pd_from_observation(obs, n_agents, **(gains or {}))
    if prior == "pd_pass_right":
        command = command + pass_right(obs, command, n_agents, k_robots)
    return command


GATE_TOLERANCE = 0.05
"""The residual is off when every edge and anchor error of the robot is below this [m] (the env's goal tolerance)."""
GATE_WIDTH = 0.25
"""... and fully on this far above it [m]."""


def residual_gate(obs: np.ndarray, n_agents: int, tolerance: float = GATE_TOLERANCE, width: float = GATE_WIDTH):
    """Weight (B, 1) in [0, 1] of the learned residual: clip((e_i - tolerance) / width, 0, 1), e_i the
    largest edge (per neighbour) or anchor error robot i observes [m]. Zero inside the goal tolerance,
    so a residual can neither move the formation's rest point nor keep a robot from stopping there."""
    layout = ObservationLayout(n_agents, 0, 0)
    formation = _formation_block(obs, layout)
    edge = np.hypot(formation[..., 0], formation[..., 1]).max(axis=1, initial=0.0)  # (B,)
    anchor = obs[:, layout.ANCHOR]  # (B, 2)
    error = np.maximum(edge, np.hypot(anchor[:, 0], anchor[:, 1]))
    return np.clip((error - tolerance) / width, 0.0, 1.0)[:, None]


def residual_command(obs, actions, n_agents: int, k_robots: int, meta: dict) -> np.ndarray:
    """Command (B, 2) of a residual policy: prior(obs) + residual_scale * gate(obs) * clip(actions, -1, 1).

    ``meta`` is a model's metadata (``META_KEY``): prior, residual_scale, pd_gains, gate (bool). Not
    clipped to the action box; the caller does that.
    """
    obs = np.asarray(obs, dtype=np.float64)
    residual = float(meta.get("residual_scale", 1.0)) * np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
    if meta.get("gate", False):
        residual = residual * residual_gate(obs, n_agents)
    prior = meta.get("prior", "none")
    return prior_from_observation(obs, n_agents, k_robots, prior, meta.get("pd_gains")) + residual


class LearnedPolicy:
    """A saved SB3 model as a policy ``observations -> actions`` on a safe_swarm parallel env.

    Every robot is one row of a batched ``model.predict(..., deterministic=True)`` (parameter sharing,
    as trained). The model's metadata (``META_KEY``, written by ``train/ppo.py``) decides the action,
    ``residual_command``: its ``prior`` (from the observation) plus ``residual_scale`` times the model
    output, gated off near the goal if ``gate``, clipped to the action box. Without metadata (any other
    SB3 model) the model output, clipped, is the action.
    """

    def __init__(self, model, env) -> None:
        self.model = model
        self.env = env.unwrapped
        meta = dict(getattr(model, META_KEY, None) or {})
        self.prior = meta.get("prior", "none")
        if self.prior not in PRIORS:
            raise ValueError(f"model metadata names an unknown prior {self.prior!r}; known: {PRIORS}")
        self.residual_scale = float(meta.get("residual_scale", 1.0))
        self.metadata = meta
        space = self.env.action_space(self.env.possible_agents[0])
        self._low, self._high = space.low.astype(np.float64), space.high.astype(np.float64)

    def actions(self, obs: np.ndarray) -> np.ndarray:
        """Actions (B, 2) for observations (B, obs_dim) of B robots."""
        out, _ = self.model.predict(obs, deterministic=True)
        if not self.metadata:  # a plain SB3 model acts in the env's own action box
            return np.clip(np.asarray(out, dtype=np.float64), self._low, self._high)
        command = residual_command(obs, out, self.env.n, self.env.options.k_robots, self.metadata)
        return np.clip(command, self._low, self._high)

    def __call__(self, observations: dict) -> dict:
        agents = list(observations)
        if not agents:
            return {}
        batch = np.stack([observations[a] for a in agents])
        return dict(zip(agents, self.actions(batch), strict=True))


class PriorPolicy:
    """The hand-written prior alone (``prior_from_observation``): the learned policy with a zero residual."""

    def __init__(self, env, prior: str = "pd_pass_right") -> None:
        if prior not in PRIORS:
            raise ValueError(f"prior must be one of {PRIORS}, got {prior!r}")
        self.env, self.prior = env.unwrapped, prior
        space = self.env.action_space(self.env.possible_agents[0])
        self._low, self._high = space.low.astype(np.float64), space.high.astype(np.float64)

    def __call__(self, observations: dict) -> dict:
        agents = list(observations)
        if not agents:
            return {}
        obs = np.stack([observations[a] for a in agents])
        u = prior_from_observation(obs, self.env.n, self.env.options.k_robots, self.prior)
        return dict(zip(agents, np.clip(u, self._low, self._high), strict=True))


class PlannerPriorPolicy:
    """The shipped policy's prior alone (``agents.prior.PlannerPrior``, ORCA handing over to PD): the
    learned policy with a zero residual, for comparison (``python -m train.evaluate --policies orca_pd``)."""

    def __init__(self, env) -> None:
        self.env = env.unwrapped
        self.bound = float(self.env.options.accel_bound or self.env.shield_config.a_max)
        self._task = None
        self._scene = None

    def __call__(self, observations: dict) -> dict:
        from .features import SwarmTask

        scenario = self.env.scenario
        if scenario is None:
            raise ValueError("the env has no scene yet: call env.reset() before the policy")
        if self._scene is not scenario:
            config = self.env.shield_config
            self._task = SwarmTask.from_scenario(scenario, config.safe_distance, self.bound, "orca_pd", config)
            self._scene = scenario
        u = self._task.prior(self.env.state())
        index = {a: k for k, a in enumerate(self.env.possible_agents)}
        return {a: u[index[a]] for a in observations}


class SwarmPolicy:
    """A saved SB3 model over ``agents.features`` as a policy ``observations -> actions`` for any swarm.

    Each call reads the joint state (``env.state()``) and the scene (``env.scenario``: graph,
    anchors, obstacles), builds every robot's permutation-invariant features
    (``agents.features.robot_features``) and runs all robots as one batch of the shared network
    (parameter sharing). The command is a bounded residual on a prior:
    ``residual_command(prior, gate, action, residual_scale, bound)``, i.e.
    bound_norm(u_prior + residual_scale * gate * clip(action, -1, 1)); the gate is zero inside the goal
    tolerance, so at the formation the command is the prior's. The prior is the metadata's ``prior``:
    ``"orca_pd"`` (``swarm_v2``, the shipped checkpoint) is ``agents.prior.PlannerPrior``, ORCA until a
    robot is blocked, then PD for the rest of the episode; ``"pd"`` (``swarm_v1``) is PD (15) with the
    gains of ``make_policy("pd", env)``. The observations only give the live agents.

    The model's metadata (``META_KEY``) lists the scenarios and swarm sizes it was trained on; an
    env outside them (or with unicycle actions, or another action bound) is a ``ValueError``.
    """

    def __init__(self, model, env) -> None:
        from .features import feature_dim

        self.model = model
        self.env = env.unwrapped
        meta = dict(getattr(model, META_KEY, None) or {})
        self.metadata = meta
        self.residual_scale = float(meta.get("residual_scale", 1.0))
        self.k_robots = int(meta.get("k_robots", 4))
        self.k_obstacles = int(meta.get("k_obstacles", 3))
        self.pd_gains = dict(meta.get("pd_gains") or {})
        self.prior = str(meta.get("prior", "pd"))
        planner = meta.get("features") == SWARM_PLANNER_FEATURES
        if planner != (self.prior == "orca_pd"):
            raise ValueError(f"model metadata: features {meta.get('features')!r} do not go with prior {self.prior!r}")
        check_swarm_support(meta, self.env)
        if model.observation_space.shape != (feature_dim(self.k_robots, self.k_obstacles, planner),):
            raise ValueError(f"model observation space {model.observation_space} is not the swarm feature vector")
        self.bound = float(self.env.options.accel_bound or self.env.shield_config.a_max)
        self._task = None
        self._scene = None

    def task(self):
        from .features import SwarmTask

        scenario = self.env.scenario
        if scenario is None:
            raise ValueError("the env has no scene yet: call env.reset() before the policy")
        if self._scene is not scenario:
            config = self.env.shield_config
            self._task = SwarmTask.from_scenario(
                scenario, config.safe_distance, self.bound, prior=self.prior, config=config, **self.pd_gains
            )
            self._scene = scenario
        return self._task

    def commands(self, states: np.ndarray) -> np.ndarray:
        """Commands (N, 2) [m/s^2] for the joint state (N, 4)."""
        from .features import residual_command, robot_features

        features, prior, gate = robot_features(states, self.task(), self.k_robots, self.k_obstacles)
        out, _ = self.model.predict(features, deterministic=True)
        return residual_command(prior, gate, out, self.residual_scale, self.bound)

    def __call__(self, observations: dict) -> dict:
        if not observations:
            return {}
        u = self.commands(self.env.state())
        index = {a: k for k, a in enumerate(self.env.possible_agents)}
        return {a: u[index[a]] for a in observations}


def check_swarm_support(meta: dict, env) -> None:
    """ValueError unless the swarm-feature model's metadata covers the env's scenario, size and actions."""
    env = env.unwrapped
    trained = meta.get("swarms") or []
    scenarios = sorted({name for name, _ in trained})
    name, n = env.options.scenario, env.n
    sizes = sorted({int(size) for s, size in trained if s == name})
    where = f"(trained on {', '.join(f'{s} N={k}' for s, k in trained)})"
    if name not in scenarios:
        raise ValueError(
            f"this checkpoint does not support scenario {name!r}: it supports {scenarios} {where}; "
            "train one for it with python -m train.ppo --swarms NAME:N ..."
        )
    if not sizes[0] <= n <= sizes[-1]:
        raise ValueError(
            f"this checkpoint supports scenario {name!r} with {sizes[0]}..{sizes[-1]} robots, not N = {n} {where}"
        )
    if env.action_type != "acceleration":
        raise ValueError(
            f"this checkpoint commands Cartesian accelerations; the env has action_type={env.action_type!r}"
        )
    bound = float(env.options.accel_bound or env.shield_config.a_max)
    if not np.isclose(bound, float(meta.get("accel_bound", bound))):
        raise ValueError(
            f"this checkpoint was trained with action bound {meta['accel_bound']} m/s^2, the env has {bound}"
        )


def shipped_checkpoint() -> Path:
    """Path of the checkpoint shipped in the package (agents/checkpoints/swarm_ppo.zip)."""
    return Path(str(resources.files("agents") / "checkpoints" / SHIPPED_CHECKPOINT))


def algorithm_of(path: Path) -> str:
    """Name of the SB3 algorithm that saved ``path``, read from the zip's data (no unpickling)."""
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not a stable-baselines3 model file ({err})") from err
    module = str(data.get("policy_class", {}).get("__module__", ""))
    if module not in _ALGORITHMS:
        raise ValueError(f"{path}: cannot tell the algorithm from policy module {module!r}; pass algo=")
    return _ALGORITHMS[module]


def load_model(path, algo: str | None = None, device: str = "cpu"):
    """Load an SB3 model from ``path`` (runs pickled code from the file: trust it). ``algo`` e.g. "PPO"."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"model file {str(path)!r} does not exist")
    import stable_baselines3

    name = (algo or algorithm_of(path)).upper()
    if not hasattr(stable_baselines3, name):
        raise ValueError(f"unknown stable-baselines3 algorithm {algo!r}")
    return getattr(stable_baselines3, name).load(path, device=device)


def check_spaces(model, env) -> None:
    """ValueError unless the model's observation and action spaces are the env's per-robot spaces."""
    env = env.unwrapped
    agent = env.possible_agents[0]
    observation, action = env.observation_space(agent), env.action_space(agent)
    if model.observation_space.shape != observation.shape:
        raise ValueError(
            f"model observation space {model.observation_space} does not match the env's per-robot "
            f"observation {observation} (scenario {env.options.scenario!r}, N = {env.n}); "
            "train on the same scenario and k_robots/k_obstacles"
        )
    low, high = getattr(model.action_space, "low", None), getattr(model.action_space, "high", None)
    if (
        model.action_space.shape != action.shape
        or low is None
        or not np.allclose(low, action.low)
        or not np.allclose(high, action.high)
    ):
        raise ValueError(
            f"model action space {model.action_space} does not match the env's action space {action} "
            f"(action_type {env.action_type!r})"
        )


def make_learned_policy(name, env, algo: str | None = None, device: str = "cpu"):
    """``"learned"`` -> the shipped swarm checkpoint (``SwarmPolicy``); a path -> that saved SB3 model
    (``SwarmPolicy`` if its metadata says ``features: swarm_v1``, else ``LearnedPolicy`` on the env's
    observation). Loading runs code from the file (pickle): load only files you trust."""
    path = shipped_checkpoint() if name == "learned" else Path(name)
    model = load_model(path, algo=algo, device=device)
    if (getattr(model, META_KEY, None) or {}).get("features") in (SWARM_FEATURES, SWARM_PLANNER_FEATURES):
        return SwarmPolicy(model, env)
    check_spaces(model, env)
    return LearnedPolicy(model, env)


__all__ = [
    "LEGACY_CHECKPOINT",
    "META_KEY",
    "PRIORS",
    "SHIPPED_CHECKPOINT",
    "SWARM_FEATURES",
    "SWARM_PLANNER_FEATURES",
    "LearnedPolicy",
    "PlannerPriorPolicy",
    "PriorPolicy",
    "SwarmPolicy",
    "check_spaces",
    "check_swarm_support",
    "load_model",
    "make_learned_policy",
    "pass_right",
    "pd_from_observation",
    "prior_from_observation",
    "residual_command",
    "residual_gate",
    "shipped_checkpoint",
]
