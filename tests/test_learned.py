"""Learned policies: the observation-only prior, the make_policy contract, shipped and legacy models, bad models."""

import numpy as np
import pytest

import safe_swarm_env
from agents import make_policy

pytest.importorskip("stable_baselines3")

from agents.learned import (
    LEGACY_CHECKPOINT,
    META_KEY,
    PriorPolicy,
    pass_right,
    pd_from_observation,
    shipped_checkpoint,
)


def _batch(observations: dict) -> np.ndarray:
    return np.stack(list(observations.values()))


@pytest.mark.parametrize("scenario", ["billiard", "circle", "random", "antipodal"])
def test_pd_from_observation_is_the_pd_controller(scenario):
    env = safe_swarm_env.parallel_env(scenario=scenario)
    observations, _ = env.reset(seed=4)
    pd = make_policy("pd", env)
    for _ in range(30):  # moving robots, so the rate and damping terms count
        observations, *_ = env.step(pd(observations))
    from agents.formation import scenario_policy

    reference = scenario_policy(env.scenario)(env.state())  # the unsaturated (15) the prior rebuilds
    np.testing.assert_allclose(pd_from_observation(_batch(observations), env.n), reference, atol=1e-5)


def test_pass_right_veers_both_robots_right_and_vanishes_in_formation():
    env = safe_swarm_env.parallel_env(scenario="billiard")
    observations, _ = env.reset(seed=0)
    obs = _batch(observations)[:2].astype(np.float64)
    start = 10 + 5 * (env.n - 1)
    robots = obs[:, start : start + 5 * env.options.k_robots].reshape(2, -1, 5)
    robots[:] = 0.0
    robots[0, 0] = [0.4, 0.0, 0.0, 0.0, 1.0]  # robot A sees B 0.4 m ahead in +x
    robots[1, 0] = [-0.4, 0.0, 0.0, 0.0, 1.0]  # and B sees A in -x
    obs[:, start : start + 5 * env.options.k_robots] = robots.reshape(2, -1)
    push = pass_right(obs, np.array([[1.0, 0.0], [-1.0, 0.0]]), env.n, env.options.k_robots)
    assert push[0, 1] < 0 < push[1, 1]  # A (heading +x) veers to -y, B (heading -x) to +y: both to their right
    np.testing.assert_allclose(push[:, 0], 0.0, atol=1e-12)
    robots[:, 0, 0] *= 1.5  # 0.6 m apart, the rack spacing: no push
    obs[:, start : start + 5 * env.options.k_robots] = robots.reshape(2, -1)
    assert not pass_right(obs, np.array([[1.0, 0.0], [-1.0, 0.0]]), env.n, env.options.k_robots).any()


def _check_contract(policy, env, observations, bounded: bool):
    actions = policy(observations)
    assert list(actions) == list(observations)
    for agent, action in actions.items():
        assert np.shape(action) == (2,) and np.isfinite(action).all()
        if bounded:
            assert env.action_space(agent).contains(np.asarray(action, dtype=np.float32))
    env.step(actions)


@pytest.mark.parametrize("name", ["pd", "learned", "path", "legacy"])
def test_make_policy_contract(name):
    env = safe_swarm_env.parallel_env()
    observations, _ = env.reset(seed=0)
    paths = {"path": shipped_checkpoint(), "legacy": shipped_checkpoint().with_name(LEGACY_CHECKPOINT)}
    policy = make_policy(str(paths[name]) if name in paths else name, env)
    first = policy(observations)
    np.testing.assert_array_equal(_batch(first), _batch(policy(observations)))  # deterministic
    _check_contract(policy, env, observations, bounded=True)


def test_legacy_checkpoint_is_small_and_a_residual_on_the_prior():
    # the earlier billiard-only model (observation (67,)) still ships and loads by path
    path = shipped_checkpoint().with_name(LEGACY_CHECKPOINT)
    assert path.is_file() and path.stat().st_size < 1_000_000
    env = safe_swarm_env.parallel_env()
    policy = make_policy(path, env)
    assert getattr(policy.model, META_KEY)["prior"] == "pd_pass_right"
    observations, _ = env.reset(seed=3)
    prior = _batch(PriorPolicy(env)(observations))
    learned = _batch(policy(observations))
    assert np.abs(learned - prior).max() <= policy.residual_scale + 1e-9  # residual bounded by its scale


def test_learned_policy_reaches_the_formation_safely():
    env = safe_swarm_env.parallel_env(shield="cascaded")
    policy = make_policy("learned", env)
    observations, _ = env.reset(seed=0)  # evaluation seed 0; the learned policy reaches the rack there
    cost, reached = 0.0, False
    while env.agents:
        observations, _, terminations, _, infos = env.step(policy(observations))
        cost += sum(i["cost"] for i in infos.values())
        reached = reached or all(terminations.values())
    assert reached and cost == 0.0


def test_bad_names_and_paths(tmp_path):
    env = safe_swarm_env.parallel_env()
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("pdd", env)
    with pytest.raises(ValueError, match="does not exist"):
        make_policy(str(tmp_path / "missing.zip"), env)
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="not a stable-baselines3 model"):
        make_policy(junk, env)


def _untrained_model(path, **env_options):
    from stable_baselines3 import PPO

    from train.vec_env import ResidualVecEnv

    vec = ResidualVecEnv(1, **env_options)
    PPO("MlpPolicy", vec, n_steps=8, batch_size=8, device="cpu").save(path)
    return path


def test_model_for_other_spaces_is_refused(tmp_path):
    circle = _untrained_model(tmp_path / "circle.zip", scenario="circle", n_agents=4)
    with pytest.raises(ValueError, match="observation space"):
        make_policy(circle, safe_swarm_env.parallel_env())
    billiard = _untrained_model(tmp_path / "billiard.zip")
    with pytest.raises(ValueError, match="action space"):
        make_policy(billiard, safe_swarm_env.parallel_env(accel_bound=0.5))
    make_policy(billiard, safe_swarm_env.parallel_env())  # the matching env loads it


def test_a_model_without_metadata_acts_directly(tmp_path):
    path = _untrained_model(tmp_path / "plain.zip", prior="none")
    env = safe_swarm_env.parallel_env()
    observations, _ = env.reset(seed=0)
    policy = make_policy(path, env)
    assert policy.prior == "none"
    raw, _ = policy.model.predict(_batch(observations), deterministic=True)
    np.testing.assert_allclose(_batch(policy(observations)), np.clip(raw, -1, 1))


def test_residual_is_gated_off_in_formation():
    from agents.learned import residual_command, residual_gate

    env = safe_swarm_env.parallel_env()
    env.reset(seed=0)
    goals = np.column_stack([env.scenario.goals, np.zeros((env.n, 2))])
    observations, _ = env.reset(seed=0, options={"states": goals})
    at_goal = _batch(observations)
    assert not residual_gate(at_goal, env.n).any()
    meta = {"prior": "pd_pass_right", "residual_scale": 1.0, "gate": True}
    actions = np.ones((env.n, 2))  # the largest residual cannot move the rest point
    np.testing.assert_allclose(
        residual_command(at_goal, actions, env.n, env.options.k_robots, meta), _batch(PriorPolicy(env)(observations))
    )
    observations, _ = env.reset(seed=0)  # the start column, metres from the rack: fully on
    np.testing.assert_array_equal(residual_gate(_batch(observations), env.n), 1.0)
