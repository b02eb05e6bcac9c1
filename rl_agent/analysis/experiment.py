"""``ros2 run rl_agent experiment GRID.yaml``: algorithms × intrinsic methods × tasks ×
seeds from one YAML file, run in parallel processes, resumable, then the report.

```yaml
out: experiments/stab          # grid directory: one run directory per combination
algorithms: [trpo, ppo]
intrinsic: [none, prediction_error]
tasks: [CartpoleStabShort-v0]
seeds: [0, 1]
epochs: 20
parallel: 2                    # training processes at once (default 2)
plants: 2                      # in-process plants per run (transport local)
train: {intrinsic_scale: 0.5}  # extra train parameters for every run (optional)
config: {trpo: {delta: 0.02}}  # config overrides per algorithm (optional)
```
Each combination runs ``ros2 run rl_agent train … -p transport:=local``. A run whose
metrics already hold ``epochs`` epochs is skipped; any other (never started, killed,
crashed) is started again and resumes from its checkpoint; a failing run is retried once.
One status line per change shows the grid's progress; the report goes to ``<out>/report``.
Before anything is written, one pending run of each algorithm and intrinsic method is
checked by the train node itself (``-p check:=true``): a bad config override or train
parameter stops the grid with the train node's message.
"""
import itertools
import os
from concurrent.futures import ThreadPoolExecutor
import re
import subprocess
import sys
import threading
import time

import yaml

from cartpole_sim import tasks
from cartpole_sim.ros_common.launch import ros2_command, start_child
from rl_agent import config as configs
from rl_agent.analysis.report import load_run, write_report
from rl_agent.intrinsic import INTRINSIC_CHOICES
from rl_agent.run_dir import RunDir

GRID_KEYS = {"out": str, "algorithms": list, "intrinsic": list, "tasks": list, "seeds": list,
             "epochs": int, "parallel": int, "plants": int, "train": dict, "config": dict}
REQUIRED = ("out", "algorithms", "tasks", "seeds", "epochs")
EPOCH_LINE = re.compile(r"^epoch (\d+)/(\d+)")
RETRIES = 1


class GridError(ValueError):
    pass


def load_grid(path):
    """The validated grid of a YAML file; GridError naming the file and key otherwise."""
    try:
        with open(path, encoding="utf-8") as handle:
            grid = yaml.safe_load(handle)
    except OSError as error:
        raise GridError(f"{path}: cannot read: {error.strerror}") from None
    except yaml.YAMLError as error:
        raise GridError(f"{path}: not valid YAML: {error}") from None
    if not isinstance(grid, dict):
        raise GridError(f"{path}: expected a mapping with keys {', '.join(GRID_KEYS)}")
    for key, value in grid.items():
        if key not in GRID_KEYS:
            raise GridError(f"{path}: unknown key '{key}' (valid: {', '.join(GRID_KEYS)})")
        if not isinstance(value, GRID_KEYS[key]) or isinstance(value, bool):
            raise GridError(f"{path}: key '{key}' must be a {GRID_KEYS[key].__name__}")
    missing = [k for k in REQUIRED if k not in grid]
    if missing:
        raise GridError(f"{path}: missing key(s) {', '.join(missing)}")
    grid.setdefault("intrinsic", ["none"])
    grid.setdefault("parallel", 2)
    grid.setdefault("plants", 2)
    grid.setdefault("train", {})
    grid.setdefault("config", {})
    choices = {"algorithms": configs.ALGORITHMS, "tasks": tuple(tasks.TASKS),
               "intrinsic": INTRINSIC_CHOICES}
    for key, valid in choices.items():
        for value in grid[key]:
            if value not in valid:
                raise GridError(f"{path}: {key} has {value!r}; valid: {', '.join(valid)}")
    for key in ("algorithms", "intrinsic", "tasks", "seeds"):
        repeated = sorted({str(v) for v in grid[key] if grid[key].count(v) > 1})
        if repeated:       # the same cell twice would be two writers of one run directory
            raise GridError(f"{path}: {key} lists {', '.join(repeated)} more than once")
    if grid["epochs"] < 1 or grid["parallel"] < 1 or grid["plants"] < 1:
        raise GridError(f"{path}: epochs, parallel and plants must be >= 1")
    grid["out"] = os.path.join(os.path.dirname(os.path.abspath(path)), grid["out"])
    return grid


def combinations(grid):
    """(name, train parameters) of every run of the grid."""
    runs = []
    for algo, intrinsic, task, seed in itertools.product(
            grid["algorithms"], grid["intrinsic"], grid["tasks"], grid["seeds"]):
        name = f"{algo}-{intrinsic}-{task}-seed{seed}"
        plants = "[" + ", ".join(f"/p{i}" for i in range(grid["plants"])) + "]"
        params = {"algo": algo, "task": task, "seed": seed, "epochs": grid["epochs"],
                  "intrinsic": intrinsic, "intrinsic_transport": "local",
                  "transport": "local", "plants": plants,
                  "out": os.path.join(grid["out"], name), **grid["train"],
                  **grid["config"].get(algo, {})}
        runs.append((name, params))
    return runs


def finished(params):
    rows = RunDir(params["out"]).read_metrics()
    return len(rows) >= params["epochs"]


def train_command(params):
    args = [a for k, v in params.items() for a in ("-p", f"{k}:={v}")]
    return ros2_command("rl_agent", "train", "--ros-args", *args)


def check_runs(runs, parallel):
    """GridError with the train node's own message unless one run of every (algorithm,
    intrinsic method) pair among ``runs`` passes ``train -p check:=true`` (writes nothing)."""
    representatives = {}
    for name, params in runs:
        representatives.setdefault((params["algo"], params["intrinsic"]), (name, params))

    def check(run):
        name, params = run
        result = subprocess.run(train_command(params) + ["-p", "check:=true"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        lines = result.stderr.strip().splitlines()
        return name, result.returncode, lines[-1] if lines else ""

    with ThreadPoolExecutor(max_workers=parallel) as pool:
        for name, code, message in pool.map(check, representatives.values()):
            if code != 0:
                raise GridError(f"run {name}: {message or f'train exited with code {code}'}")


class Grid:
    """Runs the pending combinations, ``parallel`` at a time, and shows progress."""

    def __init__(self, grid, stream=sys.stdout):
        self.grid = grid
        self.stream = stream
        self.runs = combinations(grid)
        self.status = {name: ("done" if finished(p) else "pending") for name, p in self.runs}
        self.epoch = {}
        self.lock = threading.Lock()
        self.processes = []             # every train process started, for the clean-up

    def show(self):
        counts = {s: sum(1 for v in self.status.values() if v == s)
                  for s in ("done", "running", "pending", "failed")}
        running = ", ".join(f"{n} {self.epoch.get(n, 0)}/{self.grid['epochs']}"
                            for n, s in self.status.items() if s == "running")
        print(f"[experiment] {counts['done']}/{len(self.runs)} done, {counts['running']} "
              f"running, {counts['pending']} pending, {counts['failed']} failed"
              + (f" | {running}" if running else ""), file=self.stream, flush=True)

    def run_one(self, name, params):
        log_path = os.path.join(params["out"] + ".log")
        os.makedirs(self.grid["out"], exist_ok=True)
        for _ in range(1 + RETRIES):
            with open(log_path, "a", encoding="utf-8") as log:
                process = start_child(train_command(params), stdout=subprocess.PIPE,
                                      stderr=log, text=True)
                self.processes.append(process)
                for line in process.stdout:
                    log.write(line)
                    match = EPOCH_LINE.match(line)
                    if match:
                        with self.lock:
                            self.epoch[name] = int(match.group(1))
                            self.show()
                process.wait()
            if process.returncode == 0 and finished(params):
                return "done"
        return "failed"

    def run(self):
        pending = [(n, p) for n, p in self.runs if self.status[n] == "pending"]
        self.show()
        workers = []
        try:
            while pending or any(w.is_alive() for w in workers):
                workers = [w for w in workers if w.is_alive()]
                while pending and len(workers) < self.grid["parallel"]:
                    name, params = pending.pop(0)
                    with self.lock:
                        self.status[name] = "running"
                        self.show()
                    worker = threading.Thread(target=self._work, args=(name, params),
                                              daemon=True)
                    worker.start()
                    workers.append(worker)
                time.sleep(0.2)
        except KeyboardInterrupt:
            for process in self.processes:
                if process.poll() is None:
                    process.terminate()
            for process in self.processes:
                process.wait()
            raise
        return [n for n, s in self.status.items() if s == "failed"]

    def _work(self, name, params):
        outcome = self.run_one(name, params)
        with self.lock:
            self.status[name] = outcome
            self.show()


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if len(argv) != 1 or argv[0].startswith("-"):
        print("usage: ros2 run rl_agent experiment GRID.yaml\n" + __doc__, file=sys.stderr)
        return 2
    try:
        grid = load_grid(argv[0])
    except GridError as error:
        print(f"experiment: error: {error}", file=sys.stderr)
        return 2
    runner = Grid(grid)
    try:
        check_runs([(n, p) for n, p in runner.runs if runner.status[n] == "pending"],
                   grid["parallel"])
    except GridError as error:
        print(f"experiment: error: {error}", file=sys.stderr)
        return 2
    try:
        failed = runner.run()
    except KeyboardInterrupt:
        print("experiment: interrupted; run the same command again to resume",
              file=sys.stderr)
        return 130
    done = [load_run(p["out"]) for n, p in runner.runs if runner.status[n] == "done"]
    if done:
        path = write_report(done, os.path.join(grid["out"], "report"))
        print(f"experiment: report {path}")
    if failed:
        print(f"experiment: error: {len(failed)} run(s) failed: {', '.join(failed)} "
              f"(logs: {grid['out']}/<run>.log)", file=sys.stderr)
        return 1
    return 0
