"""The optional dependencies of the recipe layer, by the pyproject extra that installs each: ``[ray]`` (the
runner's Ray backend) and ``[sb3]`` (the Stable-Baselines3 baseline). ``[dev]`` includes both."""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

from cgraph_trl.errors import MissingExtraError

__all__ = ["EXTRAS", "is_installed", "require_extra"]

EXTRAS = {"ray": "ray", "sb3": "stable_baselines3"}
"""The module each extra installs, by extra."""


def is_installed(extra: str) -> bool:
    """Whether the module of ``extra`` (a key of :data:`EXTRAS`) can be imported here (nothing is imported)."""
    return importlib.util.find_spec(EXTRAS[extra]) is not None


def require_extra(extra: str, *, needed_by: str) -> ModuleType:
    """The module of ``extra``, imported.

    Raises:
        MissingExtraError: It is not installed; the message names ``needed_by`` and the install command.
    """
    if not is_installed(extra):
        raise MissingExtraError(f"{needed_by} needs {EXTRAS[extra]}, an optional extra: pip install -e \".[{extra}]\"")
    return importlib.import_module(EXTRAS[extra])
