"""The code base stays ruff-clean (lint and format), as configured in pyproject.toml."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _ruff() -> list[str]:
    exe = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    if exe is None:
        pytest.skip("ruff is not installed (it comes with the [test] extra)")
    return [exe]


@pytest.mark.parametrize("args", [["check", "."], ["format", "--check", "."]])
def test_ruff_clean(args):
    result = subprocess.run([*_ruff(), *args], cwd=ROOT, capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stdout + result.stderr


# the import direction of the house: train, evaluation -> agents -> safe_swarm_env -> shields
UPPER = {
    "safe_swarm_env": ("agents", "train", "evaluation"),
    "shields": ("agents", "train", "evaluation", "safe_swarm_env"),
}


def _imported_modules(path: Path) -> set[str]:
    """Absolute names of every module ``path`` imports, at any depth (function-level imports included)."""
    import ast

    tree = ast.parse(path.read_text(), filename=str(path))
    here = path.relative_to(ROOT).parts[:-1]  # the package a relative import starts from
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the module's own package
                base = here[: len(here) - node.level + 1]
                names.add(".".join([*base, node.module] if node.module else base))
            else:
                names.add(node.module)
    return names


def _upward_imports(package: str) -> list[str]:
    found = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for name in _imported_modules(path):
            top = name.split(".")[0]
            if top in UPPER[package]:
                found.append(f"{path.relative_to(ROOT)} imports {name}")
    return found


@pytest.mark.parametrize("package", sorted(UPPER))
def test_imports_only_point_down(package):
    assert _upward_imports(package) == []


def test_layering_check_sees_an_upward_import(tmp_path, monkeypatch):
    """The walker above finds what it must: a function-level and a relative import reaching up."""
    fake = tmp_path / "safe_swarm_env"
    fake.mkdir()
    (fake / "bad.py").write_text("def f():\n    from agents import make_policy\n")
    (fake / "also.py").write_text("from ..evaluation import paper\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert sorted(_upward_imports("safe_swarm_env")) == [
        "safe_swarm_env/also.py imports evaluation",
        "safe_swarm_env/bad.py imports agents",
    ]
