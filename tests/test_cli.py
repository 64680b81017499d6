"""The ``safe-swarm`` command line and the demo frames a newcomer sees first."""

import numpy as np
import pytest

import safe_swarm_env
from agents.policies import POLICIES
from evaluation import cli
from safe_swarm_env.extras import EXTRAS, missing_extra
from safe_swarm_env.scenarios import SCENARIOS


def test_help_lists_every_policy_and_scenario(capsys):
    with pytest.raises(SystemExit):
        cli.main(["demo", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for name in (*POLICIES, *SCENARIOS):
        assert name in text


def test_misspelt_scenario_gets_a_did_you_mean(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["demo", "--scenario", "biliard"])
    assert exit_info.value.code == 2
    assert "did you mean 'billiard'?" in capsys.readouterr().err


def test_missing_extra_names_the_extra(monkeypatch, capsys):
    def needs_sb3(args):
        raise ModuleNotFoundError("No module named 'stable_baselines3'", name="stable_baselines3")

    monkeypatch.setattr(cli, "_cmd_demo", needs_sb3)
    parser_args = ["demo", "--policy", "learned"]
    with pytest.raises(SystemExit, match=r"pip install -e '\.\[train\]'"):
        cli.main(parser_args)
    assert missing_extra(ModuleNotFoundError(name="numpy_missing")) is None  # not an extra: the error stays
    assert set(EXTRAS.values()) <= {"train", "rllib", "torchrl", "benchmarl"}


def test_demo_writes_under_outputs_by_default(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["demo", "--scenario", "line", "--max-steps", "6", "--every", "3"]) == 0
    assert (tmp_path / "outputs" / "demo.gif").stat().st_size > 0
    assert "3 frames" in capsys.readouterr().out


def test_rendered_axes_keep_every_robot_in_view():
    env = safe_swarm_env.parallel_env(render_mode="rgb_array", scenario="line", shield="none", max_cycles=300)
    env.reset(seed=0)
    assert env.render().shape == (400, 640, 3)
    renderer = env._renderer
    assert len(renderer.line_h.get_xdata()) == 1  # frame 0 already shows the reset's barrier
    inside = []
    while env.agents:
        env.step({a: np.array([0.0, -1.0]) for a in env.agents})  # everyone drives off the bottom
        if env.steps % 30 == 0:
            env.render()
            (x0, x1), (y0, y1) = renderer.ax.get_xlim(), renderer.ax.get_ylim()
            p = env.state()[:, :2]
            inside.append(bool(np.all((p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1))))
    assert env.state()[:, 1].min() < -4.0 and all(inside)


def test_extras_table_matches_pyproject():
    """Each module the missing-extra message names is declared in the extra it names (one truth: pyproject)."""
    tomllib = pytest.importorskip("tomllib")
    from pathlib import Path

    extras = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]

    def packages(extra: str, seen=()) -> set[str]:
        names = set()
        for requirement in extras[extra]:
            name = requirement.split("[")[0].split(">")[0].split("<")[0].split("=")[0].strip().lower()
            if name == "safe-swarm":  # a nested extra: safe-swarm[train,...]
                for inner in requirement.split("[")[1].rstrip("]").split(","):
                    if inner not in seen:
                        names |= packages(inner.strip(), (*seen, extra))
            else:
                names.add(name.replace("-", "_"))
        return names

    for module, extra in EXTRAS.items():
        assert module in packages(extra), (module, extra)
