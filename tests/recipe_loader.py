"""Import a recipe script of ``recipes/`` as a module in the test process (the recipes are scripts, not a package).

Test files import it as ``from recipe_loader import load_recipe``: pytest's default (prepend) import mode puts
``tests/`` on ``sys.path`` when it loads ``tests/conftest.py``.
"""

from __future__ import annotations

import contextlib
import importlib.util
import sys
from collections.abc import Iterator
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


@contextlib.contextmanager
def command_line(*argv: str) -> Iterator[None]:
    """``sys.argv`` is ``argv`` inside the block (the recipe's command line, its script name first), then restored."""
    saved = sys.argv
    sys.argv = list(argv)
    try:
        yield
    finally:
        sys.argv = saved


def run_recipe_cli(script: str, *args: str, recipe: ModuleType | None = None) -> int:
    """``python recipes/<script> <args>`` in this process: the recipe's own command line (``run_cli`` for a training
    recipe, its ``main()`` for a runner with subcommands), the same parse, errors and exit status as a new
    interpreter without its start (seconds of imports). Returns the exit status (0: ``main`` returned). ``recipe``:
    the module to run (default: the script loaded afresh)."""
    from cgraph_trl.experiments.config import run_cli

    recipe = recipe or load_recipe(script)
    with command_line(Path(script).name, *args):
        try:
            if hasattr(recipe, "Config"):
                run_cli(recipe.main, recipe.Config)
            else:
                recipe.main()
        except SystemExit as exit_info:
            return exit_info.code if isinstance(exit_info.code, int) else 1
    return 0
