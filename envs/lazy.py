"""Lazy class loading for the ``cgraph_envs`` packages: importing one pulls in neither torch, TorchRL nor Warp."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

__all__ = ["lazy_getattr"]


def lazy_getattr(package: str, modules: dict[str, str]) -> Callable[[str], Any]:
    """A module-level ``__getattr__`` (PEP 562) that imports the module holding an attribute when it is first asked for.

    Args:
        package: The package's ``__name__`` (the relative module names are resolved against it).
        modules: ``{attribute: module}``, the module relative (".env") or absolute.
    """

    def __getattr__(name: str) -> Any:
        if name in modules:
            return getattr(importlib.import_module(modules[name], package), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
