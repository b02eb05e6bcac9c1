"""Fault injection: kill each kind of process of a whole ``ros2 run rl_agent system`` at
random moments, then check what survived and what was lost (docs/reliability.md).

    python benchmarks/fault_injection.py [--trials 20] [--kinds sim train …]
        [--signals KILL TERM INT STOP] [--seed 0] [--parallel 1] [--name fault_injection]

A trial starts the system (2 sims, the IM node, the recorder, the train node: PPO with
prediction error on CartpoleStabShort-v0, a few short epochs) in a run directory of its
own, waits a random moment (during start-up, or some time after a random epoch), sends
one signal to one process of the kind, and then checks:

- the system ends within ``--stop-limit`` seconds (a crashed or stopped sim instead
  survives: the supervisor starts it again and the run goes on), with one ``system:``
  line naming what died and why, and a conventional exit status;
- no process of the run is left;
- the same command then resumes and finishes (a run that survived has finished already);
  metrics.jsonl holds every epoch exactly once; every bag opens, after ``recover`` where
  the system's line said to run it.

SIGSTOP stops a child for good (the supervisor takes a child stopped 5 s for dead);
the supervisor itself is continued after a few seconds (nobody else could). Trials are
spread evenly over the signals; ``--parallel`` runs several at once (each system has a
ROS domain of its own). Prints a table per kind and signal and writes
``benchmarks/results/<name>.json`` with every trial.
"""
import argparse
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from common import SystemRun, command_line, descendants, print_table, write_results

from cartpole_sim.ros_common.launch import process_state, ros2_command

# The executable each kind runs (``ros2 run`` execs it: the child's own command line).
KINDS = {"sim": "lib/cartpole_sim/sim", "intrinsic_reward": "lib/intrinsic_reward/node",
         "record": "lib/rl_agent/record", "train": "lib/rl_agent/train", "system": None}
SIGNALS = ("KILL", "TERM", "INT", "STOP")
EPOCHS = 5
SYSTEM_PARAMETERS = {"num_plants": 2, "algo": "ppo", "task": "CartpoleStabShort-v0",
                     "epochs": EPOCHS, "episodes_per_update": 2, "train_v_iters": 5,
                     "intrinsic": "prediction_error"}
START_TIMEOUT = 120.0        # s until the first epoch (2 shared cores, 5 processes)
RUN_TIMEOUT = 400.0          # s for a whole run
LINGER_SEC = 10.0            # a process of the run still there this long after: left over
STATUS = re.compile(r"^system: (?:stopped|finished|error).*$", re.M)


def survives(kind, signame):
    """Whether the run should go on: a sim that dies or stops is started again, a
    supervisor that is stopped is continued."""
    return kind == "sim" or (kind == "system" and signame == "STOP")


def command_of(pid):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as handle:
            return handle.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def alive(pid):
    """Running and not a zombie."""
    return process_state(pid) not in (None, "Z")


class Run(SystemRun):
    """The system as users run it (its own ROS domain: ``isolate:=true``) on ``out``, its
    output in ``log``, every process of its tree remembered."""

    def __init__(self, out, log):
        super().__init__(0, log, isolate="true", out=out, **SYSTEM_PARAMETERS)
        self.seen = set()                    # every descendant ever seen
        self._watching = True
        self._watcher = threading.Thread(target=self._watch, daemon=True)
        self._watcher.start()

    def _watch(self):
        while self._watching:
            self.seen.update(descendants(self.process.pid))
            time.sleep(0.2)

    def output(self):
        return "\n".join(self.matching(""))

    def reached(self, pattern, timeout):
        """Whether a line matches ``pattern`` within ``timeout`` s (False if it ends first)."""
        try:
            self.wait_for(pattern, timeout)
            return True
        except RuntimeError:
            return False

    def ended(self, timeout):
        """The exit code, or None when still running after ``timeout`` s."""
        try:
            return self.wait(timeout)
        except RuntimeError:
            return None

    def find(self, kind, rng, timeout=30.0):
        """The pid of a process of ``kind`` (a random one of several), or None."""
        if KINDS[kind] is None:
            return self.process.pid
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and self.process.poll() is None:
            pids = [p for p in descendants(self.process.pid) if KINDS[kind] in command_of(p)]
            if pids:
                return rng.choice(sorted(pids))
            time.sleep(0.1)
        return None

    def left_over(self):
        """Processes of the run still alive LINGER_SEC after it ended."""
        self._watching = False
        self._watcher.join()
        deadline = time.monotonic() + LINGER_SEC
        while time.monotonic() < deadline:
            left = [p for p in self.seen if alive(p)]
            if not left:
                return []
            time.sleep(0.2)
        return [f"{p} {command_of(p)[:80]}" for p in self.seen if alive(p)]

    def kill_everything(self):
        for pid in [self.process.pid, *self.seen]:
            try:
                os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        self.process.wait()


def epochs_of(out):
    path = Path(out) / "metrics.jsonl"
    if not path.exists():
        return []
    epochs = []
    for line in path.read_text().splitlines():
        try:
            epochs.append(json.loads(line)["epoch"])
        except (ValueError, KeyError, TypeError):
            epochs.append("damaged")
    return epochs


def audit_bags(out, said_recover):
    """(bags, [problems]): every bag of the run opens whole; a cut-off one only where the
    system's line said to recover it, and then ``recover`` must give a bag that opens."""
    from rl_agent.recording.reader import BagError, BagReader
    problems, bags = [], sorted((Path(out) / "bags").glob("session-*.mcap"))
    for bag in bags:
        try:
            with BagReader(bag) as reader:
                reader.require_sound()
            continue
        except BagError as error:
            if not said_recover:
                problems.append(f"{bag.name} unreadable and nothing said so: {error}")
                continue
        recovered = bag.with_name(bag.stem + "-recovered.mcap")
        done = subprocess.run(ros2_command("rl_agent", "recover", str(bag), str(recovered)),
                              capture_output=True, text=True)
        if done.returncode != 0:
            problems.append(f"recover {bag.name} failed: {done.stderr.strip()}")
            continue
        try:
            with BagReader(recovered) as reader:
                reader.require_sound()
        except BagError as error:
            problems.append(f"{recovered.name} unreadable: {error}")
        bag.unlink()            # the next session's bag number, as a user would leave it
    return len(bags), problems


def trial(kind, signame, workdir, stop_limit, rng):
    """Run one trial (its random moments from ``rng``); a dict of what happened."""
    out = os.path.join(workdir, "run")
    first = Run(out, os.path.join(workdir, "first.log"))
    record = {"kind": kind, "signal": signame, "problems": []}
    try:
        if rng.random() < 0.25:
            delay = rng.uniform(0.5, 5.0)
            record["moment"] = f"start-up + {delay:.1f} s"
            time.sleep(delay)
        else:
            epoch = rng.randint(1, EPOCHS - 1)
            delay = rng.uniform(0.0, 1.0)
            record["moment"] = f"epoch {epoch} + {delay:.1f} s"
            if not first.reached(rf"^epoch {epoch}/", START_TIMEOUT):
                record["problems"].append(f"never reached epoch {epoch}: {first.output()[-300:]}")
                return record
            time.sleep(delay)
        target = first.find(kind, rng)
        if target is None or first.process.poll() is not None:
            record["skipped"] = "the run ended before the fault"
            return record
        signum = getattr(signal, f"SIG{signame}")
        faulted = time.monotonic()
        os.kill(target, signum)
        if signame == "STOP" and kind == "system":
            time.sleep(rng.uniform(1.0, 4.0))
            os.kill(target, signal.SIGCONT)
        code = first.ended(RUN_TIMEOUT)
        if code is None:
            record["problems"].append("the system did not end")
            first.kill_everything()
            return record
        record["exit_status"] = code
        record["stop_seconds"] = round(time.monotonic() - faulted, 2)
        output = first.output()
        if "Traceback" in output:
            record["problems"].append("a traceback in the output")
        lines = STATUS.findall(output)
        record["line"] = lines[-1] if lines else ""
        record["restarted"] = "starting it again" in output
        record["survived"] = code == 0
        if survives(kind, signame) and code != 0:
            record["problems"].append(f"the run did not survive: {record['line']}")
        left = first.left_over()
        if left:
            record["problems"].append(f"left running: {left}")
        if code != 0:
            if stop_limit and record["stop_seconds"] > stop_limit:
                record["problems"].append(f"stopped after {record['stop_seconds']} s")
            if kind != "system" or signame != "KILL":
                if not lines:
                    record["problems"].append("no system: line")
                if code not in (1, 130, 143):
                    record["problems"].append(f"exit status {code}")
        said_recover = "ros2 run rl_agent recover" in record["line"]
        count, problems = audit_bags(out, said_recover)
        record["problems"] += problems
        if code != 0 or epochs_of(out) != list(range(1, EPOCHS + 1)):     # else: done
            resume(out, workdir, record)
        epochs = epochs_of(out)
        record["epochs"] = epochs
        if epochs != list(range(1, EPOCHS + 1)):
            record["problems"].append(f"epochs {epochs}")
        count, problems = audit_bags(out, False)
        record["bags"] = count
        record["problems"] += problems
        lost = [json.loads(line).get("lost_episodes", 0) for line in
                (Path(out) / "metrics.jsonl").read_text().splitlines()]
        record["lost_episodes"] = sum(lost)
        return record
    finally:
        if first.process.poll() is None:
            first.kill_everything()


def resume(out, workdir, record):
    """The same command again: it must resume the run and finish it."""
    second = Run(out, os.path.join(workdir, "resume.log"))
    resumed = second.ended(RUN_TIMEOUT)
    if resumed is None:
        second.kill_everything()
    record["resume_status"] = resumed
    if resumed != 0:
        record["problems"].append(f"resume: exit {resumed}: {second.output()[-400:]}")
    if "Traceback" in second.output():
        record["problems"].append("resume: a traceback in the output")
    if second.left_over():
        record["problems"].append("resume left processes running")


def run_trial(number, kind, signame, args):
    """A trial in a folder of its own (kept when something went wrong), again when the
    fault came after the run had ended."""
    rng = random.Random(f"{args.seed}-{number}")
    workdir = tempfile.mkdtemp(prefix=f"fault-{kind}-{signame}-")
    for _ in range(3):
        result = trial(kind, signame, workdir, args.stop_limit, rng)
        if "skipped" not in result:
            break
        shutil.rmtree(workdir)
        os.makedirs(workdir)
    result["number"] = number
    if result["problems"]:
        result["kept"] = workdir
    else:
        shutil.rmtree(workdir, ignore_errors=True)
    return result


def summarise(trials):
    rows, groups = [], {}
    for t in trials:
        groups.setdefault((t["kind"], t["signal"]), []).append(t)
    for (kind, signame), group in sorted(groups.items()):
        stops = sorted(t["stop_seconds"] for t in group if "stop_seconds" in t)
        rows.append({
            "kind": kind, "signal": signame, "trials": len(group),
            "ok": sum(not t["problems"] and "skipped" not in t for t in group),
            "skipped": sum("skipped" in t for t in group),
            "survived": sum(bool(t.get("survived")) for t in group),
            "restarted": sum(bool(t.get("restarted")) for t in group),
            "median_stop_s": stops[len(stops) // 2] if stops else None,
            "max_stop_s": stops[-1] if stops else None,
            "lost_episodes": sum(t.get("lost_episodes", 0) for t in group),
            "recovered_bags": sum("recover" in t.get("line", "") for t in group)})
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=20, help="trials per kind")
    parser.add_argument("--kinds", nargs="+", choices=tuple(KINDS), default=list(KINDS))
    parser.add_argument("--signals", nargs="+", choices=SIGNALS, default=list(SIGNALS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stop-limit", type=float, default=30.0,
                        help="seconds within which a failed system must have stopped")
    parser.add_argument("--name", default="fault_injection")
    parser.add_argument("--parallel", type=int, default=1,
                        help="trials at once (each system has its own ROS domain)")
    parser.add_argument("--json", help="write the trials here instead of benchmarks/results")
    args = parser.parse_args(argv)
    started = time.monotonic()
    plan = [(kind, args.signals[i % len(args.signals)])
            for kind in args.kinds for i in range(args.trials)]
    trials = []
    with ThreadPoolExecutor(args.parallel) as pool:
        futures = [pool.submit(run_trial, number, kind, signame, args)
                   for number, (kind, signame) in enumerate(plan, 1)]
        for future in as_completed(futures):
            result = future.result()
            trials.append(result)
            verdict = ("ok" if not result["problems"] else
                       f"PROBLEM (kept {result['kept']}): " + "; ".join(result["problems"]))
            print(f"[{len(trials)}/{len(plan)}] {result['kind']} SIG{result['signal']} at "
                  f"{result.get('moment')}: exit {result.get('exit_status')} in "
                  f"{result.get('stop_seconds')} s, {result.get('line') or 'no line'}: "
                  f"{verdict}", flush=True)
    trials.sort(key=lambda t: t["number"])
    rows = summarise(trials)
    print_table(list(rows[0]), [[str(v) for v in r.values()] for r in rows])
    data = {"command": command_line(__file__, argv), "system_parameters": SYSTEM_PARAMETERS,
            "seconds": round(time.monotonic() - started, 1), "summary": rows, "trials": trials}
    if args.json:
        Path(args.json).write_text(json.dumps(data, indent=2) + "\n")
    else:
        write_results(args.name, data)
    return 0 if all(not t["problems"] for t in trials) else 1


if __name__ == "__main__":
    sys.exit(main())
