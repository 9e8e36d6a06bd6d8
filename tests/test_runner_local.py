"""The runner's rules on its local backend with stand-in recipes (no training, no Ray): a killed recipe is retried
with --resume of its checkpointed folder, an error exit is not retried, the time limit stops a run, and a finished
run is skipped by the next call."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from cgraph_trl import runner

RECIPE = '''
import os, signal, sys, time
from pathlib import Path
args = sys.argv[1:]
root = Path(args[args.index("--logger.root") + 1])
mode = args[0]
if "--resume" in args:
    run = Path(args[args.index("--resume") + 1])
    (run / "summary.json").write_text("{}")
    sys.exit(0)
run = root / "fake_recipe" / "20261216-000000"
run.mkdir(parents=True)
(run / "config.json").write_text("{}")
if mode == "die":
    (run / "checkpoint.pt").write_text("step 600")
    os.kill(os.getpid(), signal.SIGKILL)
if mode == "error":
    sys.exit(3)
if mode == "sleep":
    time.sleep(120)
(run / "summary.json").write_text("{}")
'''


def _spec(tmp_path: Path, mode: str) -> runner.RunSpec:
    script = tmp_path / "fake_recipe.py"
    script.write_text(RECIPE)
    return runner.RunSpec(name=f"fake/{mode}", folder=str(tmp_path / mode / "seed_0"), script=str(script),
                          args=(mode,))


def test_killed_recipe_resumes_error_is_not_retried_finished_is_skipped(tmp_path):
    specs = [_spec(tmp_path, mode) for mode in ("die", "error", "ok")]
    lines = []
    results = runner.run_all(specs, backend="local", jobs=3, max_retries=2, report=lines.append)
    died, error, ok = results
    assert died.status == "finished" and died.attempts == 2
    attempts = runner.read_attempts(died.folder)["attempts"]
    run_dir = str(Path(died.folder) / "fake_recipe" / "20261216-000000")
    assert [a["status"] for a in attempts] == ["killed", "finished"] and attempts[0]["returncode"] == -9
    assert attempts[1]["resumed_from"] == run_dir and attempts[1]["command"][-2:] == ["--resume", run_dir]
    assert runner.resume_marks(died.folder) == {"lost_worker": 1, "later_invocation": 0}
    assert error.status == "failed" and error.returncode == 3 and error.attempts == 1
    assert ok.status == "finished" and ok.attempts == 1 and "=== fake/ok: attempt 1" in \
        (Path(ok.folder) / "log.txt").read_text()
    again = runner.run_all([specs[2]], backend="local", report=lines.append)
    assert again[0].status == "skipped" and len(runner.read_attempts(ok.folder)["attempts"]) == 1


def test_the_time_limit_stops_a_run_and_a_later_call_resumes_it(tmp_path):
    spec = _spec(tmp_path, "sleep")
    started = time.monotonic()
    (result,) = runner.run_all([spec], backend="local", time_limit=2.0, report=lambda line: None)
    assert result.status == "time-limit" and time.monotonic() - started < 30
    (Path(spec.folder) / "fake_recipe" / "20261216-000000" / "checkpoint.pt").write_text("step 600")
    (again,) = runner.run_all([spec], backend="local", report=lambda line: None)
    assert again.status == "finished"
    assert runner.resume_marks(spec.folder) == {"lost_worker": 0, "later_invocation": 1}
    record = json.loads((Path(spec.folder) / runner.ATTEMPTS_FILE).read_text())
    assert record["name"] == "fake/sleep" and record["attempts"][0]["status"] == "time-limit"
    assert sys.executable in record["attempts"][0]["command"][0]
