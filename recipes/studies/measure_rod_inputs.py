"""Backs docs/method.md, "Decision 7: observation scale".

What raw degrees do to a RodManipulator network's first layer, and what letting go of the grasp does to the bar.

For 50 rest states (goals 1-359 degrees, seed 0): the mean |pre-activation| of the first layer from the goal entry
alone and from the 21 position entries together, for a freshly initialised 2x128 actor (seed 0) and for the actors of
the SAC runs saved under runs/rod_grasped/sac (raw inputs; docs/studies/rod_why_learners_leave.md). Then
the bar turn of one all-zero action from the grasped start (the fingers straighten and let go).

Run:
    OMP_NUM_THREADS=1 python recipes/studies/measure_rod_inputs.py
"""

import glob

import torch
import warp as wp

wp.config.quiet = True

from cgraph_envs import RodManipulatorEnv  # noqa: E402  (after Warp is made quiet)

from cgraph_trl.modules.stacked import StackedMLP  # noqa: E402


def first_layer_share(weight: torch.Tensor, observation: torch.Tensor) -> tuple[float, float]:
    """Mean |pre-activation| of a first layer [23, h] from the goal entry alone and from the 21 positions together."""
    weight = weight.detach()
    goal = (observation[:, 22:23] * weight[22:23]).abs().mean()
    positions = (observation[:, :21] @ weight[:21]).abs().mean()
    return float(goal), float(positions)


def main() -> None:
    observation = RodManipulatorEnv(50, seed=0).reset_tensors()["observation"]  # rest states, goals 1-359 degrees
    torch.manual_seed(0)
    actors = {"fresh 2x128 actor": StackedMLP(1, 23, 18, num_cells=128, depth=2).weights[0][0]}
    for path in sorted(glob.glob("runs/rod_grasped/sac/train_sac/*/checkpoint.pt")):
        state = torch.load(path, map_location="cpu", weights_only=False)
        actors[f"trained actor ({state['frames']:,} env steps, {path})"] = \
            state["controller"]["agents.0.actor.net.weights.0"][0]
    for name, weight in actors.items():
        goal, positions = first_layer_share(weight, observation)
        print(f"{name}: goal {goal:.2f}, 21 positions {positions:.2f} ({goal / positions:.0f}x)")
    grasped = RodManipulatorEnv(1, seed=0, start="grasped")
    grasped.reset_tensors()
    turn = float(grasped.step_tensors(torch.zeros(1, 9))["bar_angle"])
    print(f"one all-zero action from the grasp turns the bar by {turn:.1f} degrees")


if __name__ == "__main__":
    main()
