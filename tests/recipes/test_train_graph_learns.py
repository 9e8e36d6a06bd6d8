"""The README's first command learns: ``python recipes/train_graph.py`` with its defaults (CartStemContact, rule
Selector, ProxSuite QP internal agents, goal-conditioned SAC external agents, learned Evaluators), seeded, capped.

The figures behind the thresholds (the project's 2-core AMD EPYC VM; the fixed evaluation episodes of every run,
100 per evaluation, one every 600 env steps):

- Untrained (the agents as initialised, evaluated before the first step): the success rate over ten network seeds
  (0-9) is 0.11 on average and at most 0.36; the mean return is at best -8.0 (most seeds: about -16).
- Trained 7,200 env steps (seed 0): 0.58 at 6,000 env steps and 0.87 at 7,200. Other seeds learn more slowly at
  this length: the best evaluation up to 7,200 env steps of seeds 1-6 is 0.42 to 0.67, and going on to 18,000 adds
  nothing to it (the method's median to a rolling 0.5 is about 29,000 env steps, docs/results.md), so a
  threshold that seed 0 alone reaches would fail on a CPU whose rounding sends the run onto another curve.

So the test runs four runs stacked in one process (``--stack 4``: the same configuration for each run, the
stacked updates of docs/architecture.md), and asserts the mean over the four runs of each run's best evaluation
up to 7,200 env steps against the same runs' untrained success on the same episodes. Seed 0's four stacked runs:
untrained 0.15, 0.01, 0.01 and 0.00; best up to 7,200 env steps 0.41, 0.57, 0.51 and 0.42 (mean 0.48). The
threshold, 0.4, lies between what untrained agents reach (mean 0.11 over the ten seeds above, 0.36 for the best
one) and what trained runs reach (the eleven runs above: 0.55 on average, none under 0.41), and each run must
improve on its own untrained success by at least 10 of the 100 episodes.
"""

from __future__ import annotations

import dataclasses

import pytest
from recipe_loader import load_recipe

pytestmark = pytest.mark.slow  # real training: four stacked runs of 7,200 env steps (minutes)

RUNS = 4
FRAMES = 7_200
THRESHOLD = 0.4
"""Mean over the runs of each run's best evaluation success: above any untrained seed's success, below every
trained seed's best (the module docstring's figures)."""


def test_the_readme_configuration_learns_to_reach_the_goals(tmp_path, single_thread):
    """Four stacked default runs, 7,200 env steps: untrained, they succeed in few of the 100 evaluation episodes
    (each below the threshold); trained, the mean of their best evaluations exceeds the threshold and every run
    improved on its untrained success by at least 10 episodes of 100."""
    recipe = load_recipe("train_graph.py", "train_graph_learns_test")
    original = recipe.train_with_progress
    untrained: list[float] = []

    def evaluated_first(trainer, **kwargs):
        trainer.evaluate()  # the training RNG streams are untouched (tests/test_trainer.py)
        untrained.extend(float(episodes["success"].float().mean())
                         for episodes in trainer.run_episodes(trainer.last_eval))
        return original(trainer, **kwargs)

    recipe.train_with_progress = evaluated_first
    config = recipe.Config(stack=RUNS)
    config = dataclasses.replace(
        config, collector=dataclasses.replace(config.collector, total_frames=FRAMES),
        logger=dataclasses.replace(config.logger, root=str(tmp_path), progress=False))
    summary = recipe.main(config)

    assert summary["frames"] == FRAMES and len(untrained) == RUNS
    best = [max(run["eval_success_rate"]) for run in summary["groups"]]
    assert sum(untrained) / RUNS < THRESHOLD and max(untrained) < THRESHOLD, untrained
    assert sum(best) / RUNS > THRESHOLD, (best, untrained)
    assert all(b >= u + 0.1 for b, u in zip(best, untrained, strict=True)), (best, untrained)
