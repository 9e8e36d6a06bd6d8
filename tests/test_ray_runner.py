"""The Ray runner (cgraph_trl/experiments/runner.py) on a local Ray instance of 2 CPUs that this module starts and
stops.

The fault test kills, after its first checkpoint, (a) the Ray worker of one run and (b) the recipe process of another:
both are retried, resume from their checkpoint and end with the evaluation curve of the same run uninterrupted, to the
last bit (CPU determinism). The teardown checks that no process of the Ray instance or of the runs remains.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import ray  # a hard import: a broken Ray install (the README's brings Ray) fails here, it is not skipped
from recipe_loader import load_recipe, run_recipe_cli

from cgraph_trl.experiments import runner

pytestmark = pytest.mark.slow  # a Ray instance and recipe processes: minutes

REPO = Path(__file__).resolve().parents[1]
TINY = {"frames": ["sac=2400"], "eval_episodes": 10, "checkpoint_interval": 600, "num_cells": 16, "depth": 1}
"""2,400 env steps, 10 evaluation episodes every 600 env steps, a checkpoint every 600, 1x16 networks."""


def _processes() -> dict[int, tuple[int, str, str]]:
    """pid -> (parent pid, state, command line) of every process (Linux /proc)."""
    table = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            status = Path(f"/proc/{entry}/status").read_text().splitlines()
            command = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = dict(line.split(":\t", 1) for line in status if ":\t" in line)
        table[int(entry)] = (int(fields.get("PPid", "0")), fields.get("State", "?")[:1], command)
    return table


def _descendants(root: int) -> set[int]:
    table = _processes()
    found, frontier = set(), {root}
    while frontier:
        children = {pid for pid, (parent, _, _) in table.items() if parent in frontier} - found
        found |= children
        frontier = children
    return found


def _alive(pids: set[int], marker: str = "") -> list[str]:
    """The processes of ``pids`` (or whose command line holds ``marker``) still running (zombies excluded: a killed
    process waits there for its reaper, it runs nothing)."""
    return [f"{pid}: {command[:120]}" for pid, (_, state, command) in _processes().items()
            if state != "Z" and pid != os.getpid() and (pid in pids or (marker and marker in command))]


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance for the module (2 CPUs); at the end, no process of it may remain. Processes this test
    process had before (e.g. Python's multiprocessing resource tracker, started by an earlier test of the session and
    living as long as its parent) are not the instance's."""
    before = _descendants(os.getpid())
    context = ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
                       logging_level="WARNING")
    session = context.address_info["session_dir"]
    yield context
    started = _descendants(os.getpid()) - before
    ray.shutdown()
    deadline = time.monotonic() + 30
    while _alive(started, session) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not _alive(started, session), f"processes left behind: {_alive(started, session)}"


@pytest.fixture(scope="module")
def compare():
    return load_recipe("compare.py", "compare_recipe")


@pytest.fixture(scope="module")
def reference(ray_instance, compare, tmp_path_factory) -> runner.RunResult:
    """The tiny SAC run uninterrupted on this module's Ray instance, run once: the curve that the interrupted runs
    of the tests below must end with."""
    config = compare.Run(methods=["sac"], seeds=[0], root=str(tmp_path_factory.mktemp("reference")), **TINY)
    (result,) = runner.run_all(compare.make_specs(config), backend="ray", report=lambda line: None)
    assert result.status == "finished", result
    return result


def _wait_for(condition, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _kill_after_first_checkpoint(folder: Path, key: str) -> int:
    """Waits for the run's first checkpoint, then SIGKILLs the process of its running attempt named by ``key``
    (``"worker_pid"``: the Ray worker; ``"pid"``: the recipe process). Returns the checkpoint's run folder."""

    def running_attempt():
        record = runner.read_attempts(folder)
        attempt = record["attempts"][-1] if record["attempts"] else None
        if attempt is None or "pid" not in attempt or "returncode" in attempt:
            return None
        run_dir = runner.latest_run(folder, "train_sac", checkpointed=True)
        return (attempt, run_dir) if run_dir is not None else None

    attempt, run_dir = _wait_for(running_attempt, 300, f"the first checkpoint in {folder}")
    os.kill(attempt[key], signal.SIGKILL)
    return run_dir


def _curve(run_dir: Path) -> dict:
    summary = json.loads((run_dir / "summary.json").read_text())
    return {key: summary[key] for key in ("frames", "eval_steps", "eval_success_rate", "eval_mean_return")}


def test_a_lost_worker_resumes_from_its_checkpoint_with_the_same_curve(reference, compare, tmp_path):
    """Two copies of the tiny SAC run of ``reference``: its Ray worker killed; its recipe process killed. The two
    victims are retried, resume from their first checkpoint (the same run folder, not a new one) and finish with the
    uninterrupted run's evaluations exactly; the report marks them."""
    roots = {name: tmp_path / name for name in ("worker", "recipe")}
    specs = []
    for name, root in roots.items():
        config = compare.Run(methods=["sac"], seeds=[0], root=str(root), **TINY)
        (spec,) = compare.make_specs(config)
        specs.append(dataclasses.replace(spec, name=f"{name}/{spec.name}"))
    results = {}
    thread = threading.Thread(target=lambda: results.update(
        zip(roots, runner.run_all(specs, backend="ray", max_retries=2, report=lambda line: None), strict=True)))
    killed = {}
    killers = [threading.Thread(target=lambda name=name, spec=spec, key=key: killed.update(
        {name: _kill_after_first_checkpoint(Path(spec.folder), key)}))
        for name, spec, key in (("worker", specs[0], "worker_pid"), ("recipe", specs[1], "pid"))]
    for watcher in [thread, *killers]:
        watcher.start()
    for watcher in [*killers, thread]:
        watcher.join(timeout=600)
    assert not thread.is_alive() and set(killed) == {"worker", "recipe"}
    uninterrupted = _curve(Path(reference.run_dir))
    assert uninterrupted["frames"] == 2400 and uninterrupted["eval_steps"][-1] == 2400
    for name, lost_status in (("worker", "lost"), ("recipe", "killed")):
        result = results[name]
        assert result.status == "finished" and result.attempts == 2, result
        assert Path(result.run_dir) == killed[name]  # resumed in place: one run folder
        attempts = runner.read_attempts(result.folder)["attempts"]
        assert [attempt["status"] for attempt in attempts] == [lost_status, "finished"]
        assert attempts[0]["resumed_from"] is None and attempts[1]["resumed_from"] == str(killed[name])
        assert runner.resume_marks(result.folder) == {"lost_worker": 1, "later_invocation": 0}
        assert _curve(Path(result.run_dir)) == uninterrupted
    assert runner.resume_marks(reference.folder) == {"lost_worker": 0, "later_invocation": 0}

    page = tmp_path / "results.md"  # compare.py's report (files only) through its command line, in this process
    assert run_recipe_cli("compare.py", "report", "--runs", str(roots["worker"]), "--output", str(page)) == 0
    assert "| SAC | 1 | –† |" in page.read_text() and "† resumed after a lost worker" in page.read_text()


def test_the_command_line_joins_a_running_cluster_and_reports(ray_instance, tmp_path):
    """`compare.py run --address <cluster>` runs on the running Ray instance (the attempt records its node), then
    `report` writes the section; a second run of the same command skips the finished run."""
    root = tmp_path / "runs"
    command = [sys.executable, str(REPO / "recipes" / "compare.py"), "run", "--methods", "sac",
               "--seeds", "0", "--root", str(root), "--frames", "sac=720", "--num-cells", "16",
               "--depth", "1", "--eval-episodes", "10", "--address", ray_instance.address_info["address"]]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, check=False)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    assert "finished sac/seed_0 (exit 0" in result.stdout
    attempt = runner.read_attempts(root / "sac" / "seed_0")["attempts"][0]
    assert attempt["ray_node"] == ray_instance.address_info["node_id"]  # this test's instance ran it
    again = subprocess.run(command, capture_output=True, text=True, timeout=600, check=False)
    assert again.returncode == 0 and again.stdout.count("skipped") == 1, again.stdout
    page = tmp_path / "docs" / "results.md"
    page.parent.mkdir()
    assert run_recipe_cli("compare.py", "report", "--runs", str(root), "--output", str(page)) == 0
    text = page.read_text()
    assert "<!-- comparison:cart_stem_contact:start -->" in text and "| SAC | 1 |" in text
    assert (page.parent / "figures" / "cart_stem_contact_learning_curves.png").is_file()


def test_a_run_killed_at_every_attempt_is_lost_after_its_retries(ray_instance, tmp_path):
    """A stand-in recipe that kills itself every time: Ray retries it max_retries times, then the runner reports it
    lost (not failed), with every attempt in attempts.json."""
    script = tmp_path / "always_dies.py"
    script.write_text("import os, signal\nos.kill(os.getpid(), signal.SIGKILL)\n")
    spec = runner.RunSpec(name="dies/seed_0", folder=str(tmp_path / "dies" / "seed_0"), script=str(script), args=())
    (result,) = runner.run_all([spec], backend="ray", max_retries=1, report=lambda line: None)
    assert result.status == "lost" and "no retry left" in result.detail and "RunInterrupted" in result.detail
    attempts = runner.read_attempts(spec.folder)["attempts"]
    assert [attempt["status"] for attempt in attempts] == ["killed", "killed"]


def test_a_signal_to_the_runner_cancels_its_ray_tasks_and_they_stop_with_their_checkpoints(ray_instance, reference,
                                                                                           compare, tmp_path):
    """SIGINT to a runner (`compare.py run`, its own process, on this module's Ray instance) once its tiny SAC run
    has checkpointed: the task reads the stop request in the run folder and stops the recipe (one SIGINT: checkpoint
    written, exit -2), the runner prints `stopped: signal 2 to the runner: 1 of 1 runs stopped` and dies by SIGINT;
    the next call (the old request ignored) resumes the run and finishes it with the uninterrupted run's evaluations.
    The signal goes to the runner's process, never to pytest's: however late it comes, it cannot stop the session."""
    root = tmp_path / "runs"
    config = compare.Run(methods=["sac"], seeds=[0], root=str(root), **TINY)
    (spec,) = compare.make_specs(config)
    frames = TINY["frames"][0]
    command = [sys.executable, str(REPO / "recipes" / "compare.py"), "run", "--methods", "sac", "--seeds", "0",
               "--root", str(root), "--frames", frames, "--eval-episodes", str(TINY["eval_episodes"]),
               "--checkpoint-interval", str(TINY["checkpoint_interval"]), "--num-cells", str(TINY["num_cells"]),
               "--depth", str(TINY["depth"]), "--address", ray_instance.address_info["address"]]
    driver = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: driver.poll() is not None or runner.latest_run(spec.folder, "train_sac", checkpointed=True),
                  300, "the first checkpoint")
        assert driver.poll() is None, driver.communicate()[1][-3000:]  # the runner still runs: the signal is on time
        driver.send_signal(signal.SIGINT)
        stdout, stderr = driver.communicate(timeout=300)
    finally:
        if driver.poll() is None:
            driver.kill()
    assert driver.returncode == -signal.SIGINT, stdout[-2000:] + stderr[-3000:]
    assert "stopped: signal 2 to the runner: 1 of 1 runs stopped" in stderr, stderr[-3000:]
    (attempt,) = runner.read_attempts(spec.folder)["attempts"]
    assert attempt["status"] == "stopped" and attempt["returncode"] == -signal.SIGINT, attempt
    log = (Path(spec.folder) / "log.txt").read_text()
    assert log.count("stopped: signal 2 at ") == 1 and "KeyboardInterrupt" not in log, log[-3000:]
    (result,) = runner.run_all([spec], backend="ray", report=lambda line: None)
    assert result.status == "finished" and runner.resume_marks(spec.folder) == {"lost_worker": 0,
                                                                                   "later_invocation": 1}
    assert _curve(Path(result.run_dir)) == _curve(Path(reference.run_dir))
