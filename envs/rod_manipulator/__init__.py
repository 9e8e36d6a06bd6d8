"""RodManipulator: two soft fingers turning a square bar by friction (the authors' BarManipulator), on NVIDIA Newton.

Modules: ``kernels`` (Warp kernels of the drivers, markers, contact label and angle), ``sim``
(``RodManipulatorSim``, the Newton scene, Warp arrays only), ``mdp`` (the MDP: action mapping, reward, success, goal
sampling; pure torch), ``env`` (``RodManipulatorEnv``, TorchRL), ``gym`` (``RodManipulatorGymEnv``, Gymnasium),
``render`` (RGB frames, GIFs), ``experts`` (the authors' code's expert trajectories), ``stiffness`` (the rod
finger's closed-form compliance and its calibration fit), ``calibration`` (the tet-FEM ground truth), ``graph_task``
(the task as the kit sees it) and ``study_methods`` (its studies' rows of ``recipes/compare.py``). Classes load on
first use so that importing the package pulls in neither TorchRL, Warp nor Newton.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import lazy_getattr

if TYPE_CHECKING:
    from .env import RodManipulatorEnv
    from .gym import RodManipulatorGymEnv

__all__ = ["RodManipulatorEnv", "RodManipulatorGymEnv"]

__getattr__ = lazy_getattr(__name__, {"RodManipulatorEnv": ".env", "RodManipulatorGymEnv": ".gym"})
