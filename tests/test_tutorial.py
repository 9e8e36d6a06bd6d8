"""docs/tutorial.md's recipe runs: its python block(s), executed as written except for three constants (the run
folder, the training env steps and the evaluation interval), train the graph agent for 960 env steps."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

TUTORIAL = Path(__file__).resolve().parents[1] / "docs" / "tutorial.md"
FRAMES, EVAL_INTERVAL = 960, 480  # four collector batches of 8 x 30 env steps; two evaluations


def tutorial_code(run_dir: Path) -> str:
    """The page's python blocks joined, with its constants set for a short run in ``run_dir``."""
    blocks = re.findall(r"^```python\n(.*?)^```$", TUTORIAL.read_text(), flags=re.DOTALL | re.MULTILINE)
    assert blocks, f"{TUTORIAL} has no ```python block"
    code = "\n".join(blocks)
    for name, value in (("RUN_DIR", repr(str(run_dir))), ("TOTAL_FRAMES", FRAMES), ("EVAL_INTERVAL", EVAL_INTERVAL)):
        code, count = re.subn(rf"^{name} = .*$", f"{name} = {value}", code, flags=re.MULTILINE)
        assert count == 1, f"the tutorial should set {name} once at the start of a line, found {count}"
    return code


@pytest.mark.slow
def test_the_tutorial_recipe_trains_and_logs_to_tensorboard(tmp_path, monkeypatch):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    monkeypatch.chdir(tmp_path)
    run_dir = tmp_path / "run"
    namespace: dict = {"__name__": "__main__"}
    exec(compile(tutorial_code(run_dir), str(TUTORIAL), "exec"), namespace)  # noqa: S102 (the page's own code)

    trainer, summary = namespace["trainer"], namespace["summary"]
    assert trainer.frames == summary["frames"] == FRAMES
    assert summary["eval_steps"] == [EVAL_INTERVAL, FRAMES]
    assert (run_dir / "checkpoint.pt").is_file()
    history = namespace["logger"].history
    assert sum(value for _, value in history["train/update_rounds"]) == FRAMES // 6  # 1/6 per env step
    assert any(tag.startswith("train/loss/evaluator/") for tag in history)
    assert any(tag.startswith("train/loss/external/") for tag in history)
    events = sorted(run_dir.glob("events.out.tfevents.*"))
    assert events, f"no TensorBoard event file in {run_dir}"
    accumulator = EventAccumulator(str(events[0]), size_guidance={"scalars": 0})
    accumulator.Reload()
    success = accumulator.Scalars("eval/success_rate")
    assert [event.step for event in success] == [EVAL_INTERVAL, FRAMES]
    assert all(0.0 <= event.value <= 1.0 for event in success)
    assert {"eval/success_by_goal/behind_left", "node/free/occupancy"} <= set(accumulator.Tags()["scalars"])
