"""Every Python snippet in the README runs as written."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SNIPPETS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_has_the_three_ways_in():
    text = "\n".join(SNIPPETS)
    for needle in ("parallel_env(", 'gym.make("SafeSwarm-v0"', "CascadedCBFShield(", "ShieldWrapper("):
        assert needle in text


def test_readme_has_one_snippet_per_rl_library():
    assert "## Use it from your RL library" in README.read_text()
    text = "\n".join(SNIPPETS)
    for needle in (
        'pettingzoo.make("parallel"',
        'gym.make_vec("SafeSwarm-v0"',
        "safety_env(",
        "normalize_obs_v0(",
        "PettingZooWrapper(",
        'GymEnv("SafeSwarm-v0"',
        "SafeSwarmTask.",
        "PPO(",
    ):
        assert needle in text, needle
    for snippet in SNIPPETS:  # each shows that it worked
        assert "print(" in snippet, snippet[:80]


@pytest.mark.parametrize("index", range(len(SNIPPETS)))
def test_readme_snippet_runs(index):
    exec(compile(SNIPPETS[index], f"README snippet {index}", "exec"), {"__name__": "__readme__"})


def test_examples_write_untracked_files_by_default():
    """The README's first command leaves a fresh clone clean: each example's default output folder is
    one git ignores, so running it never rewrites the figures committed in docs/."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    scripts = sorted((ROOT / "examples").glob("*.py"))
    assert scripts
    for script in scripts:
        defaults = re.findall(r'"--out",\s*type=Path,\s*default=Path\("([^"]+)"\)', script.read_text())
        assert defaults, f"{script.name}: no --out default found"
        for folder in defaults:
            probe = f"{folder}/{script.stem}.png"
            ignored = subprocess.run(["git", "check-ignore", "-q", probe], cwd=ROOT, check=False).returncode == 0
            assert ignored, f"{script.name} writes to {folder}/ by default, which git tracks"
