"""The PettingZoo parallel env: API conformance, determinism, the PD episodes, bad actions and options."""

from dataclasses import replace

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test, render_test

import safe_swarm_env
from agents import make_policy, scenario_policy
from evaluation.rollout import rollout
from safe_swarm_env import safe_swarm_v0
from safe_swarm_env.scenarios import SCENARIOS, make_scenario
from shields import DISTANCE_TOLERANCE, ShieldConfig, wrap_angle


def run_episode(env, policy, seed):
    """Whole episode; returns (steps, reached, total cost, min distance, trajectory of states)."""
    observations, _ = env.reset(seed=seed)
    steps, cost, dmin, reached, states = 0, 0.0, np.inf, False, [env.state()]
    while env.agents:
        observations, _, terminations, _, infos = env.step(policy(observations))
        steps += 1
        cost += sum(i["cost"] for i in infos.values())
        dmin = min(dmin, min(i["min_distance"] for i in infos.values()))
        reached = all(terminations.values())
        states.append(env.state())
    return steps, reached, cost, dmin, np.array(states)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_parallel_api(scenario):
    parallel_api_test(safe_swarm_env.parallel_env(scenario=scenario, max_steps=60), num_cycles=80)


def test_parallel_api_variants():
    for options in ({"shield": "none"}, {"action_type": "unicycle"}, {"disturbance": "bounded"}, {"shield": "fl_qp2"}):
        parallel_api_test(safe_swarm_env.parallel_env(scenario="antipodal", n_agents=4, **options), num_cycles=40)


def test_parallel_seed():
    parallel_seed_test(lambda: safe_swarm_env.parallel_env(scenario="random", disturbance="bounded"), num_cycles=40)


def test_render_through_aec_view():
    render_test(lambda render_mode=None: safe_swarm_env.env(scenario="billiard", render_mode=render_mode))


def test_versioned_module_and_metadata():
    env = safe_swarm_v0.parallel_env()
    assert env.metadata["name"] == "safe_swarm_v0" and env.metadata["is_parallelizable"]
    assert set(env.metadata["render_modes"]) == {"human", "rgb_array"} and env.metadata["render_fps"] > 0
    aec = safe_swarm_v0.env()
    aec.reset(seed=0)
    assert aec.agent_selection == "robot_0"
    assert safe_swarm_v0.raw_env().unwrapped.__class__ is type(env)


def test_rgb_frame():
    env = safe_swarm_env.parallel_env(render_mode="rgb_array")
    env.reset(seed=0)
    env.step({a: np.zeros(2) for a in env.agents})
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 0  # something is drawn
    env.close()


def test_state_and_state_space():
    env = safe_swarm_env.parallel_env(scenario="antipodal", n_agents=5)
    env.reset(seed=3)
    state = env.state()
    assert state.shape == (5, 4) == env.state_space.shape
    assert env.state_space.contains(state)
    state[0, 0] += 10.0  # a copy: the env is untouched
    assert env.state()[0, 0] != state[0, 0]


def test_observation_layout():
    env = safe_swarm_env.parallel_env(scenario="billiard")
    obs, _ = env.reset(seed=0)
    state = env.state()
    assert env.obs_dim == 67 and obs["robot_0"].shape == (67,)
    for k, agent in enumerate(env.agents):
        x, y, v, phi = state[k]
        np.testing.assert_allclose(
            obs[agent][:7], [x, y, v * np.cos(phi), v * np.sin(phi), v, np.cos(phi), np.sin(phi)], atol=1e-6
        )
    # PD (15) from the formation slots and the anchor block equals the reference controller
    scenario = env.scenario
    pd = scenario_policy(scenario, gain=1.0, anchor_gain=1.0, damping=0.0)
    env.reset(seed=0, options={"states": state + np.array([0.1, -0.2, 0.3, 0.4])})
    obs = env.step({a: np.zeros(2) for a in env.agents})[0]
    state = env.state()
    n = env.n
    for k, agent in enumerate(env.agents):
        block = obs[agent][10 : 10 + 5 * (n - 1)].reshape(n - 1, 5)
        u = block[:, 0:2].sum(0) + block[:, 2:4].sum(0)
        if obs[agent][9]:
            u += obs[agent][7:9] - obs[agent][2:4]
        np.testing.assert_allclose(u, pd(state)[k], atol=1e-5)
    # nearest robot slot is the closest robot, relative position other - self
    d = np.hypot(*(state[None, :, :2] - state[:, None, :2]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    first = obs["robot_0"][35:37]
    np.testing.assert_allclose(first, state[np.argmin(d[0]), :2] - state[0, :2], atol=1e-6)


def test_same_seed_bit_identical():
    def trajectory(seed):
        env = safe_swarm_env.parallel_env(scenario="random", disturbance="bounded", max_steps=150)
        policy = make_policy("random", env, rng=np.random.default_rng(seed))
        observations, _ = env.reset(seed=seed)
        out = []
        while env.agents:
            observations, rewards, _, _, _ = env.step(policy(observations))
            out.append((np.stack(list(observations.values())), rewards["robot_0"], env.state()))
        return out

    a, b, c = trajectory(7), trajectory(7), trajectory(8)
    assert len(a) == len(b) == 150
    for (oa, ra, sa), (ob, rb, sb) in zip(a, b, strict=True):
        assert np.array_equal(oa, ob) and ra == rb and np.array_equal(sa, sb)
    assert not np.array_equal(a[-1][2], c[-1][2])


def test_reset_without_seed_continues_the_generator():
    env = safe_swarm_env.parallel_env(scenario="random")
    env.reset(seed=1)
    first = env.state()
    env.reset()
    assert not np.array_equal(first, env.state())
    env.reset(seed=1)
    assert np.array_equal(first, env.state())


def test_env_matches_reference_rollout_bit_for_bit():
    """One implementation: the env's step is rollout()'s loop (saturated, clipped PD nominal, shield, dynamics)."""
    env = safe_swarm_env.parallel_env(scenario="billiard", max_steps=200)
    _, _, _, _, states = run_episode(env, make_policy("pd", env), seed=5)
    scenario = make_scenario("billiard", np.random.default_rng(5))
    start = scenario.states.copy()
    start[:, 3] = wrap_angle(start[:, 3])
    a_max = ShieldConfig().a_max
    pd = scenario_policy(scenario, max_accel=a_max)
    traj = rollout(replace(scenario, states=start), lambda s: np.clip(pd(s), -a_max, a_max), ShieldConfig(), steps=200)
    assert np.array_equal(states, traj.states)


@pytest.mark.parametrize(
    ("scenario", "n_agents", "seed"), [("billiard", None, 0), ("antipodal", 6, 0), ("random", 6, 2)]
)
def test_pd_cascaded_reaches_formation_safely(scenario, n_agents, seed):
    env = safe_swarm_env.parallel_env(scenario=scenario, n_agents=n_agents, shield="cascaded", max_steps=3000)
    steps, reached, cost, dmin, states = run_episode(env, make_policy("pd", env), seed)
    assert reached, f"{scenario}: formation not reached in {steps} steps"
    assert cost == 0.0
    assert dmin >= env.shield_config.safe_distance - DISTANCE_TOLERANCE
    goals = env.scenario.goals
    assert np.max(np.hypot(*(states[-1, :, :2] - goals).T)) < 0.2


def test_unshielded_billiard_costs():
    """The cost can fire: the same PD loop without the shield violates D_s or an obstacle."""
    env = safe_swarm_env.parallel_env(scenario="billiard", shield="none", max_steps=1500)
    _, _, cost, _, _ = run_episode(env, make_policy("pd", env), seed=0)
    assert cost > 0


def test_cost_on_overlap():
    env = safe_swarm_env.parallel_env(scenario="two_robots")
    _, infos = env.reset(seed=0)  # Fig. 2 starts 0.2 m apart with D_s = 0.6 m
    assert env.shield_config.safe_distance == 0.6
    assert infos["robot_0"]["cost"] == 1.0 and infos["robot_1"]["cost"] == 1.0
    env = safe_swarm_env.parallel_env(scenario="two_robots", safe_distance=0.1)
    _, infos = env.reset(seed=0)
    assert infos["robot_0"]["cost"] == 0.0


def test_info_keys_and_actions_recorded():
    env = safe_swarm_env.parallel_env(scenario="billiard")
    env.reset(seed=0)
    big = {a: np.array([5.0, -5.0]) for a in env.agents}
    _, _, _, _, infos = env.step(big)
    keys = {
        "cost",
        "min_distance",
        "min_barrier",
        "shield_intervention",
        "shield_fallback",
        "nominal_action",
        "applied_action",
    }
    for info in infos.values():
        assert keys <= set(info)
        np.testing.assert_array_equal(info["nominal_action"], [1.0, -1.0])  # clipped to the action space
        assert abs(info["applied_action"][0]) <= env.shield_config.a_max + 1e-9
        assert abs(info["applied_action"][1]) <= env.shield_config.omega_max + 1e-9


def test_unicycle_actions_and_lag():
    env = safe_swarm_env.parallel_env(scenario="antipodal", n_agents=4, action_type="unicycle", disturbance="lag")
    env.reset(seed=0)
    space = env.action_space("robot_0")
    np.testing.assert_allclose(space.high, [1.0, 2 * np.pi], rtol=1e-6)
    _, _, _, _, infos = env.step({a: np.array([1.0, 0.0]) for a in env.agents})
    keep = np.exp(-env.dt / env.options.lag_time)
    # the lag starts from rest: the first applied input is (1 - keep) of the shielded command
    assert infos["robot_0"]["applied_action"][0] == pytest.approx(1.0 - keep)


def test_bounded_disturbance_moves_robots_at_rest():
    env = safe_swarm_env.parallel_env(scenario="antipodal", n_agents=4, shield="none", disturbance="bounded")
    env.reset(seed=0)
    before = env.state()
    env.step({a: np.zeros(2) for a in env.agents})
    moved = np.abs(env.state()[:, :2] - before[:, :2]).max()
    assert 0 < moved <= 0.05 * env.dt + 1e-12


def test_truncation_at_max_steps():
    env = safe_swarm_env.parallel_env(scenario="line", max_steps=3)
    env.reset(seed=0)
    for _ in range(3):
        _, _, terminations, truncations, _ = env.step({a: np.zeros(2) for a in env.agents})
    assert all(truncations.values()) and not any(terminations.values()) and env.agents == []
    with pytest.raises(RuntimeError):
        env.step({})


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.array([np.nan, 0.0]), "robot_2"),
        (np.array([np.inf, 0.0]), "robot_2"),
        (np.zeros(3), "robot_2.*shape"),
        (np.zeros((2, 1)), "robot_2.*shape"),
        ("fast", "robot_2"),
        (None, "robot_2"),
    ],
)
def test_bad_action_names_the_agent(action, message):
    env = safe_swarm_env.parallel_env()
    env.reset(seed=0)
    actions = {a: np.zeros(2) for a in env.agents}
    actions["robot_2"] = action
    with pytest.raises(ValueError, match=message):
        env.step(actions)


def test_missing_or_unknown_agent():
    env = safe_swarm_env.parallel_env()
    env.reset(seed=0)
    actions = {a: np.zeros(2) for a in env.agents}
    del actions["robot_4"]
    with pytest.raises(ValueError, match="robot_4"):
        env.step(actions)
    actions.update(robot_4=np.zeros(2), robot_9=np.zeros(2))
    with pytest.raises(ValueError, match="robot_9"):
        env.step(actions)
    with pytest.raises(ValueError, match="dict"):
        env.step([np.zeros(2)] * 6)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"scenario": "biliard"}, r"biliard' \(did you mean 'billiard'\?\)"),
        ({"shield": "qp"}, "shield"),
        ({"action_type": "torque"}, "action_type"),
        ({"disturbance": "wind"}, "disturbance"),
        ({"disturbance_bound": -1.0}, "disturbance_bound"),
        ({"disturbance_bound": (1.0, 2.0)}, "disturbance_bound"),
        ({"max_steps": 0}, "max_steps"),
        ({"k_robots": -1}, "k_robots"),
        ({"lag_time": 0.0}, "lag_time"),
        ({"accel_bound": float("nan")}, "accel_bound"),
        ({"goal_tolerance": -0.1}, "goal_tolerance"),
        ({"n_agents": 0, "scenario": "antipodal"}, "n_agents"),
        ({"scenario": "billiard", "n_agents": 4}, "n_agents"),
        ({"headway": -1.0}, "headway"),
        ({"mode": "fl_qp2"}, "mode"),
        ({"shield_config": {"headway": 1.0}}, "shield_config"),
        ({"render_mode": "ascii"}, "render_mode"),
    ],
)
def test_bad_option_is_a_value_error_naming_it(options, message):
    with pytest.raises(ValueError, match=message):
        safe_swarm_env.parallel_env(**options)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"sheild": "cascaded"}, r"unexpected keyword argument 'sheild'. Did you mean 'shield'\?"),
        ({"max_cycle": 10}, r"unexpected keyword argument 'max_cycle'. Did you mean 'max_cycles'\?"),
        ({"frameskip": 4}, "unexpected keyword argument 'frameskip'"),
    ],
)
def test_unknown_option_is_a_type_error_with_did_you_mean(options, message):
    """Python's convention for an unexpected keyword, which wrappers (TorchRL's GymEnv) probe for."""
    with pytest.raises(TypeError, match=message):
        safe_swarm_env.parallel_env(**options)


def test_max_cycles_is_the_option_and_max_steps_its_alias():
    assert safe_swarm_env.parallel_env(max_cycles=7).options.max_cycles == 7
    assert safe_swarm_env.parallel_env(max_steps=7).options.max_cycles == 7
    with pytest.raises(ValueError, match="alias"):
        safe_swarm_env.parallel_env(max_cycles=7, max_steps=8)


def test_shield_config_overrides():
    env = safe_swarm_env.parallel_env(headway=1.2, a_max=2.0, shield="fl_qp2")
    assert env.shield_config.headway == 1.2 and env.shield_config.mode == "fl_qp2"
    np.testing.assert_allclose(env.action_space("robot_0").high, [2.0, 2.0])
    env = safe_swarm_env.parallel_env(shield_config=ShieldConfig(safe_distance=0.4), accel_bound=3.0)
    assert env.shield_config.safe_distance == 0.4
    np.testing.assert_allclose(env.action_space("robot_0").high, [3.0, 3.0])


def test_bad_reset_states():
    env = safe_swarm_env.parallel_env()
    with pytest.raises(ValueError, match="states"):
        env.reset(seed=0, options={"states": np.zeros((5, 4))})


def test_cli_demo_writes_a_gif(tmp_path, capsys):
    import imageio.v3 as iio

    from evaluation.cli import main

    out = tmp_path / "demo.gif"
    argv = ["demo", "--scenario", "antipodal", "--n-agents", "3", "--max-steps", "20", "--every", "5"]
    assert main([*argv, "--out", str(out)]) == 0
    frames = iio.imread(out, index=None)
    assert frames.shape[0] == 5 and frames.shape[-1] == 3  # the start and every 5th of 20 steps
    assert "formation reached" in capsys.readouterr().out
    assert main([*argv, "--out", str(tmp_path / "demo.avi")]) == 2
    assert main([*argv, "--policy", "ppo", "--out", str(out)]) == 2
