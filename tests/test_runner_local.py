"""The runner's rules on its local backend with stand-in recipes (no training, no Ray): a killed recipe is retried
with --resume of its checkpointed folder, an error exit is not retried, the time limit stops a run, a finished
run is skipped by the next call, and a second signal to the runner kills a recipe that does not stop."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cgraph_trl.experiments import runner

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
if mode == "stubborn":  # deaf to SIGINT, as a recipe stuck in a long step
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    (run / "started").write_text("")
    time.sleep(120)
(run / "summary.json").write_text("{}")
'''


def _spec(tmp_path: Path, mode: str) -> runner.RunSpec:
    script = tmp_path / "fake_recipe.py"
    script.write_text(RECIPE)
    return runner.RunSpec(name=f"fake/{mode}", folder=str(tmp_path / mode / "seed_0"), script=str(script),
                          args=(mode,))


@pytest.mark.slow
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


@pytest.mark.slow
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


DRIVER = """
import sys
from cgraph_trl.experiments import runner
from cgraph_trl.errors import TrainingStopped
spec = runner.RunSpec(name="fake/stubborn", folder=sys.argv[1], script=sys.argv[2], args=("stubborn",))
try:
    runner.run_all([spec], backend="local", report=lambda line: print(line, flush=True))
except TrainingStopped as stop:
    print(f"raised: {stop} ({stop.signum})", flush=True)
"""


@pytest.mark.slow
def test_a_second_signal_to_the_runner_kills_a_recipe_that_does_not_stop(tmp_path):
    """A recipe that ignores SIGINT: the runner's first SIGINT asks it to stop (the grace would be 60 s), the second
    kills it at once; the run is reported stopped (exit -9) and run_all raises TrainingStopped naming the signal."""
    spec = _spec(tmp_path, "stubborn")
    driver = subprocess.Popen([sys.executable, "-c", DRIVER, spec.folder, spec.script], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    started = Path(spec.folder) / "fake_recipe" / "20261216-000000" / "started"
    deadline = time.monotonic() + 60
    while not started.exists() and time.monotonic() < deadline:
        assert driver.poll() is None, driver.communicate()
        time.sleep(0.1)
    driver.send_signal(signal.SIGINT)
    time.sleep(1.5)
    assert driver.poll() is None, "the first signal waits for the recipe"
    asked = time.monotonic()
    os.kill(driver.pid, signal.SIGTERM)
    stdout, stderr = driver.communicate(timeout=30)
    assert time.monotonic() - asked < 10, "the second signal does not wait for the grace"
    assert driver.returncode == 0, stderr[-3000:]
    assert "stopped fake/stubborn (exit -9" in stdout and "stopped by signal 2 to the runner" in stdout, stdout
    assert "raised: signal 2 to the runner: 1 of 1 runs stopped with their checkpoints" in stdout and "(2)" in stdout
    (attempt,) = runner.read_attempts(spec.folder)["attempts"]
    assert attempt["status"] == "stopped" and attempt["returncode"] == -9
