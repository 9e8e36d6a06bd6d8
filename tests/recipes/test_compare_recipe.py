"""The comparison runner (recipes/compare.py): tiny runs on the local backend and on a Ray instance of its own,
the report's section per task, the method checks, and the strongest-SAC rule of the ratios."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cgraph_envs
import pytest
from cgraph_envs.cart_stem_contact.study_methods import STUDY_METHODS as CART_ROWS
from cgraph_envs.rod_manipulator.study_methods import STUDY_METHODS as ROD_ROWS
from recipe_loader import load_recipe, run_recipe_cli

from cgraph_trl.errors import ConfigError
from cgraph_trl.experiments import methods
from cgraph_trl.experiments.runner import read_attempts
from cgraph_trl.task import RecipeDefaults

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "recipes" / "compare.py"
TINY = ["--num-cells", "16", "--depth", "1", "--eval-episodes", "10"]


def _run(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=600,
                          check=False, env=env)


def _report(*args: str) -> int:
    """``compare.py report <args>`` through its command line in this process (the runs' report reads files only;
    the subcommands in a real interpreter: ``run`` in each test below)."""
    return run_recipe_cli(SCRIPT.name, "report", *args)


@pytest.mark.slow
def test_run_then_report_writes_the_task_section_beside_others(tmp_path):
    """Two methods for one seed each, 720 env steps, local backend, then the report: both rows, the plot, the page
    kept around the section, another task's section untouched, a second report replaces its own section, and a
    labelled report adds a section of its own."""
    runs = tmp_path / "runs"
    result = _run("run", "--backend", "local", "--methods", "graph-qp", "sac", "--seeds", "0", "--jobs", "2",
                  "--root", str(runs), "--frames", "graph-qp=720", "sac=720", *TINY)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "finished graph-qp/seed_0 (exit 0" in result.stdout and "finished sac/seed_0 (exit 0" in result.stdout
    assert sorted(path.name for path in (runs / "sac" / "seed_0").iterdir()) == ["attempts.json", "log.txt",
                                                                                 "train_sac"]
    page = tmp_path / "docs" / "results.md"
    page.parent.mkdir()
    other = "<!-- comparison:other_task:start -->\n## OtherTask: method comparison\nkept\n" \
            "<!-- comparison:other_task:end -->"
    page.write_text(f"# Results\n\nkept above\n\n{other}\n")
    for _ in range(2):  # a second report replaces its section instead of appending another
        assert _report("--runs", str(runs), "--output", str(page)) == 0
    text = page.read_text()
    assert text.startswith(f"# Results\n\nkept above\n\n{other}\n") and other in text
    assert text.count("<!-- comparison:cart_stem_contact:start -->") == 1
    assert "## CartStemContact: method comparison" in text
    assert "| SAC | 1 |" in text and "| graph + QP | 1 |" in text and "ratio to SAC |" in text
    assert (page.parent / "figures" / "cart_stem_contact_learning_curves.png").is_file()
    assert _report("--runs", str(runs), "--output", str(page), "--label", "gpu") == 0
    both = page.read_text()
    assert both.startswith(text.rstrip()) and both.count("<!-- comparison:cart_stem_contact_gpu:start -->") == 1
    assert "## CartStemContact (gpu): method comparison" in both and "--label gpu`" in both
    assert (page.parent / "figures" / "cart_stem_contact_gpu_learning_curves.png").is_file()


@pytest.mark.slow
def test_stacked_sac_seeds_on_a_ray_instance_of_its_own(tmp_path):
    """Two SAC seeds stacked in one process (--stack 2) on the default backend: the runner starts a local Ray
    instance, stops it, and leaves no process; the report counts the stack as seeds '0.0' and '0.1'."""
    runs = tmp_path / "runs"
    ray_tmp = tempfile.mkdtemp(prefix="rt", dir="/tmp")  # short: Ray's socket paths live under it
    try:
        result = _run("run", "--methods", "sac", "--seeds", "0", "1", "--stack", "2", "--root", str(runs),
                      "--frames", "sac=720", *TINY, env={**os.environ, "RAY_TMPDIR": ray_tmp})
        assert result.returncode == 0, result.stderr[-3000:]
        assert "finished sac/stack_0x2 (exit 0" in result.stdout and (runs / "sac" / "stack_0x2").is_dir()
        assert any(Path(ray_tmp).glob("ray/session_*")), "the run did not go through a Ray instance"
        deadline = time.monotonic() + 20
        while _commands_with(ray_tmp) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert not _commands_with(ray_tmp), f"Ray processes left: {_commands_with(ray_tmp)}"
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    page = tmp_path / "results.md"
    assert _report("--runs", str(runs), "--output", str(page)) == 0
    assert "| SAC | 2 |" in page.read_text()
    curves = json.loads((tmp_path / "figures" / "cart_stem_contact_comparison.json").read_text())
    assert [run["seed"] for run in curves["sac"]] == ["0.0", "0.1"]
    assert curves["sac"][0]["steps"] == [720] and curves["sac"][0]["device"] == "cpu"


@pytest.mark.slow
def test_ctrl_c_stops_the_runs_with_their_checkpoints_and_the_same_command_resumes_them(tmp_path):
    """SIGINT to the runner's process group (a terminal's Ctrl-C) once the first run has checkpointed: the recipe
    gets one SIGINT (its own session: the runner passes the signal on), writes its checkpoint and dies by it; the
    queued run does not start; the runner prints one `stopped:` line and dies by SIGINT. The same command then
    resumes the stopped run and runs the other to the end."""
    import signal

    runs = tmp_path / "runs"
    command = [sys.executable, str(SCRIPT), "run", "--backend", "local", "--methods", "sac", "--seeds", "0", "1",
               "--jobs", "1", "--root", str(runs), "--frames", "sac=2400", "--checkpoint-interval", "600", *TINY]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True)
    deadline = time.monotonic() + 240
    while not list(runs.glob("sac/seed_0/train_sac/*/checkpoint.pt")) and time.monotonic() < deadline:
        assert process.poll() is None, process.communicate()[1][-3000:]
        time.sleep(0.2)
    os.killpg(process.pid, signal.SIGINT)
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == -signal.SIGINT, stdout[-2000:] + stderr[-3000:]
    assert "stopped: signal 2 to the runner: 2 of 2 runs stopped" in stderr and "Traceback" not in stderr, stderr
    assert "stopped sac/seed_0 (exit -2" in stdout and "stopped sac/seed_1" in stdout and "not started" in stdout
    (attempt,) = read_attempts(runs / "sac" / "seed_0")["attempts"]
    assert attempt["status"] == "stopped" and attempt["returncode"] == -signal.SIGINT
    log = (runs / "sac" / "seed_0" / "log.txt").read_text()
    assert log.count("stopped: signal 2 at ") == 1 and "KeyboardInterrupt" not in log, log[-3000:]
    assert not (runs / "sac" / "seed_1").exists() or not list((runs / "sac" / "seed_1").glob("train_sac/*"))
    again = subprocess.run(command, capture_output=True, text=True, timeout=600, check=False)
    assert again.returncode == 0, again.stderr[-3000:]
    _, second = read_attempts(runs / "sac" / "seed_0")["attempts"]
    assert second["status"] == "finished" and second["resumed_from"] and "finished sac/seed_1" in again.stdout


def _commands_with(text: str) -> list[str]:
    """Running (not zombie) processes whose command line holds ``text``."""
    found = []
    for entry in os.listdir("/proc"):
        try:
            state = next(line for line in Path(f"/proc/{entry}/status").read_text().splitlines()
                         if line.startswith("State:"))
            command = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, StopIteration):
            continue
        if text in command and "\tZ" not in state:
            found.append(command[:150])
    return found


def test_methods_the_task_does_not_offer_are_refused_in_one_line(tmp_path, capsys, monkeypatch):
    """graph-expert on CartStemContact (no expert agent): exit 2 and one line naming the reason and the choices;
    a bad --frames item too; --dry-run prints each run's command (the SB3 recipe gets its own network flag). Through
    compare.py's own command line (run_subcommand_cli), in this process."""
    compare = load_recipe("compare.py", "compare_recipe")

    def cli(*args: str) -> tuple[int, str, str]:
        monkeypatch.setattr(sys, "argv", ["compare.py", *args])
        with pytest.raises(SystemExit) as exit_info:
            compare.main()
        out, err = capsys.readouterr()
        return exit_info.value.code, out, err

    code, _, err = cli("run", "--methods", "graph-expert", "--root", str(tmp_path))
    assert code == 2 and "Traceback" not in err and err.count("\n") == 1, err
    assert "offers no external agent 'expert'" in err and "Available: ['sac'" in err
    code, _, err = cli("run", "--frames", "graph=ten", "--root", str(tmp_path))
    assert code == 2 and "--frames takes method=N" in err
    code, _, err = cli("run", "--methods", "graph-turn", "--root", str(tmp_path))  # a RodManipulator study row
    assert code == 2 and "unknown method(s) ['graph-turn'] for task 'cart_stem_contact'; choose from ['sac'" in err
    assert "'graph-upf1'" in err and err.count("\n") == 1
    code, out, _ = cli("list", "--task", "rod_manipulator")
    assert code == 0 and "graph-turn: graph + scripted turn [docs/studies/rod_evaluators_scripted_turn.md]" in out
    assert "sac: SAC\n" in out and "graph-qp: graph + QP (unavailable: " in out and "graph-upf1" not in out
    code, out, err = cli("run", "--dry-run", "--methods", "sac-sb3-terminal", "sb3", "--seeds", "3", "--root",
                         str(tmp_path), "--num-cells", "64", "--depth", "3")
    assert code == 0, err
    assert "train_sac.py --preset sb3 --timeouts-terminal --task cart_stem_contact --seed 3" in out
    assert "--collector.total-frames 250000" in out  # the task's sac_total_frames
    assert "train_sb3_sac.py --task cart_stem_contact --seed 3" in out
    assert "--sac.net-arch 64 64 64" in out
    assert not any(tmp_path.iterdir())


def test_ratios_are_to_the_strongest_sac_row():
    """The smallest median steps to solve; none solving: the smallest median at the lower bar; none reaching it:
    the highest final rolling success."""
    compare = load_recipe("compare.py", "compare_recipe")
    inf = math.inf
    rows = {"sac": {"median": 90_000.0, "lower_median": 30_000.0, "cap": 150_000, "final": 0.9},
            "sac-sb3": {"median": 60_000.0, "lower_median": 40_000.0, "cap": 150_000, "final": 0.95},
            "sb3": {"median": inf, "lower_median": 20_000.0, "cap": 150_000, "final": 0.6}}
    assert compare.strongest(rows, "median")[0] == "sac-sb3"
    assert compare.strongest(rows, "lower_median")[0] == "sb3"
    unsolved = {name: row | {"median": inf} for name, row in rows.items()}
    best, why = compare.strongest(unsolved, "median")
    assert best == "sb3" and "lower bar" in why
    hopeless = {name: row | {"median": inf, "lower_median": inf} for name, row in rows.items()}
    assert compare.strongest(hopeless, "median")[0] == "sac-sb3"
    assert compare.strongest({}, "median") is None
    assert compare.ratio_text(30_000.0, (60_000.0, 150_000)) == "0.50"
    assert compare.ratio_text(30_000.0, (inf, 150_000)) == "< 0.20"
    assert compare.ratio_text(inf, (60_000.0, 150_000)) == "–"


def test_the_last_evaluation_table_lists_goal_classes_in_order_and_the_task_metrics():
    """One row per goal class (in numeric order) and per task metric, the mean over a method's seeds, '–' where a
    method never logged the quantity; no table for a task with neither."""
    compare = load_recipe("compare.py", "compare_recipe")

    class Task:
        name = "fake"
        methods = ()
        metric_names = ("abs_error", "reconfigurations_per_solved_episode")

    def run(**final):
        return {"final": {key.replace("__", "/").replace("_to_", "-"): value for key, value in final.items()}}

    results = {"sac": [run(success_by_goal__90_to_180=0.2, success_by_goal__0_to_90=1.0, abs_error=30.0),
                       run(success_by_goal__90_to_180=0.4, success_by_goal__0_to_90=0.5, abs_error=50.0)],
               "graph-expert": [run(success_by_goal__0_to_90=1.0, abs_error=4.0,
                                    reconfigurations_per_solved_episode=1.5)]}
    lines = compare.final_metric_lines(results, Task)
    rows = [line for line in lines if line.startswith("| ") and not line.startswith("| quantity")]
    assert [row.split(" | ")[0][2:] for row in rows] == [
        "success_by_goal/0-90", "success_by_goal/90-180", "abs_error", "reconfigurations_per_solved_episode"]
    assert rows[0] == "| success_by_goal/0-90 | 0.75 | 1 |" and rows[1] == "| success_by_goal/90-180 | 0.3 | – |"
    assert rows[3].endswith("| – | 1.5 |")
    Task.metric_names = ()
    assert compare.final_metric_lines({"sac": [run(abs_error=1.0)]}, Task) == []


def test_method_availability_follows_the_task_offers():
    """A task without "qp" but with "expert" (and both environments' study rows): graph-qp is refused, graph-expert
    offered (and a default method)."""
    class Task:
        name = "fake"
        methods = CART_ROWS + ROD_ROWS
        internal_agents: dict = {}
        demonstrator = None
        evaluator_rule = None
        external_agents = {"expert": None}
        env_options = None
        gym_id = None
        defaults = RecipeDefaults(total_frames=1_000)

    why = methods.available_methods(Task)
    assert why["graph-qp"] and why["graph-expert"] is None and why["sb3"]
    assert "offers no internal agent 'turn'" in why["graph-turn"]
    assert "has no env option 'clip_angle_reward'" in why["graph-turn-categorical-clipped"]
    assert "offers no demonstrator" in why["sac-sb3-defaults-demo"] and why["graph-expert-demo"]
    Task.demonstrator = object()
    why = methods.available_methods(Task)
    assert why["sac-sb3-defaults-demo"] is None and why["graph-expert-demo"] is None
    Task.internal_agents = {"turn": None}
    why = methods.available_methods(Task)
    assert "offers no Evaluator rule" in why["graph-turn-categorical-rule-warmup"]
    assert "offers no Evaluator rule" in why["graph-expert-categorical-rule-warmup-huber"]
    assert "offers no Evaluator rule" in why["graph-upf1-rule-warmup"]
    Task.evaluator_rule = object()
    why = methods.available_methods(Task)
    assert why["graph-turn-categorical-rule-warmup"] is None
    assert why["graph-expert-categorical-rule-warmup-huber"] is None and why["graph-upf1-rule-warmup"] is None
    assert methods.default_methods(Task) == ["sac", "graph", "graph-expert"]
    caps = methods.default_frames(Task)
    assert caps["graph-expert"] == 1_000 and caps["sac"] == 250_000
    with pytest.raises(ConfigError, match="graph-qp"):
        methods.check_methods(Task, ["sac", "graph-qp"])


def test_the_transfer_table_is_labelled_from_the_task(tmp_path):
    """The transfer rows come from a graph run's summary.json, labelled by the task's transfer_swaps and node
    names."""
    compare = load_recipe("compare.py", "compare_recipe")
    run = tmp_path / "graph" / "seed_0" / "train_graph" / "20261216-000000"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"transfer_episodes": 1000}))
    transfer = {"learned": {"mean_return": -6.8, "return_change_percent": 0.0},
                "qp_node_1": {"return_change_percent": 0.11}, "qp_nodes_0_2": {"return_change_percent": 6.2},
                "qp_all_nodes": {"return_change_percent": -6.31}}
    (run / "summary.json").write_text(json.dumps({"seed": 0, "frames": 100_080, "final_success_rate": 0.41,
                                                  "transfer": transfer}))
    lines = compare.transfer_lines(tmp_path, cgraph_envs.make_task("cart_stem_contact"))
    assert "| qp in node 1 (free) | +0.11 % | +0.11 % | 0.11 % |" in lines
    assert "| qp in nodes 0 (left), 2 (right) | +6.20 % | +6.20 % | 6.20 % |" in lines
    assert "| qp in every node | -6.31 % | -6.31 % | 6.31 % |" in lines
    assert "| (trained env steps; own success rate) | 100,080; 0.41 | | |" in lines


def test_graph_upf1_is_the_graph_method_at_one_update_per_env_step():
    """The row the comparison needs at SB3's update ratio: every agent learned, 1 gradient step per env step."""
    compare = load_recipe("compare.py", "compare_recipe")
    task = cgraph_envs.make_task("cart_stem_contact")
    _, graph = compare.method_args(task, "graph", [0], frames=600)
    script, upf1 = compare.method_args(task, "graph-upf1", [0], frames=600)
    assert script == "recipes/train_graph.py" and compare.methods_for(task)["graph-upf1"].family == "graph"
    assert set(upf1) - set(graph) == {"--optim.updates-per-frame", "1"}
    assert upf1[upf1.index("--optim.updates-per-frame") + 1] == "1" and "--optim.updates-per-frame" not in graph


def test_graph_methods_stack_where_their_agents_read_no_node_number():
    """--stack 5 over five seeds: SAC and the graph methods with SAC external agents become one process (the
    recipe's --stack 5), the Evaluator-rule method and RodManipulator's expert options stay one process per seed
    (its graph with SAC external agents stacks)."""
    compare = load_recipe("compare.py", "compare_recipe")
    specs = compare.make_specs(compare.Run(methods=["sac", "graph-qp-upf1", "graph-upf1", "graph-upf1-rule-warmup"],
                                           seeds=[0, 1, 2, 3, 4], stack=5, backend="local"))
    by_method = {}
    for spec in specs:
        by_method.setdefault(spec.name.split("/")[0], []).append(spec)
    for method in ("sac", "graph-qp-upf1", "graph-upf1"):
        spec, = by_method[method]
        assert spec.name == f"{method}/stack_0x5" and spec.args[spec.args.index("--stack") + 1] == "5"
    assert [spec.name for spec in by_method["graph-upf1-rule-warmup"]] == [
        f"graph-upf1-rule-warmup/seed_{seed}" for seed in range(5)]
    assert all("--stack" not in spec.args for spec in by_method["graph-upf1-rule-warmup"])
    rod = compare.make_specs(compare.Run(task="rod_manipulator", methods=["graph", "graph-expert", "graph-turn"],
                                         seeds=[0, 1], stack=2, backend="local"))
    assert sorted(spec.name for spec in rod) == ["graph-expert/seed_0", "graph-expert/seed_1", "graph-turn/seed_0",
                                                 "graph-turn/seed_1", "graph/stack_0x2"]


def test_study_rows_live_with_their_task_and_the_kit_rows_name_no_environment():
    """Each environment's study rows are its task's alone, each on a study page of that environment; the kit's rows
    name no study page, env option or agent of an environment (only the kit's generic qp and expert kinds)."""
    tasks = {name: cgraph_envs.make_task(name) for name in ("cart_stem_contact", "rod_manipulator")}
    assert tasks["cart_stem_contact"].methods == CART_ROWS and tasks["rod_manipulator"].methods == ROD_ROWS
    for (name, task), prefix, (other_name, other) in zip(tasks.items(), ("cart_", "rod_"), reversed(tasks.items()),
                                                            strict=True):
        assert all(method.study.startswith(prefix) and (REPO / "docs" / "studies" / method.study).is_file()
                   for method in task.methods), name
        offered = methods.methods_for(other)
        assert not [method.name for method in task.methods if method.name in offered], (name, other_name)
        assert set(methods.default_methods(task)) <= {method.name for method in methods.PAPER_METHODS}
    facts = {field.name for task in tasks.values() for field in dataclasses.fields(task.env_options)}
    facts |= {agent for task in tasks.values() for agent in (*task.internal_agents, *task.external_agents)}
    facts -= {"qp", "expert"}
    assert "turn" in facts and "distance_term" in facts
    for method in methods.METHOD_TABLE:
        words = {word for flag in method.flags for word in flag.split("=")} | set(method.needs or ())
        assert method.study is None and not words & facts, method
    with pytest.raises(ConfigError, match=r"redefines the kit's method\(s\) \['sac'\]"):
        methods.methods_for(dataclasses.replace(tasks["cart_stem_contact"], methods=(
            dataclasses.replace(methods.PAPER_METHODS[0], study="cart_sb3_sac.md"),)))
