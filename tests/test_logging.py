"""TensorBoard output: the custom-scalars layout that makes the first screen the one a user needs, read back from the
real event files."""

from __future__ import annotations

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.custom_scalar import layout_pb2

from cgraph_trl.logging import TrainingLogger


def test_layout_puts_success_nodes_and_evaluator_choices_first(tmp_path):
    """The layout's categories come in order (success, nodes and Evaluator, options, task, training) and chart the
    tags the trainer writes: per-class success, each node's occupancy, each node's Evaluator choices."""
    logger = TrainingLogger(tmp_path)
    logger.layout(node_names=("left", "free", "right"), goal_classes=("behind_left", "free"), metrics=("final_error",))
    logger.close()
    accumulator = EventAccumulator(str(tmp_path), size_guidance={"tensors": 0})
    accumulator.Reload()
    (event,) = accumulator.Tensors("custom_scalars__config__")
    layout = layout_pb2.Layout.FromString(event.tensor_proto.string_val[0])
    titles = [category.title for category in layout.category]
    assert titles == ["1 success", "2 nodes and Evaluator", "3 options", "4 task", "5 training"]
    charts = {chart.title: list(chart.multiline.tag) for category in layout.category for chart in category.chart}
    assert charts["success rate (overall, rolling 8, by goal class)"] == [
        "eval/success_rate", "eval/rolling_success_rate", "eval/success_by_goal/behind_left",
        "eval/success_by_goal/free"]
    assert charts["node occupancy"] == ["node/left/occupancy", "node/free/occupancy", "node/right/occupancy"]
    assert charts["Evaluator choices in free"] == ["evaluator/choice_free_to_.*"]
    assert charts["final_error"] == ["eval/final_error"]
