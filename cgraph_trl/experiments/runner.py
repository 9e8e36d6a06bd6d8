"""Run many recipe command lines (seeds, methods, sweep trials) on Ray or on a local process pool, and survive a
lost worker by resuming the run from its last checkpoint.

A run is a :class:`RunSpec`: a recipe script of the repository with its flags, and a run folder that is fixed by
the caller for a (method, seed) pair, e.g. ``<root>/<method>/seed_<k>/``. The recipe writes its own timestamped
folder under it (``<folder>/<recipe>/<timestamp>/``: config.json, TensorBoard events, checkpoint.pt,
summary.json), so ``tensorboard --logdir <root>`` shows every run of a sweep. The recipe stays a subprocess: the
runner changes nothing in it and only adds ``--resume <its folder>`` when that folder already holds a checkpoint.

:func:`execute` is what runs on a worker (a Ray task, or a thread of the local pool). It records every attempt in
``<folder>/attempts.json`` (host, Ray node, worker and recipe process ids, resumed-from folder, exit status) and
appends the recipe's output to ``<folder>/log.txt``. A retried attempt (the Ray worker died: Ray's
``max_retries``; or the recipe process was killed by a signal that the runner did not send:
``retry_exceptions=[RunInterrupted]``) finds the latest checkpointed run folder and resumes it, so the run
continues its curve instead of starting again. The recipe process is started with ``PR_SET_PDEATHSIG`` (Linux): it
dies with the worker that launched it, so a retry never races an orphan in the same folder.

:func:`run_all` submits every spec to one backend and returns one :class:`RunResult` each:
- ``"ray"``: one Ray task per run, with ``num_cpus`` / ``num_gpus`` from the spec (fractional GPUs share a card
  between stacked-seed processes). ``address=None`` starts a local Ray instance of ``jobs x cpus`` CPUs and stops
  it at the end; an address (``"auto"``, ``"<head>:6379"``, ``"ray://..."``) joins a running cluster. An already
  initialised Ray (a test's) is used as it is and left running.
- ``"local"``: ``jobs`` threads of this process, each running :func:`execute` (the same retry rule, no Ray).

A signal to the runner (SIGINT or SIGTERM: Ctrl-C, ``kill``, a scheduler's preemption) stops the runs, not the
runner alone: each recipe gets one SIGINT (its process has a session of its own, so a terminal's Ctrl-C reaches it
only through the runner), stops at its next batch boundary with its checkpoint written, nothing new starts or is
retried, and :func:`run_all` raises ``TrainingStopped``; a second signal kills the recipes at once. The requests
travel as a file in each run folder (:data:`STOP_FILE`), so a Ray task on another node reads them as a local thread
does. Running the same command again resumes the runs.

This module names no environment and no method: the callers (``recipes/compare.py``, ``recipes/sweep.py``) build
the specs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from cgraph_trl.experiments.extras import require_extra
from cgraph_trl.stopping import on_stop_signals

__all__ = [
    "ATTEMPTS_FILE",
    "RunInterrupted",
    "RunResult",
    "RunSpec",
    "StopRule",
    "execute",
    "kit_checkout",
    "latest_run",
    "read_attempts",
    "read_evaluations",
    "resume_marks",
    "run_all",
]

ATTEMPTS_FILE = "attempts.json"
LOG_FILE = "log.txt"
STOP_FILE = "stop.json"
"""A run folder's stop request from its runner (:class:`RunnerStop`)."""


@dataclasses.dataclass(frozen=True)
class StopRule:
    """Early stop of a hopeless run: at its first evaluation at or past ``at_frames`` training env steps, stop it
    when the mean success rate of its last ``window`` evaluations is below ``below``.

    Attributes:
        at_frames: Training env steps of the decision (e.g. half the run's cap).
        below: The bar: a run under it is stopped (its events and last checkpoint are kept).
        window: Evaluations averaged (fewer when fewer were made).
        poll_s: Seconds between two reads of the run's TensorBoard events.
    """

    at_frames: int
    below: float
    window: int = 8
    poll_s: float = 10.0


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run: a recipe command line and its fixed folder.

    Attributes:
        name: Shown in the progress lines and used as the Ray task name (e.g. ``"sac/seed_0"``).
        folder: The run's own folder (absolute, on storage that every worker sees); the recipe gets
            ``--logger.root <folder>``.
        script: The recipe, relative to the repository root (``"recipes/train_sac.py"``) or absolute.
        args: Its flags (without ``--logger.root`` and ``--resume``, which the runner adds).
        cpus: CPUs the run holds (Ray ``num_cpus``); the recipe gets ``OMP_NUM_THREADS = max(1, int(cpus))``.
        gpus: GPUs the run holds (Ray ``num_gpus``, fractional to share a card; Ray sets ``CUDA_VISIBLE_DEVICES``,
            so ``--env.device cuda:0`` is the card it was given). The local backend assigns none.
        nice: Niceness added to the recipe process (a shared machine).
        stop: Early stop of a hopeless run, or None.
        repo: The repository root the script is relative to (the driver's); a worker where it does not exist uses
            its own installed checkout (:func:`kit_checkout`).
    """

    name: str
    folder: str
    script: str
    args: tuple[str, ...]
    cpus: float = 1.0
    gpus: float = 0.0
    nice: int = 0
    stop: StopRule | None = None
    repo: str = ""

    @property
    def recipe(self) -> str:
        """The recipe's run-folder name (its file stem: ``<folder>/<recipe>/<timestamp>/``)."""
        return Path(self.script).stem


@dataclasses.dataclass(frozen=True)
class RunResult:
    """How a run ended.

    Attributes:
        name: The spec's name.
        folder: The spec's folder.
        status: ``"finished"`` (exit 0), ``"failed"`` (a non-zero exit: not retried), ``"stopped-early"`` (the stop
            rule), ``"time-limit"`` (the deadline), ``"stopped"`` (a signal to the runner), ``"skipped"`` (already
            finished), or ``"lost"`` (no attempt left; set by :func:`run_all`).
        returncode: The recipe's exit status of the last attempt (negative: killed by that signal).
        attempts: Attempts made in this invocation (1 without a fault).
        run_dir: The recipe's run folder, or None.
        detail: One line on a failure or a stop.
    """

    name: str
    folder: str
    status: str
    returncode: int | None
    attempts: int
    run_dir: str | None
    detail: str = ""


class RunnerStop:
    """The signal handler of :func:`run_all` (SIGINT or SIGTERM: Ctrl-C, ``kill``, a scheduler's preemption): it
    writes a stop request into every run's folder (:data:`STOP_FILE`, tagged with the invocation), which the run's
    :func:`execute` reads at its next poll wherever it runs (a thread here or a Ray task on another node: the
    folders are on storage every worker sees). At the first signal each recipe gets one SIGINT and stops at its next
    batch boundary with its checkpoint written, and no run starts or is retried; a second signal asks for SIGKILL.

    Attributes:
        signum: The first signal, or None while none came.
        force: A second signal came.
    """

    def __init__(self, folders: Sequence[str], invocation: str) -> None:
        self.folders, self.invocation = list(folders), invocation
        self.signum: int | None = None
        self.force = False

    def __call__(self, signum: int, frame: Any = None) -> None:
        """The signal handler."""
        if self.signum is None:
            self.signum = signum
        else:
            self.force = True
        request = json.dumps({"invocation": self.invocation, "signum": self.signum, "force": self.force})
        for folder in self.folders:
            Path(folder).mkdir(parents=True, exist_ok=True)
            (Path(folder) / STOP_FILE).write_text(request)


def _stop_request(folder: Path, invocation: str) -> dict[str, Any] | None:
    """The stop request of this invocation in ``folder`` ({"signum", "force"}), or None; another invocation's
    (a stopped runner's, read by the next one) is ignored."""
    try:
        request = json.loads((folder / STOP_FILE).read_text())
    except (OSError, ValueError):
        return None
    return request if request.get("invocation") == invocation else None


class RunInterrupted(RuntimeError):
    """The recipe process was killed by a signal the runner did not send (its worker lost it): retry and resume."""


# ---------------------------------------------------------------------------------------------- run folders
def kit_checkout() -> Path:
    """The repository root of the installed kit (an editable install: ``pip install -e .``), found without
    importing it (on a Ray worker this module arrives by value)."""
    import importlib.util

    spec = importlib.util.find_spec("cgraph_trl")
    if spec is None or spec.origin is None:
        raise FileNotFoundError("the kit is not installed here: pip install -e . from a checkout")
    return Path(spec.origin).resolve().parents[1]


def latest_run(folder: str | Path, recipe: str, *, checkpointed: bool = False) -> Path | None:
    """The newest ``<folder>/<recipe>/<timestamp>/`` (with a ``checkpoint.pt`` if ``checkpointed``), or None.
    Timestamps sort by name (a same-second suffix ``-1`` sorts after its base)."""
    base = Path(folder) / recipe
    if not base.is_dir():
        return None
    runs = sorted((path for path in base.iterdir() if path.is_dir() and (path / "config.json").is_file()),
                  key=lambda path: (path.name.split("-")[:2], len(path.name), path.name))
    if checkpointed:
        runs = [path for path in runs if (path / "checkpoint.pt").is_file()]
    return runs[-1] if runs else None


def read_attempts(folder: str | Path) -> dict[str, Any]:
    """The run folder's attempt record (``{"name", "attempts": [...]}``; empty when there is none)."""
    path = Path(folder) / ATTEMPTS_FILE
    if not path.is_file():
        return {"attempts": []}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return {"attempts": []}


def _write_attempts(folder: Path, record: dict[str, Any]) -> None:
    temporary = folder / (ATTEMPTS_FILE + ".tmp")
    temporary.write_text(json.dumps(record, indent=1))
    temporary.replace(folder / ATTEMPTS_FILE)


def resume_marks(folder: str | Path) -> dict[str, int]:
    """How often the run in ``folder`` was resumed from a checkpoint: ``"lost_worker"`` (an attempt of the same
    invocation was lost: its worker or recipe process died) and ``"later_invocation"`` (a later ``run`` of the
    runner continued a run stopped by a time limit or an interrupted runner)."""
    attempts = read_attempts(folder)["attempts"]
    marks = {"lost_worker": 0, "later_invocation": 0}
    for previous, attempt in zip(attempts, attempts[1:], strict=False):
        if not attempt.get("resumed_from"):
            continue
        same = attempt.get("invocation") == previous.get("invocation")
        marks["lost_worker" if same and previous.get("status") in ("lost", "killed") else "later_invocation"] += 1
    return marks


def read_evaluations(run_dir: str | Path) -> dict[str, dict[str, list]]:
    """The evaluation scalars of one recipe run folder, from its TensorBoard events (purged steps of a resumed run
    dropped): ``{prefix: {"steps", "success", "returns", "wall_times", "final"}}`` with prefix ``"eval"``, or
    ``"eval/group_<g>"`` for each run of a stacked process; ``"final"`` maps every other scalar under the prefix
    (``success_by_goal/<class>``, the task's episode metrics) to its last value. Empty when nothing was logged yet."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    accumulator.Reload()
    scalars = accumulator.Tags().get("scalars", [])
    groups = sorted(int(tag.split("/")[1].split("_")[1]) for tag in scalars
                    if tag.startswith("eval/group_") and tag.endswith("/success_rate"))
    prefixes = [f"eval/group_{group}" for group in groups] if groups else ["eval"]
    curves = {}
    for prefix in prefixes:
        if f"{prefix}/success_rate" not in scalars:
            continue
        success = accumulator.Scalars(f"{prefix}/success_rate")
        returns = {event.step: event.value for event in accumulator.Scalars(f"{prefix}/mean_return")} \
            if f"{prefix}/mean_return" in scalars else {}
        curves[prefix] = {"steps": [event.step for event in success], "success": [event.value for event in success],
                          "returns": [returns.get(event.step, float("nan")) for event in success],
                          "wall_times": [event.wall_time for event in success],
                          "final": {tag[len(prefix) + 1:]: accumulator.Scalars(tag)[-1].value for tag in scalars
                                    if tag.startswith(prefix + "/") and not tag.startswith(prefix + "/group_")}}
    return curves


# ---------------------------------------------------------------------------------------------- one run
def _die_with_parent(nice: int) -> Callable[[], None]:
    """The child's pre-exec hook: SIGKILL when the launching thread's process dies (Linux), SIGINT's default
    action back (a runner started in the background, `nohup ... &`, ignores SIGINT and its children would inherit
    that, so the time limit's SIGINT would go unheard until the SIGKILL), then the niceness."""

    def hook() -> None:
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        if sys.platform.startswith("linux"):
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if nice:
            os.nice(nice)

    return hook


def _now() -> str:
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")


def _stop_decision(run_dir: Path | None, rule: StopRule) -> tuple[bool, str] | None:
    """None before the decision step; else (stop?, why) from the run's events."""
    if run_dir is None:
        return None
    try:
        curves = read_evaluations(run_dir).get("eval")
    except Exception:  # noqa: BLE001 (an events file being written: read it again at the next poll)
        return None
    if not curves:
        return None
    steps, success = curves["steps"], curves["success"]
    index = next((i for i, step in enumerate(steps) if step >= rule.at_frames), None)
    if index is None:
        return None
    window = success[max(0, index + 1 - rule.window):index + 1]
    mean = sum(window) / len(window)
    why = (f"mean success {mean:.3f} of the {len(window)} evaluations up to step {steps[index]:,} "
           f"{'<' if mean < rule.below else '>='} {rule.below}")
    return mean < rule.below, why


def execute(spec: RunSpec, *, invocation: str = "", deadline: float | None = None, poll_s: float = 1.0,
            on_ray: bool = False, grace_s: float = 60.0) -> RunResult:
    """Runs (or resumes) one run to its end; the function a Ray task or a local thread runs.

    Args:
        spec: The run.

    Keyword Args:
        invocation: An id of the runner's invocation (attempts of one invocation are retries).
        deadline: Unix time after which the recipe is stopped (SIGINT, then SIGKILL) and the run reported as
            ``"time-limit"``; None: no limit.
        poll_s: Seconds between two checks of the deadline.
        on_ray: Running as a Ray task (the attempt records the Ray node's id).
        grace_s: Seconds a stopped recipe (the deadline, the stop rule, a stop request of the runner in the run's
            :data:`STOP_FILE`) gets to write its checkpoint after its SIGINT, before SIGKILL; a forced stop request
            (the runner's second signal) kills at once.

    Raises:
        RunInterrupted: The recipe was killed by a signal the runner did not send (retry: it resumes).
    """
    folder = Path(spec.folder)
    folder.mkdir(parents=True, exist_ok=True)
    if deadline is not None and time.time() > deadline:
        return RunResult(spec.name, str(folder), "time-limit", None, 0, None, "not started before the time limit")
    request = _stop_request(folder, invocation)
    if request is not None:
        return RunResult(spec.name, str(folder), "stopped", None, 0, None,
                         f"not started: signal {request['signum']} to the runner")
    record = read_attempts(folder)
    attempts = record["attempts"]
    if attempts and "returncode" not in attempts[-1]:
        attempts[-1]["status"] = "lost"  # its worker died before it could write its end
    resumed = latest_run(folder, spec.recipe, checkpointed=True)
    repo = Path(spec.repo) if spec.repo and (Path(spec.repo) / spec.script).is_file() else kit_checkout()
    script = Path(spec.script) if Path(spec.script).is_absolute() else repo / spec.script
    if not script.is_file():
        raise FileNotFoundError(f"{spec.name}: no recipe {script} (install the kit from a checkout: pip install -e .)")
    command = [sys.executable, str(script), *spec.args, "--logger.root", str(folder)]
    if resumed is not None:
        command += ["--resume", str(resumed)]
    attempt = {"attempt": len(attempts) + 1, "invocation": invocation, "host": socket.gethostname(),
               "worker_pid": os.getpid(), "started": _now(), "resumed_from": str(resumed) if resumed else None,
               "command": command}
    if on_ray:
        import ray

        attempt["ray_node"] = ray.get_runtime_context().get_node_id()
    attempts.append(attempt)
    record.update(name=spec.name, attempts=attempts)
    threads = str(max(1, int(spec.cpus)))
    env = {**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}
    with open(folder / LOG_FILE, "a") as log:
        log.write(f"=== {spec.name}: attempt {attempt['attempt']} on {attempt['host']} at {attempt['started']}"
                  f"{f', resumed from {resumed}' if resumed else ''}\n")
        log.flush()
        # a session of its own: a terminal's Ctrl-C reaches the runner alone, which passes one SIGINT on (a second
        # one would interrupt the recipe before its checkpoint)
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=str(repo),
                                   preexec_fn=_die_with_parent(spec.nice), start_new_session=True)
    attempt["pid"] = process.pid
    _write_attempts(folder, record)
    status, detail, next_check = None, "", time.monotonic() + (spec.stop.poll_s if spec.stop else 0.0)
    signalled = None  # when the recipe got its SIGINT
    while True:
        try:
            returncode = process.wait(timeout=poll_s)
            break
        except subprocess.TimeoutExpired:
            pass
        request = _stop_request(folder, invocation)
        if status is None and request is not None:
            status, detail = "stopped", f"stopped by signal {request['signum']} to the runner"
        if status is None and deadline is not None and time.time() > deadline:
            status, detail = "time-limit", "stopped at the runner's time limit"
        if status is None and spec.stop is not None and time.monotonic() >= next_check:
            next_check = time.monotonic() + spec.stop.poll_s
            decision = _stop_decision(latest_run(folder, spec.recipe), spec.stop)
            if decision is not None:
                stop, why = decision
                attempt["stop_rule"] = why
                if stop:
                    status, detail = "stopped-early", why
                else:
                    spec = dataclasses.replace(spec, stop=None)  # decided: the run goes on to its end
        if status is not None and signalled is None:
            # the trainer stops at its next batch boundary and writes its checkpoint (a large run's takes seconds),
            # so the next call resumes from there
            with contextlib.suppress(ProcessLookupError):
                process.send_signal(signal.SIGINT)
            signalled = time.monotonic()
        elif signalled is not None and (time.monotonic() - signalled > grace_s
                                        or (request is not None and request["force"])):
            process.kill()
    if status is None:
        status = "finished" if returncode == 0 else "failed" if returncode > 0 else "killed"
        if status == "failed":
            detail = f"exit {returncode}: see {folder / LOG_FILE}"
        elif status == "killed":
            detail = f"the recipe process was killed by signal {-returncode}"
    attempt.update(ended=_now(), returncode=returncode, status=status)
    if detail:
        attempt["detail"] = detail
    _write_attempts(folder, record)
    if status == "killed":
        raise RunInterrupted(f"{spec.name}: {detail}")
    run_dir = latest_run(folder, spec.recipe)
    return RunResult(spec.name, str(folder), status, returncode, _attempts_of(record, invocation),
                     str(run_dir) if run_dir else None, detail)


def _attempts_of(record: dict[str, Any], invocation: str) -> int:
    return sum(1 for attempt in record["attempts"] if attempt.get("invocation") == invocation)


# ---------------------------------------------------------------------------------------------- many runs
def _execute_with_retries(spec: RunSpec, *, invocation: str, deadline: float | None, max_retries: int) -> RunResult:
    """The local backend's retry rule (Ray's ``retry_exceptions=[RunInterrupted]`` without Ray); a stopped runner
    retries nothing (:func:`execute` does not start a run after a stop request)."""
    for _ in range(max_retries + 1):
        try:
            return execute(spec, invocation=invocation, deadline=deadline)
        except RunInterrupted as error:
            detail = str(error)
    return RunResult(spec.name, spec.folder, "lost", None, _attempts_of(read_attempts(spec.folder), invocation),
                     None, f"no retry left: {detail}")


def run_all(specs: Sequence[RunSpec], *, backend: str = "ray", jobs: int = 2, address: str | None = None,
            max_retries: int = 3, time_limit: float | None = None, rerun_finished: bool = False,
            report: Callable[[str], None] = print) -> list[RunResult]:
    """Runs every spec to its end on ``backend`` (``"ray"`` or ``"local"``); returns their results in the specs'
    order. ``jobs``: runs at once on this machine (the local pool's threads; a local Ray instance gets
    ``jobs x max(cpus)`` CPUs); with ``address`` the cluster's resources decide. ``max_retries``: attempts after
    the first for a run whose worker or recipe process died. ``time_limit``: seconds after which unfinished runs are
    stopped (their events and last checkpoint are kept; a later call resumes them). A run whose folder already
    holds a finished run (its summary.json) is skipped unless ``rerun_finished`` (then it is resumed: a finished
    run resumes without training). ``report`` gets one line per event (submitted, finished, failed...)."""
    if backend not in ("ray", "local"):
        raise ValueError(f"backend must be 'ray' or 'local', got {backend!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be a positive integer, got {jobs!r}")
    if len({spec.folder for spec in specs}) != len(specs):
        raise ValueError("two runs share a folder: every (method, seed) needs its own")
    invocation = f"{socket.gethostname()}:{os.getpid()}:{time.time():.3f}"
    deadline = time.time() + time_limit if time_limit is not None else None
    start = time.monotonic()
    results: dict[str, RunResult] = {}

    def finished(result: RunResult) -> None:
        results[result.folder] = result
        extra = f", {result.attempts} attempts" if result.attempts > 1 else ""
        code = "" if result.returncode is None else f"exit {result.returncode}, "
        report(f"{result.status} {result.name} ({code}{time.monotonic() - start:.0f} s{extra})"
               + (f": {result.detail}" if result.detail else ""))

    todo = []
    for spec in specs:
        done_before = latest_run(spec.folder, spec.recipe)
        if not rerun_finished and done_before is not None and (done_before / "summary.json").is_file():
            results[spec.folder] = RunResult(spec.name, spec.folder, "skipped", None, 0, str(done_before),
                                             f"finished before ({done_before / 'summary.json'}); delete "
                                             f"{spec.folder} to run it again")
            report(f"skipped {spec.name}: {results[spec.folder].detail}")
        else:
            todo.append(spec)
    stop = RunnerStop([spec.folder for spec in todo], invocation)
    with on_stop_signals(stop):
        if backend == "local":
            _run_local(todo, jobs=jobs, invocation=invocation, deadline=deadline, max_retries=max_retries,
                       finished=finished, report=report)
        elif todo:
            _run_ray(todo, jobs=jobs, address=address, invocation=invocation, deadline=deadline,
                     max_retries=max_retries, finished=finished, report=report)
    if stop.signum is not None:
        from cgraph_trl.errors import TrainingStopped  # the driver's side only: the kit's import loads torch

        stopped = sum(result.status == "stopped" for result in results.values())
        raise TrainingStopped(f"signal {stop.signum} to the runner: {stopped} of {len(specs)} runs stopped with "
                              "their checkpoints; the same command resumes them", stop.signum)
    return [results[spec.folder] for spec in specs]


def _run_local(todo: Sequence[RunSpec], *, jobs: int, invocation: str, deadline: float | None, max_retries: int,
               finished: Callable[[RunResult], None], report: Callable[[str], None]) -> None:
    """:func:`run_all`'s local backend: ``jobs`` threads of this process, each running :func:`execute`."""
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {}
        for spec in todo:
            futures[pool.submit(_execute_with_retries, spec, invocation=invocation, deadline=deadline,
                                max_retries=max_retries)] = spec
            report(f"submitted {spec.name}")
        for future in as_completed(futures):
            spec = futures[future]
            try:
                finished(future.result())
            except Exception as error:  # noqa: BLE001 (reported, the other runs go on)
                finished(RunResult(spec.name, spec.folder, "failed", None, 1, None, f"{type(error).__name__}: {error}"))


def _run_ray(todo: Sequence[RunSpec], *, jobs: int, address: str | None, invocation: str, deadline: float | None,
             max_retries: int, finished: Callable[[RunResult], None], report: Callable[[str], None]) -> None:
    """:func:`run_all`'s Ray backend: one task per run (each reads the runner's stop requests from its run folder
    like a local thread).

    Raises:
        MissingExtraError: Ray is not installed (the extra ``[ray]``; the local backend needs none).
    """
    ray = require_extra("ray", needed_by="the runner's Ray backend (--backend ray; --backend local needs no Ray)")

    started_here = not ray.is_initialized()
    if started_here:
        if address is None:
            cpus = jobs * max(1, max(spec.cpus for spec in todo))
            ray.init(address="local", num_cpus=int(cpus), include_dashboard=False, log_to_driver=False,
                     logging_level="WARNING")
        else:
            ray.init(address=address, log_to_driver=False, logging_level="WARNING")
    try:
        # The workers get this module by value: they need no import of the kit (cgraph_trl's package import
        # loads torch and torchrl, seconds per worker), only the standard library and, for a stop rule,
        # tensorboard.
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
        task = ray.remote(execute)
        pending = {}
        for spec in todo:
            ref = task.options(num_cpus=spec.cpus, num_gpus=spec.gpus, max_retries=max_retries,
                               retry_exceptions=[RunInterrupted], name=spec.name).remote(
                spec, invocation=invocation, deadline=deadline, on_ray=True)
            pending[ref] = spec
            report(f"submitted {spec.name}")
        while pending:
            # a timeout, so that the runner's signal handler runs: Python runs handlers between bytecodes, not
            # inside a blocking call
            done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            if not done:
                continue
            spec = pending.pop(done[0])
            try:
                finished(ray.get(done[0]))
            except ray.exceptions.RayError as error:
                cause = getattr(error, "cause", None)
                lost = not isinstance(error, ray.exceptions.RayTaskError) or isinstance(cause, RunInterrupted)
                reason = str(cause if cause is not None else error).strip().splitlines() or [type(error).__name__]
                finished(RunResult(spec.name, spec.folder, "lost" if lost else "failed", None,
                                   _attempts_of(read_attempts(spec.folder), invocation), None,
                                   f"{'no retry left: ' if lost else ''}{type(cause or error).__name__}: "
                                   f"{reason[-1][:300]}"))
    finally:
        if started_here:
            ray.shutdown()
