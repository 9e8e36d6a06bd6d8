"""TensorBoard output, read back from the real event files of a tiny fake run: the tag groups come in the order a user
needs (success, nodes, options, then the diagnostics) on the default pages, and every custom-scalar chart draws one
series of a run."""

from __future__ import annotations

import re

import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.custom_scalar import layout_pb2

from cgraph_trl.logging import TAG_GROUPS, TrainingLogger, controller_scalars

NODES = ("left", "free", "right")
NEIGHBOURS = ((0, 1), (0, 1, 2), (1, 2))
GOALS = ("behind_left", "free")
DIAGNOSTICS = ("qp", "selector", "time", "train")


def fake_counters() -> dict[str, torch.Tensor]:
    """Controller counters of a run in which every node was visited and every allowed Evaluator move was chosen."""
    choices = torch.zeros(3, 3, dtype=torch.long)
    for i, row in enumerate(NEIGHBOURS):
        choices[i, list(row)] = 1
    return {"node_steps": torch.tensor([5, 3, 2]), "evaluator_choices": choices,
            "options_started": choices - torch.eye(3, dtype=torch.long), "options_ended_from": torch.tensor([1, 2, 1]),
            "options_reached_from": torch.tensor([1, 1, 0]), "options_reached_goal": torch.tensor(2),
            "options_left_elsewhere": torch.tensor(1), "options_timed_out": torch.tensor(1),
            "options_interrupted": torch.tensor(0), "option_length_total": torch.tensor(12)}


def fake_run_scalars(runs: int = 1) -> dict[str, float]:
    """The tags the trainer writes of one batch and one evaluation (``runs`` stacked runs: per run too)."""
    prefixes = ["eval"] if runs == 1 else [f"eval/group_{g}" for g in range(runs)]
    scalars = {"eval/success_rate": 0.5, "eval/mean_return": -1.0, "eval/mean_length": 7.0}
    for prefix in prefixes:
        scalars.update({f"{prefix}/{name}": 0.5 for name in ("success_rate", "rolling_success_rate", "mean_return",
                                                              "rolling_mean_return", "mean_length")})
        scalars.update({f"{prefix}/success_by_goal/{name}": 0.5 for name in GOALS})
        scalars[f"{prefix}/final_error"] = 0.2
    names = NODES if runs == 1 else [f"run_{g}/{name}" for g in range(runs) for name in NODES]
    counters = fake_counters()
    if runs > 1:
        counters = {key: torch.block_diag(*[value] * runs) if value.dim() == 2 else value.repeat(runs)
                    if value.dim() == 1 else value for key, value in counters.items()}
    scalars.update(controller_scalars(counters, names=names))
    scalars.update({"qp/fallbacks": 0.0, "selector/accuracy": 0.9, "time/collect": 0.1, "time/env_steps_per_s": 50.0,
                    "train/episode_return": -2.0, "train/buffer/internal/node_0/size": 4.0,
                    "train/loss/internal/node_0/loss_qvalue": 0.3})
    return scalars


def write_fake_run(log_dir, runs: int = 1) -> tuple[list[str], dict[str, list[str]]]:
    """Writes the layout and the scalars of a fake run; returns its scalar tags and its charts (title -> tags)."""
    logger = TrainingLogger(log_dir)
    names = NODES if runs == 1 else [f"run_{g}/{name}" for g in range(runs) for name in NODES]
    neighbours = [[j + 3 * g for j in row] for g in range(runs) for row in NEIGHBOURS]
    logger.layout(node_names=names, goal_classes=GOALS, metrics=("final_error",), neighbours=neighbours, runs=runs,
                  label_keys=("accuracy",))
    logger.scalars(fake_run_scalars(runs), step=1)
    logger.close()
    accumulator = EventAccumulator(str(log_dir), size_guidance={"tensors": 0, "scalars": 0})
    accumulator.Reload()
    (event,) = accumulator.Tensors("custom_scalars__config__")
    layout = layout_pb2.Layout.FromString(event.tensor_proto.string_val[0])
    charts = {f"{category.title} / {chart.title}": list(chart.multiline.tag)
              for category in layout.category for chart in category.chart}
    titles = [category.title for category in layout.category]
    assert titles == ["1 success", "2 nodes and Evaluator", "3 options", "4 task", "5 training"]
    return accumulator.Tags()["scalars"], charts


def test_the_default_pages_show_success_first_then_nodes_and_the_diagnostics_last(tmp_path):
    """TensorBoard's Time Series and Scalars pages group the tags by their first component, alphabetically: the run's
    groups come as :data:`TAG_GROUPS` says, ``eval`` (success) first, ``node`` next, the diagnostics last."""
    tags, _ = write_fake_run(tmp_path)
    groups = sorted({tag.split("/")[0] for tag in tags})
    assert groups == [group for group in TAG_GROUPS if group in groups] == list(TAG_GROUPS)
    assert groups[:2] == ["eval", "node"]
    assert min(groups.index(group) for group in DIAGNOSTICS) > groups.index("option")
    assert "node/free/evaluator_to_left" in tags and "train/buffer/internal/node_0/size" in tags


def test_every_custom_scalar_chart_draws_one_series_of_a_run(tmp_path):
    """A Multiline chart colours by run, so each chart of the layout matches exactly one tag the run wrote (its tag
    read as TensorBoard reads it: a regular expression matched at the tag's start); success per goal class, node
    occupancy, each Evaluator move and the options per start node get their own charts."""
    tags, charts = write_fake_run(tmp_path)
    for title, chart_tags in charts.items():
        (pattern,) = chart_tags
        assert [tag for tag in tags if re.match(pattern, tag)] != [], title
        assert len([tag for tag in tags if re.match(pattern, tag)]) == 1, title
    drawn = {tag for (pattern,) in charts.values() for tag in tags if re.match(pattern, tag)}
    assert {f"eval/success_by_goal/{name}" for name in GOALS} | {f"node/{name}/occupancy" for name in NODES} <= drawn
    assert {"node/free/evaluator_to_left", "node/free/evaluator_to_right", "option/from_free/started",
            "option/from_left/success_rate"} <= drawn
    assert "node/left/evaluator_to_right" not in tags and not any("right" in tag for tag in drawn
                                                                  if tag.startswith("node/left/"))


def test_stacked_runs_get_one_chart_per_run(tmp_path):
    """With stacked runs (``--stack 2``) the success charts are per run (``eval/group_<g>/...``) after the mean, each
    still one series."""
    tags, charts = write_fake_run(tmp_path, runs=2)
    for title, (pattern,) in charts.items():
        assert len([tag for tag in tags if re.match(pattern, tag)]) == 1, title
    assert "1 success / run 1: success, goals free" in charts
    assert "2 nodes and Evaluator / occupancy of run_1/free" in charts
