"""Bad input gets a ValueError naming the argument; valid input at the edge of the documented domain stays finite.

The domain (README "Bad input"): |entry| <= MAX_MAGNITUDE for states, commands and obstacles, positive
ShieldConfig numbers in [1 / MAX_MAGNITUDE, MAX_MAGNITUDE], alpha_exponent <= MAX_ALPHA_EXPONENT.
"""

import warnings

import numpy as np
import pytest

import safe_swarm_env
from shields import CascadedCBFShield, DeadlockResolver, ShieldConfig
from shields.config import MAX_ALPHA_EXPONENT, MAX_MAGNITUDE

M = MAX_MAGNITUDE
MODES = ("cascaded", "fl_qp2", "decentralized")
TWO = np.array([[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])


def _quiet_filter(shield, *args):
    """shield.filter(*args) with every warning turned into an error: nothing may leak into the caller."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return shield.filter(*args)


# --- the domain: out of it a named ValueError, at its edge finite answers ----------------------


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(
    "states",
    [
        [[0, 0, 2e154, 0], [1, 0, 0, 0]],  # decentralized used to return NaN
        [[0, 0, 1e200, 0], [1, 0, -1e200, 0]],
        [[1e155, 0, 0, 0], [1, 0, 0, 0]],
        np.full((2, 4), 1e308),  # the old finite-sum check overflowed with a RuntimeWarning
    ],
)
def test_states_beyond_the_domain_are_a_named_value_error_without_warnings(mode, states):
    with pytest.raises(ValueError, match="states has entries beyond the shield's domain"):
        _quiet_filter(CascadedCBFShield(ShieldConfig(mode=mode)), states, np.zeros((2, 2)))


@pytest.mark.parametrize(
    ("argument", "u_nominal", "obstacles"),
    [
        ("u_nominal", [[1e10, 0], [0, 0]], None),
        ("obstacles", [[0, 0], [0, 0]], [[0, 5, 1e300]]),
        ("obstacles", [[0, 0], [0, 0]], [[-1e12, 5, 0.1]]),
    ],
)
def test_commands_and_obstacles_beyond_the_domain_are_named(argument, u_nominal, obstacles):
    with pytest.raises(ValueError, match=f"{argument} has entries beyond"):
        _quiet_filter(CascadedCBFShield(), TWO, u_nominal, obstacles)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(
    ("states", "u_nominal", "obstacles"),
    [
        ([[0, 0, MAX_MAGNITUDE, 0], [1, 0, 0, 0]], [[0, 0], [0, 0]], None),
        ([[0, 0, MAX_MAGNITUDE, 0], [1, 0, -MAX_MAGNITUDE, 0]], [[MAX_MAGNITUDE, -MAX_MAGNITUDE], [0, 0]], None),
        ([[M, -M, 1, M], [-M, M, -1, 0]], [[1, 0], [0, 1]], None),  # far corners, a huge heading
        ([[0, 0, 0.5, 0], [0, 0, -0.5, 1]], [[MAX_MAGNITUDE, 0], [0, 0]], [[0, 0, MAX_MAGNITUDE]]),  # coincident
        ([[0, 0, 0.5, 0]], [[2.0, 0.0]], [[0.45, 0.0, 0.1]]),  # a single robot next to an obstacle
        ([[0, 0, MAX_MAGNITUDE, 0]], [[MAX_MAGNITUDE, 0.0]], [[1.0, 0.0, 0.1]]),
    ],
)
def test_the_edge_of_the_domain_gives_finite_inputs_and_no_warnings(mode, states, u_nominal, obstacles):
    shield = CascadedCBFShield(ShieldConfig(mode=mode))
    u, info = _quiet_filter(shield, states, u_nominal, obstacles)
    assert np.isfinite(u).all() and np.isfinite(info["u_fl"]).all()
    box = np.array([shield.config.a_max, shield.config.omega_max])
    assert (np.abs(u) <= box * (1 + 1e-9)).all()


@pytest.mark.parametrize(
    "field",
    ["headway", "a_max", "omega_max", "alpha", "communication_radius", "relax_penalty", "safe_distance", "dt"],
)
@pytest.mark.parametrize("mode", MODES)
def test_config_numbers_at_the_edge_of_their_domain_give_finite_inputs(field, mode):
    rng = np.random.default_rng(7)
    wide = {"communication_radius": M} if mode == "decentralized" and field != "communication_radius" else {}
    ran = 0
    for value in (1 / MAX_MAGNITUDE, MAX_MAGNITUDE):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # condition (13) may fail: not what this test is about
                config = ShieldConfig(mode=mode, alpha_exponent=MAX_ALPHA_EXPONENT, **wide, **{field: value})
        except ValueError as err:  # a decentralized radius too short to keep pairs safe is rejected: fine
            if mode != "decentralized" or "communication_radius" not in str(err):
                raise
            continue
        ran += 1
        shield = CascadedCBFShield(config)
        for _ in range(3):
            states = np.column_stack((rng.uniform(-1, 1, (3, 2)), rng.uniform(-2, 2, 3), rng.uniform(-4, 4, 3)))
            u, _ = _quiet_filter(shield, states, rng.uniform(-3, 3, (3, 2)), [[0.0, 0.6, 0.2]])
            assert np.isfinite(u).all()
    assert ran  # at least one edge of each field is a valid configuration


def test_the_k_d_tree_path_rejects_an_overflowing_robot_and_handles_the_edge():
    """64 robots and more search neighbours with scipy's k-d tree, which raised its own overflow error."""
    shield = CascadedCBFShield()
    n = shield.config.dense_below
    states = np.zeros((n, 4))
    states[:, 0] = np.arange(n)
    states[0, 0] = 1e155
    with pytest.raises(ValueError, match="states"):
        _quiet_filter(shield, states, np.zeros((n, 2)))
    states[0, 0] = MAX_MAGNITUDE
    u, _ = _quiet_filter(shield, states, np.zeros((n, 2)))
    assert np.isfinite(u).all()


def test_filter_batch_with_the_largest_interaction_radius_of_the_domain():
    """At the domain's largest speeds the radius is huge; the swarms' offsets in the k-d tree stay finite."""
    shield = CascadedCBFShield(ShieldConfig(headway=MAX_MAGNITUDE))
    n = shield.config.dense_below
    states = np.zeros((2, n, 4))
    states[:, :, 0] = np.arange(n)
    states[:, :, 2] = np.where(np.arange(n) % 2, MAX_MAGNITUDE, -MAX_MAGNITUDE)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        u, info = shield.filter_batch(states, np.zeros((2, n, 2)))
    assert np.isfinite(u).all() and info["barrier_swarm"].max() == 1
    with pytest.raises(ValueError, match="states"):
        shield.filter_batch(states * 1e150, np.zeros((2, n, 2)))


# --- arrays that are not real numbers ----------------------------------------------------------

NOT_REAL = {
    "complex": lambda a: np.asarray(a) + 1j,
    "words": lambda a: np.full(np.shape(a), "a"),
    "a word": lambda a: "abcd",
    "None": lambda a: None,
    "objects": lambda a: np.full(np.shape(a), None, dtype=object),
}


@pytest.mark.parametrize("kind", NOT_REAL)
@pytest.mark.parametrize("argument", ["states", "u_nominal", "obstacles"])
def test_filter_names_an_argument_that_is_not_real_numbers(kind, argument):
    args = {"states": TWO, "u_nominal": np.zeros((2, 2)), "obstacles": np.array([[0.0, 3.0, 0.1]])}
    args[argument] = NOT_REAL[kind](args[argument])
    if kind == "None" and argument == "obstacles":
        return  # obstacles=None means no obstacles
    with pytest.raises(ValueError, match=argument), warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's ComplexWarning: the imaginary part was silently dropped
        CascadedCBFShield().filter(**args)


@pytest.mark.parametrize("kind", NOT_REAL)
def test_filter_unicycle_and_filter_batch_name_an_argument_that_is_not_real(kind):
    shield = CascadedCBFShield()
    with pytest.raises(ValueError, match="u_reference"):
        shield.filter_unicycle(TWO, NOT_REAL[kind](np.zeros((2, 2))))
    with pytest.raises(ValueError, match="states"):
        shield.filter_batch(NOT_REAL[kind](TWO[None]), np.zeros((1, 2, 2)))
    with pytest.raises(ValueError, match="u_nominal"):
        shield.filter_batch(TWO[None], NOT_REAL[kind](np.zeros((1, 2, 2))))
    if kind != "None":
        with pytest.raises(ValueError, match="obstacles"):
            shield.filter_batch(TWO[None], np.zeros((1, 2, 2)), NOT_REAL[kind](np.zeros((1, 3))))


def test_ragged_lists_are_named():
    shield = CascadedCBFShield()
    with pytest.raises(ValueError, match="states"):
        shield.filter([[0, 0, 0, 0], [1, 0, 0]], np.zeros((2, 2)))
    with pytest.raises(ValueError, match="u_nominal"):
        shield.filter(TWO, [[0, 0], [0]])
    with pytest.raises(ValueError, match="obstacles"):
        shield.filter(TWO, np.zeros((2, 2)), [[0, 0, 1], [0, 1]])
    with pytest.raises(ValueError, match="states"):
        shield.filter_batch([[[0, 0, 0, 0], [1, 0, 0]]], np.zeros((1, 2, 2)))


def test_integer_boolean_and_object_arrays_of_numbers_are_accepted():
    shield = CascadedCBFShield()
    reference, _ = shield.filter(TWO, np.array([[1.0, 0.0], [0.0, 0.0]]))
    for u_nominal in (np.array([[1, 0], [0, 0]]), np.array([[True, False], [False, False]]), [[1, 0.0], [0, 0]]):
        np.testing.assert_allclose(shield.filter(TWO.astype(int), u_nominal)[0], reference)
    objects = np.array([[1, 0], [0, 0]], dtype=object)
    np.testing.assert_allclose(shield.filter(TWO.astype(object), objects)[0], reference)


# --- ShieldConfig ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("headway", 10**400),  # OverflowError before
        ("alpha", -(10**400)),
        ("headway", 2 * MAX_MAGNITUDE),
        ("alpha", 0.5 / MAX_MAGNITUDE),
        ("relax_penalty", 1e300),
        ("a_max", "1.0"),
        ("dt", None),
        ("H", None),  # TypeError before
        ("H", "ab"),
        ("H", (1, None)),
        ("H", (True, True)),  # accepted before
        ("H", (1.0, 10**400)),
        ("H", (1.0, 2, 3)),
        ("H", np.ones((2, 2))),
        ("H", (1.0, 2 * MAX_MAGNITUDE)),
        ("mode", np.array(["cascaded", "fl_qp2"])),  # numpy's ambiguity error before
        ("mode", np.array(["cascaded"])),
        ("barrier", np.array(["headway", "braking"])),
        ("mode", None),
        ("alpha_exponent", MAX_ALPHA_EXPONENT + 2),
        ("alpha_exponent", 10**400 + 1),
        ("alpha_exponent", 3.0),
    ],
)
def test_config_names_the_field_of_a_bad_value(field, value):
    with pytest.raises(ValueError, match=f"ShieldConfig.{field}"):
        ShieldConfig(**{field: value})


def test_config_accepts_numpy_numbers_and_the_edges_of_the_domain():
    config = ShieldConfig(headway=np.float64(0.8), a_max=np.float32(1.0), H=np.array([1.0, 2.0]))
    assert config.H == (1.0, 2.0) and isinstance(config.H, tuple)
    ShieldConfig(relax_penalty=MAX_MAGNITUDE, communication_radius=MAX_MAGNITUDE, alpha=1 / MAX_MAGNITUDE)


def test_config_keeps_its_own_copy_of_H():
    weights = [1.0, 2.0]
    config = ShieldConfig(H=weights)
    weights[0] = -5.0
    assert config.H == (1.0, 2.0)
    assert hash(config) == hash(ShieldConfig(H=(1.0, 2.0)))  # frozen and hashable, as a config should be


# --- info returns copies -----------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_info_commands_are_copies_of_the_callers_arrays(mode):
    shield = CascadedCBFShield(ShieldConfig(mode=mode))
    u_nominal = np.array([[0.3, 0.0], [0.0, 0.0]])
    _, info = shield.filter(TWO, u_nominal)
    u_nominal[:] = 9.0
    np.testing.assert_array_equal(info["u_nominal"], [[0.3, 0.0], [0.0, 0.0]])
    np.testing.assert_array_equal(info["u_qp1"], [[0.3, 0.0], [0.0, 0.0]])  # QP1 passes it on unchanged here
    u_reference = np.array([[0.3, 0.0], [0.0, 0.0]])
    _, info = shield.filter_unicycle(TWO, u_reference)
    u_reference[:] = 9.0
    np.testing.assert_array_equal(info["u_reference"], [[0.3, 0.0], [0.0, 0.0]])
    batch = u_nominal[None] * 0
    _, info = shield.filter_batch(TWO[None], batch)
    batch[:] = 9.0
    assert not info["u_nominal"].any()


def test_resolver_info_command_is_a_copy():
    u_nominal = np.array([[0.3, 0.0], [0.0, 0.0]])
    _, info = DeadlockResolver(CascadedCBFShield()).filter(TWO, u_nominal)
    u_nominal[:] = 9.0
    np.testing.assert_array_equal(info["u_nominal"], [[0.3, 0.0], [0.0, 0.0]])


# --- DeadlockResolver --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("states", "u_nominal", "argument"),
    [
        (np.zeros((2, 3)), np.zeros((2, 2)), "states"),  # matmul / IndexError before
        (np.zeros(4), np.zeros((1, 2)), "states"),
        (TWO, np.zeros((3, 2)), "u_nominal"),  # broadcast error before
        (TWO, np.zeros((2, 3)), "u_nominal"),
        ("abc", np.zeros((2, 2)), "states"),
        (None, np.zeros((2, 2)), "states"),
        (TWO, None, "u_nominal"),
        (TWO, np.zeros((2, 2)) + 1j, "u_nominal"),
        (TWO, [[np.nan, 0], [0, 0]], "u_nominal"),
        (TWO * 1e200, np.zeros((2, 2)), "states"),
    ],
)
def test_resolver_filter_names_the_bad_argument(states, u_nominal, argument):
    with pytest.raises(ValueError, match=argument):
        DeadlockResolver(CascadedCBFShield()).filter(states, u_nominal)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"stall_speed": "fast"}, "stall_speed"),
        ({"detour_time": None}, "detour_time"),
        ({"stall_time": True}, "stall_time"),
        ({"min_intervention": np.inf}, "min_intervention"),
        ({"turn": "left"}, "turn"),
        ({"turn": None}, "turn"),
        ({"shield": "cascaded"}, "shield"),
    ],
)
def test_resolver_constructor_names_the_bad_parameter(kwargs, match):
    kwargs = {"shield": CascadedCBFShield(), **kwargs}
    with pytest.raises(ValueError, match=match):
        DeadlockResolver(**kwargs)


# --- the envs ----------------------------------------------------------------------------------


@pytest.mark.parametrize("action", [np.array([0.1 + 1j, 0.0]), ["a", "b"], "ab", [None, 0.0]])
def test_env_names_the_agent_of_an_action_that_is_not_real(action):
    env = safe_swarm_env.parallel_env()
    env.reset(seed=0)
    actions = {a: np.zeros(2) for a in env.agents}
    actions["robot_2"] = action
    with pytest.raises(ValueError, match="robot_2"), warnings.catch_warnings():
        warnings.simplefilter("error")
        env.step(actions)


def test_env_accepts_integer_and_float32_actions():
    env = safe_swarm_env.parallel_env()
    env.reset(seed=0)
    env.step({a: np.zeros(2, dtype=int) for a in env.agents})
    env.step({a: np.zeros(2, dtype=np.float32) for a in env.agents})


@pytest.mark.parametrize("states", ["abc", np.zeros((6, 4)) + 1j, [[0, 0, 0]] * 6, np.full((6, 4), 1e12)])
def test_env_reset_names_bad_states(states):
    env = safe_swarm_env.parallel_env()
    with pytest.raises(ValueError, match="states"):
        env.reset(seed=0, options={"states": states})
    venv = safe_swarm_env.vector_env(2)
    venv.set_options({"states": states})
    with pytest.raises(ValueError, match="states"):
        venv.reset()


def test_env_reset_states_are_copied():
    env = safe_swarm_env.parallel_env()
    states = env.reset(seed=0) and env.state()
    given = states.copy()
    env.reset(seed=0, options={"states": given})
    given[:] = 5.0
    np.testing.assert_array_equal(env.state(), states)


@pytest.mark.parametrize("scenario", ["random", "line"])
@pytest.mark.parametrize("n_agents", [True, False, 2.0, "4"])
def test_env_n_agents_must_be_an_integer(scenario, n_agents):
    with pytest.raises(ValueError, match="option n_agents"):  # True was a TypeError from numpy
        safe_swarm_env.parallel_env(scenario=scenario, n_agents=n_agents)


def test_gym_and_vector_views_reject_complex_actions():
    from safe_swarm_env.gym_env import SafeSwarmGymEnv

    env = SafeSwarmGymEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"), warnings.catch_warnings():
        warnings.simplefilter("error")
        env.step(np.zeros(12) + 1j)
    venv = safe_swarm_env.vector_env(2, scenario="random", n_agents=3)
    venv.reset()
    with pytest.raises(ValueError, match="actions"), warnings.catch_warnings():
        warnings.simplefilter("error")
        venv.step(np.zeros((6, 2)) + 1j)
