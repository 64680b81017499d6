"""make_policy: named nominal policies as callables on the parallel env's dicts, observations -> actions.

Every policy has the same call, ``actions = policy(observations)``; a learned policy plugs into it.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np

from .formation import PDFormationController, scenario_policy

POLICIES = ("pd", "zero", "random", "learned")


class PDPolicy:
    """The paper's PD formation controller (15) with the scenario's anchors, on the env's dicts.

    Design: (15) is centralized (robot i needs its neighbours' velocities and the graph's offsets),
    so the policy reads the joint state from ``env.unwrapped.state()`` and the graph from
    ``env.unwrapped.scenario`` at call time, and rebuilds the controller when ``reset`` draws a new
    scene. The observations are accepted for the common signature and give the live agents. The
    controller is ``formation.scenario_policy`` (its tuned gains unless ``gain``, ``anchor_gain``,
    ``damping`` are given), so an env episode matches ``evaluation.rollout.rollout`` bit for bit. For
    acceleration actions its command is scaled to the action bound's norm, so the env's
    per-component clipping never turns it. (The per-robot
    observation also carries the signed edge errors, so a decentralized policy can learn (15).)

    For ``action_type="unicycle"`` the Cartesian command is feedback-linearized (10), (18)-(19).
    """

    def __init__(self, env, **gains) -> None:
        unknown = set(gains) - {"gain", "anchor_gain", "damping"}
        if unknown:
            raise ValueError(f"unknown PD option(s) {sorted(unknown)}; known: gain, anchor_gain, damping")
        self.env = env.unwrapped
        self.gains = gains
        self._controller: PDFormationController | None = None
        self._scene = None

    def controller(self) -> PDFormationController:
        scenario = self.env.scenario
        if scenario is None:
            raise ValueError("the env has no scene yet: call env.reset() before the policy")
        if self._scene is not scenario:
            # acceleration actions are clipped per component by the env; saturating the norm at the
            # action bound first keeps the command's direction (clipping alone deadlocks billiard)
            bound = None
            if self.env.action_type == "acceleration":
                bound = self.env.options.accel_bound or self.env.shield_config.a_max
            self._controller = scenario_policy(scenario, max_accel=bound, **self.gains)
            self._scene = scenario
        return self._controller

    def __call__(self, observations: dict) -> dict:
        states = self.env.state()
        u = self.controller()(states)  # (N, 2) Cartesian acceleration
        if self.env.action_type == "unicycle":
            from shields import feedback_linearize

            u = feedback_linearize(states, u, self.env.shield_config)
        index = {a: k for k, a in enumerate(self.env.possible_agents)}
        return {a: u[index[a]] for a in observations}


def make_policy(name: str | os.PathLike, env, **kwargs) -> Callable[[dict], dict]:
    """A policy ``observations -> actions`` for a safe_swarm parallel env (or a wrapper of one).

    ``"pd"``: the paper's PD formation controller (``PDPolicy``; kwargs gain, anchor_gain, damping);
    ``"zero"``: zero actions; ``"random"``: uniform in the action space from ``rng`` (kwarg, a
    np.random.Generator; default a generator seeded with 0, never the global one); ``"learned"``:
    the shipped PPO checkpoint (``agents.learned.SwarmPolicy``: billiard, antipodal and random with
    4-16 robots, line 5, circle 6; other scenes are a ``ValueError`` saying so); any other string
    or a ``Path``: a saved stable-baselines3 model file (``agents.learned``; kwargs algo, device).
    Loading a model file runs code from it (pickle): load only files you trust.
    """
    if name == "learned" or isinstance(name, os.PathLike) or (isinstance(name, str) and name not in POLICIES):
        if isinstance(name, str) and name != "learned" and not name.endswith(".zip") and os.sep not in name:
            raise ValueError(f"unknown policy {name!r}; choose one of {POLICIES} or pass a model file path")
        from .learned import make_learned_policy  # imports stable-baselines3 only when asked for

        return make_learned_policy(name, env, **kwargs)
    if name == "pd":
        return PDPolicy(env, **kwargs)
    if name == "zero":
        if kwargs:
            raise ValueError(f"policy 'zero' takes no options, got {sorted(kwargs)}")
        return lambda observations: {a: np.zeros(env.action_space(a).shape) for a in observations}
    if name == "random":
        rng = kwargs.pop("rng", None)
        if kwargs:
            raise ValueError(f"policy 'random' takes only rng, got {sorted(kwargs)}")
        rng = rng if rng is not None else np.random.default_rng(0)

        def random_policy(observations: dict) -> dict:
            return {
                a: rng.uniform(env.action_space(a).low, env.action_space(a).high).astype(np.float64)
                for a in observations
            }

        return random_policy
    raise ValueError(f"unknown policy {name!r}; choose one of {POLICIES}")
