"""The import layers of docs/architecture.md: the kit names no environment package, its core does not import its
recipe layer, and the environments' simulators and faces import nothing of the kit."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import cgraph_trl

KIT_MODULES = """
import importlib, pkgutil, sys
import cgraph_trl
for module in pkgutil.walk_packages(cgraph_trl.__path__, "cgraph_trl."):
    importlib.import_module(module.name)
print(sorted(name for name in sys.modules if name.split(".")[0] == "cgraph_envs"))
"""


def test_importing_the_kit_and_every_submodule_loads_no_environment_package():
    """``import cgraph_trl`` and every ``cgraph_trl.*`` module (the recipe layer included) leave ``cgraph_envs``
    unloaded, in a fresh interpreter."""
    result = subprocess.run([sys.executable, "-c", KIT_MODULES], capture_output=True, text=True, timeout=300,
                            check=False)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip().splitlines()[-1] == "[]", result.stdout


KIT = Path(cgraph_trl.__file__).parent


def imported_modules(path: Path) -> list[tuple[str, int]]:
    """Every module an ``import`` or ``from ... import`` of ``path`` names (inside functions too), with its line."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            found.append((node.module or "", node.lineno))
    return found


def test_no_kit_module_imports_an_environment_package_even_inside_a_function():
    """No ``import cgraph_envs`` / ``from cgraph_envs ...`` anywhere in ``cgraph_trl/`` (a lazy import inside a
    function would load it only when called, which the fresh-interpreter test cannot see)."""
    offenders = [f"{path.relative_to(KIT)}:{line}" for path in sorted(KIT.rglob("*.py"))
                 for name, line in imported_modules(path) if name.split(".")[0] == "cgraph_envs"]
    assert offenders == []


def test_the_core_does_not_import_the_recipe_layer():
    """``cgraph_trl/`` outside ``cgraph_trl/experiments/`` imports nothing of ``cgraph_trl.experiments`` (the recipe
    layer builds on the core, never the other way round)."""
    core = [path for path in sorted(KIT.rglob("*.py")) if "experiments" not in path.relative_to(KIT).parts]
    offenders = [f"{path.relative_to(KIT)}:{line}" for path in core for name, line in imported_modules(path)
                 if name == "cgraph_trl.experiments" or name.startswith("cgraph_trl.experiments.")]
    assert offenders == []


ENV_FACES = """
import importlib, sys
for name in ("cart_stem_contact", "rod_manipulator"):
    for module in ("env", "gym", "sim", "mdp", "render"):
        importlib.import_module(f"cgraph_envs.{name}.{module}")
from cgraph_envs import CartStemContactEnv
CartStemContactEnv(2, seed=0).rollout(3)
print(sorted(name for name in sys.modules if name.split(".")[0] == "cgraph_trl"))
"""


def test_the_simulators_and_their_torchrl_and_gymnasium_faces_load_nothing_of_the_kit():
    """The environments' simulators, MDP modules, renderers and TorchRL / Gymnasium faces (a CartStemContact rollout
    included) leave ``cgraph_trl`` unloaded: SB3 users take the environments alone. Only the modules that describe an
    environment to the kit (``graph_task.py``, the QP adapter, the scripted agents) import it."""
    result = subprocess.run([sys.executable, "-c", ENV_FACES], capture_output=True, text=True, timeout=300,
                            check=False)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip().splitlines()[-1] == "[]", result.stdout


def test_no_kit_module_names_an_environment():
    """No ``cgraph_trl/`` source names an environment of ``envs/`` (its package, its classes or its facts by name,
    in code, docstrings or comments): environment facts belong to ``envs/<env>/``, recipes name them."""
    import re

    names = re.compile(r"cart_?stem|rod_?manip", re.IGNORECASE)
    offenders = [f"{path.relative_to(KIT)}:{number}" for path in sorted(KIT.rglob("*.py"))
                 for number, line in enumerate(path.read_text().splitlines(), start=1) if names.search(line)]
    assert offenders == []
