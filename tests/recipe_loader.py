"""Import a recipe script of ``recipes/`` as a module in the test process (the recipes are scripts, not a package).

Test files import it as ``from recipe_loader import load_recipe``: pytest's default (prepend) import mode puts
``tests/`` on ``sys.path`` when it loads ``tests/conftest.py``.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def load_recipe(script: str, module_name: str | None = None) -> ModuleType:
    """``recipes/<script>`` executed as a fresh module named ``module_name`` (default: the script's stem).

    The module is registered in ``sys.modules`` under that name before it runs: dataclasses resolve their annotations
    through it, and pickle finds its classes by it. Each call executes the script again and replaces the entry.
    """
    path = RECIPES / script
    spec = importlib.util.spec_from_file_location(module_name or path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module
