"""The layers' workspaces: rows written into arrays kept from call to call give the answers fresh arrays give."""

import numpy as np
import pytest

from safe_swarm_env import dynamics
from safe_swarm_env.scenarios import make_scenario
from shields import CascadedCBFShield, ShieldConfig
from shields.workspace import Workspace


def test_take_reuses_an_array_until_it_is_too_short_or_of_another_kind():
    work = Workspace()
    first = work.take("a", (10, 2))
    first[:] = 7.0
    again = work.take("a", (6, 2))
    assert again.shape == (6, 2) and np.shares_memory(first, again)
    assert not np.shares_memory(work.take("b", (6, 2)), again)  # another name, another array
    grown = work.take("a", (1000, 2))
    assert grown.shape == (1000, 2) and not np.shares_memory(grown, first)
    assert work.take("a", (1000, 2)).base is grown.base  # it grew once, with room to spare
    assert work.take("a", (5,)).shape == (5,)  # another trailing shape: a new array
    assert work.take("a", (5,), dtype=np.int32).dtype == np.int32


def _swarm(n, seed):
    scene = make_scenario("random", np.random.default_rng(seed), n_agents=n)
    states = scene.states.copy()
    rng = np.random.default_rng(seed + 100)
    states[:, 2] = rng.uniform(-0.5, 1.0, n)
    return states, rng.normal(size=(n, 2)) * 3.0


@pytest.mark.parametrize(
    ("mode", "qp1_bounds"),
    [("cascaded", "reachable"), ("cascaded", "none"), ("cascaded", "scaled"), ("fl_qp2", "reachable"),
     ("decentralized", "reachable")],
)  # fmt: skip
def test_a_shield_reusing_its_workspace_answers_as_a_fresh_one(mode, qp1_bounds):
    """One shield called on swarms of 40, 90 and 40 robots again (its arrays grow, then serve a smaller swarm),
    three closed-loop steps each, against a fresh shield per call: the same inputs and statuses, bit for bit, on
    calls where the shield acts (it changes some robot's input beyond the box's clipping)."""
    config = ShieldConfig(mode=mode, qp1_bounds=qp1_bounds, warm_start=False)
    shield = CascadedCBFShield(config)
    for n, seed in ((40, 1), (90, 2), (40, 3), (90, 4)):
        states, command = _swarm(n, seed)
        acted = False
        for _ in range(3):
            u, info = shield.filter(states, command)
            fresh, fresh_info = CascadedCBFShield(config).filter(states, command)
            np.testing.assert_array_equal(u, fresh)
            assert (info["qp1_status"], info["qp2_status"]) == (fresh_info["qp1_status"], fresh_info["qp2_status"])
            acted = acted or float(info["intervention"].max()) > 1e-3
            states = dynamics.step(states, u, config.dt)
        assert acted
