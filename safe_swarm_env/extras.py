"""Which optional extra of pyproject.toml brings which module, so a missing one names its install line."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

# top-level module -> the extra that installs it
EXTRAS = {
    "stable_baselines3": "train",
    "torch": "train",
    "supersuit": "train",
    "tensorboard": "train",
    "tqdm": "train",
    "rich": "train",
    "ray": "rllib",
    "torchrl": "torchrl",
    "tensordict": "torchrl",
    "benchmarl": "benchmarl",
}


def missing_extra(err: ModuleNotFoundError) -> str | None:
    """The message for a module of an extra that is not installed; None for any other missing module."""
    module = (err.name or "").split(".")[0]
    extra = EXTRAS.get(module)
    if extra is None:
        return None
    return f"this needs {module!r} from the {extra!r} extra: pip install -e '.[{extra}]'"


@contextmanager
def exit_on_missing_extra(prog: str) -> Iterator[None]:
    """For command-line entry points: a missing extra ends the program with one line naming it, not a traceback."""
    try:
        yield
    except ModuleNotFoundError as err:
        message = missing_extra(err)
        if message is None:
            raise
        raise SystemExit(f"{prog}: error: {message}") from err


__all__ = ["EXTRAS", "exit_on_missing_extra", "missing_extra"]
