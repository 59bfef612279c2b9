"""Which extra installs a missing module, and the one-line hint that says how to install it.

Every entry point that needs an optional dependency (the CLI's subcommands, the Gymnasium
wrappers behind `tadpole.client`, `tadpole.integrations`) turns a ModuleNotFoundError for one
of these modules into `MissingExtra`, a ModuleNotFoundError whose message is the hint.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterable

EXTRAS: dict[str, str] = {
    "torch": "server",
    "diffusers": "server",
    "transformers": "server",
    "mujoco": "sim",
    "dm_control": "sim",
    "metaworld": "sim",
    "tensorboard": "learn",
    "tqdm": "learn",
    "matplotlib": "learn",
    "gymnasium": "gym",
    "stable_baselines3": "sb3",
    "ray": "ray",  # tadpole.integrations.rllib names its own extra, rllib
}
"""Top-level module -> the extra that installs it. (Gymnasium's classic-control envs need
pygame: gymnasium says so itself, `pip install "gymnasium[classic-control]"`.)"""


def install_command(extra: str) -> str:
    """The pip commands that install tadpole's `extra`."""
    return f"pip install 'tadpole-rl[{extra}]' (from a clone: pip install '.[{extra}]')"


def hint(module: str, extra: str | None = None, what: str = "tadpole") -> str | None:
    """One line, `WHAT: needs EXTRA (MODULE is not installed): pip install ...`; None if the
    module is not one an extra installs and no extra is given."""
    top = module.partition(".")[0]
    extra = extra or EXTRAS.get(top)
    if extra is None:
        return None
    return f"{what}: needs the {extra!r} extra ({top} is not installed): {install_command(extra)}"


class MissingExtra(ModuleNotFoundError):
    """A missing optional dependency; the message says which extra installs it."""


def require(error: ModuleNotFoundError, what: str, extra: str | None = None) -> MissingExtra:
    """`error` as a MissingExtra with the hint (raise it `from None`); `error` itself if no
    extra installs its module."""
    line = hint(error.name or "", extra, what)
    if line is None:
        raise error
    return MissingExtra(line, name=error.name)


def check_installed(modules: Iterable[str], what: str) -> None:
    """MissingExtra (the hint) for the first of `modules` that is not installed: a command
    says so before it starts, not when it first needs one."""
    for module in modules:
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):  # a module whose import is refused
            found = False
        if not found:
            raise MissingExtra(hint(module, None, what) or f"{what}: needs {module}", name=module)
