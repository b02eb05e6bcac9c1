"""A training run's directory: what it is, its checkpoints and its metrics (no ROS).

```
<out>/run.json              algo, task, config, seed, transport, plants (written once)
<out>/checkpoint.pt         latest state (plain tensors and numbers: weights_only loads it)
<out>/metrics.jsonl         one JSON object of numbers per epoch, fields EPOCH_FIELDS (+ statistics)
<out>/metrics.damaged.jsonl lines of metrics.jsonl that could not be read, kept aside
<out>/run.lock              held (flock) by the one process writing the run
```
The checkpoint is the commit point of an epoch: it is written (atomically: temporary
file, fsync, rename) with every metrics row so far inside (``rows``, epochs 1…k), then
the epoch's row is appended to metrics.jsonl. A kill at any moment leaves at most one
row missing, which :meth:`RunDir.repair_metrics` restores from the checkpoint on resume;
a row past the checkpoint (an older version's order) is dropped; a damaged line is moved
aside and reported, never a reason to drop the rows after it, and its row is restored
from the checkpoint too. The lock is the kernel's (flock):
a process that dies releases it, so a lock file left behind never blocks.

Every file is checked as it is read (truncated, bit-flipped or hand-edited files): a
problem is a RunDirError of one line naming the file and what is wrong
(docs/reliability.md).
"""
import datetime
import fcntl
import json
import math
import os
import pickle
import socket
import zipfile

import numpy as np
import torch

from cartpole_sim import tasks
from rl_agent.finite import NonFiniteError, require_finite_state
from rl_agent.recording.format import first_line


IDENTITY_KEYS = ("algo", "task", "config", "seed", "intrinsic")   # what makes two runs one
# run.json: the type of each key train writes (older runs may lack some: a reader names
# those it needs)
DESCRIPTION_TYPES = {"algo": str, "task": str, "config": dict, "seed": int, "transport": str,
                     "plants": list, "model": str, "fields": list, "intrinsic": dict}
# checkpoint.pt: the keys every checkpoint has; "rows" (the metrics rows of epochs 1…k;
# older versions kept only epoch k's, as "row") and "env_random_state" (the in-process
# plants' generator states) may be None or absent
CHECKPOINT_TYPES = {"agent": dict, "epoch": int, "total_samples": int, "wall_time": float}
KIND_NAMES = {str: "a string", int: "a whole number", float: "a number", dict: "a mapping",
              list: "a list"}
# the generators the plants draw their starts from (numpy's default_rng)
BIT_GENERATOR = type(np.random.default_rng().bit_generator)


class RunDirError(RuntimeError):
    """A run directory that cannot be used for this run."""


def _atomic_write(path, write):
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as handle:
        write(handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


class RunDir:
    def __init__(self, path):
        self.path = os.path.abspath(path)
        self.run_file = os.path.join(self.path, "run.json")
        self.checkpoint_file = os.path.join(self.path, "checkpoint.pt")
        self.metrics_file = os.path.join(self.path, "metrics.jsonl")
        self.damaged_file = os.path.join(self.path, "metrics.damaged.jsonl")
        self.lock_file = os.path.join(self.path, "run.lock")
        self._lock = None

    # -- one writer ---------------------------------------------------------------------
    def lock(self, command):
        """Hold the directory for this process until :meth:`unlock` or its end (it is
        created if needed); RunDirError naming the holder when another process has it."""
        os.makedirs(self.path, exist_ok=True)
        handle = open(self.lock_file, "a+", encoding="utf-8")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder_of(handle)
            handle.close()
            raise self._in_use(holder) from None
        handle.seek(0)
        handle.truncate()
        handle.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                 "command": command,
                                 "since": datetime.datetime.now().isoformat(timespec="seconds")}))
        handle.flush()
        self._lock = handle

    def _in_use(self, holder):
        return RunDirError(f"{self.path} is in use by {holder}; wait for it to end or "
                           "choose another 'out'")

    def unlock(self):
        if self._lock is not None:
            self._lock.close()          # closing the file releases the flock
            self._lock = None

    def holder(self):
        """Who writes the run now (one line), or None when no live process holds it."""
        try:
            handle = open(self.lock_file, encoding="utf-8")
        except OSError:
            return None
        with handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return _holder_of(handle)
            return None

    # -- identity -------------------------------------------------------------------------
    def check(self, description):
        """RunDirError unless the directory is new or holds the same run (algo, task,
        config, seed, intrinsic) and no other process writes it, so a resume cannot mix
        two experiments. Writes nothing; returns the existing description, or None for a
        new run."""
        if os.path.exists(self.path) and not os.path.isdir(self.path):
            raise RunDirError(f"{self.path} is a file, not a run directory; choose "
                              "another 'out'")
        holder = self.holder() if self._lock is None else None
        if holder is not None:
            raise self._in_use(holder)
        if not os.path.exists(self.run_file):
            return None
        existing = self.read_description()
        for key in IDENTITY_KEYS:
            difference = _difference(key, existing.get(key), description.get(key))
            if difference is not None:
                where, theirs, ours = difference
                raise RunDirError(
                    f"{self.path} holds another run ({where} = {_shown(theirs)}, this one "
                    f"has {_shown(ours)}); choose a new 'out' or delete it")
        return existing

    def describe(self, description):
        """Write ``run.json`` for a new run (after :meth:`check`); an existing one is kept."""
        existing = self.check(description)
        if existing is not None:
            return existing
        os.makedirs(self.path, exist_ok=True)
        _atomic_write(self.run_file, lambda h: h.write(
            json.dumps(description, indent=2, sort_keys=True).encode()))
        return description

    def read_description(self, required=()):
        """run.json's content, checked (:func:`description_problem`, the keys
        ``required`` present); RunDirError naming the file otherwise."""
        try:
            with open(self.run_file, "rb") as handle:
                description = json.loads(handle.read().decode("utf-8"))
            problem = description_problem(description, required)
        except OSError as error:
            problem = f"cannot read it: {error.strerror}"
        except (ValueError, RecursionError) as error:    # not UTF-8, not JSON, too deep
            problem = f"not JSON: {first_line(error)}"
        if problem is not None:
            raise RunDirError(f"{self.run_file} is damaged or not a quanser-im run "
                              f"description ({problem}); restore it from a copy or "
                              "choose another run directory")
        return description

    # -- checkpoints ----------------------------------------------------------------------
    def save_checkpoint(self, state):
        _atomic_write(self.checkpoint_file, lambda h: torch.save(state, h))

    def load_checkpoint(self, like=None):
        """The latest checkpoint, checked (:func:`load_checkpoint_file`); None if none."""
        if not os.path.exists(self.checkpoint_file):
            return None
        return load_checkpoint_file(self.checkpoint_file, like)

    # -- metrics --------------------------------------------------------------------------
    def append_metrics(self, row):
        with open(self.metrics_file, "a", encoding="utf-8") as handle:
            handle.write(json.dumps(row) + "\n")
            handle.flush()
            os.fsync(handle.fileno())

    def read_metrics(self):
        """The readable rows, in file order (damaged lines are skipped: see
        :meth:`damaged_lines`)."""
        return [row for _, row, _ in self._scan_metrics() if row is not None]

    def damaged_lines(self):
        """The lines of metrics.jsonl that are not a metrics row."""
        return [text for _, row, text in self._scan_metrics() if row is None]

    def metrics_problem(self):
        """What keeps metrics.jsonl from holding the rows of epochs 1…n in order (a torn
        last line, what a kill leaves, aside), or None."""
        lines = self._scan_metrics()
        if lines and lines[-1][1] is None:
            lines.pop()
        for epoch, (number, row, text) in enumerate(lines, start=1):
            if row is None:
                return f"line {number} is not a metrics row ({_read_row(text)[1]})"
            if row["epoch"] != epoch:
                return f"line {number} holds epoch {row['epoch']}, not {epoch}"
        return None

    def _scan_metrics(self):
        """(line number, row or None when damaged, text) of every non-blank line."""
        if not os.path.exists(self.metrics_file):
            return []
        try:
            with open(self.metrics_file, encoding="utf-8", errors="replace") as handle:
                lines = list(handle)
        except OSError as error:
            raise RunDirError(f"{self.metrics_file}: cannot read it ({error.strerror})") \
                from None
        return [(number, _read_row(line)[0], line.rstrip("\n"))
                for number, line in enumerate(lines, start=1) if line.strip()]

    def repair_metrics(self, epochs, saved_rows=()):
        """Make metrics.jsonl hold exactly the rows of epochs 1…``epochs`` (those the
        checkpoint holds): rows past it are dropped, a later duplicate of an epoch wins,
        ``saved_rows`` (the checkpoint's, :func:`checkpoint_rows`) fill in the epochs
        without a readable row (the kill came before the append, a line was damaged),
        damaged lines go to metrics.damaged.jsonl. Returns (damaged lines moved aside,
        epochs still without a row)."""
        scanned = self._scan_metrics()
        damaged = [text for _, row, text in scanned if row is None]
        by_epoch = {row["epoch"]: row for _, row, _ in scanned
                    if row is not None and 1 <= row["epoch"] <= epochs}
        for row in saved_rows:
            if row["epoch"] <= epochs:
                by_epoch.setdefault(row["epoch"], row)
        if damaged:
            with open(self.damaged_file, "a", encoding="utf-8") as handle:
                handle.write("".join(line + "\n" for line in damaged))
                handle.flush()
                os.fsync(handle.fileno())
        if os.path.exists(self.metrics_file) or by_epoch:
            _atomic_write(self.metrics_file, lambda h: h.write(
                "".join(json.dumps(by_epoch[e]) + "\n" for e in sorted(by_epoch)).encode()))
        return len(damaged), [e for e in range(1, epochs + 1) if e not in by_epoch]


def _holder_of(handle):
    """'pid N on host (command, since …)' from a lock file's content."""
    handle.seek(0)
    try:
        who = json.loads(handle.read() or "{}")
    except ValueError:
        who = {}
    if "pid" not in who:
        return "another process"
    return (f"pid {who['pid']} on {who.get('host', '?')} ({who.get('command', '?')}, "
            f"since {who.get('since', '?')})")


def _shown(value, limit=40):
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _is(value, kind):
    """Whether ``value`` is of ``kind`` as files mean it: no bools, finite numbers."""
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is float:
        return _is(value, int) or isinstance(value, float) and math.isfinite(value)
    return isinstance(value, kind)


def _type_problem(where, value, kind):
    if not _is(value, kind):
        return f"{where} is {_shown(value)}, not {KIND_NAMES[kind]}"
    if kind in (int, float) and value < 0:
        return f"{where} is {value!r}, below 0"
    return None


def _read_row(line):
    """(row, None) from a line of metrics.jsonl, or (None, why it is not a metrics row:
    an object of numbers whose epoch is a whole number ≥ 1)."""
    try:
        row = json.loads(line)
    except (ValueError, RecursionError) as error:
        return None, f"not JSON: {first_line(error)}"
    problem = _metrics_row_problem(row)
    return (None, problem) if problem else (row, None)


def _metrics_row_problem(row):
    if not isinstance(row, dict):
        return f"{_shown(row)} is not an object"
    if not (_is(row.get("epoch"), int) and row["epoch"] >= 1):
        return f"'epoch' is {_shown(row.get('epoch'))}, not a whole number ≥ 1"
    for key, value in row.items():
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            return f"{_shown(key)} is {_shown(value)}, not a number"
    return None


def _difference(where, theirs, ours):
    """(where, theirs, ours) of two values' first difference (into mappings), or None."""
    if theirs == ours:
        return None
    if isinstance(theirs, dict) and isinstance(ours, dict):
        for key in sorted(set(theirs) | set(ours), key=str):
            found = _difference(f"{where}.{key}", theirs.get(key), ours.get(key))
            if found is not None:
                return found
    return where, theirs, ours


def description_problem(description, required=()):
    """What makes ``description`` (run.json's content, or a bag's copy of it) no run
    description, or None: not a mapping, a key of ``required`` missing, a key of
    DESCRIPTION_TYPES of another type, a negative seed, an unknown task."""
    if not isinstance(description, dict):
        return f"it holds {_shown(description)}, not a mapping"
    missing = [key for key in required if key not in description]
    if missing:
        return f"no {missing[0]!r}"
    for key, kind in DESCRIPTION_TYPES.items():
        problem = key in description and _type_problem(repr(key), description[key], kind)
        if problem:
            return problem
    if "task" in description and description["task"] not in tasks.TASKS:
        return f"'task' {_shown(description['task'])} is not a task of this version"
    method = description.get("intrinsic", {}).get("intrinsic", "")
    if not isinstance(method, str):
        return f"'intrinsic' method {_shown(method)} is not a string"
    return None


def load_checkpoint_file(path, like=None):
    """The checkpoint at ``path``, checked: a torch file (a zip whose records pass their
    CRC) of plain tensors and numbers (``weights_only``) that :func:`checkpoint_problem`
    accepts. RunDirError '<path> is damaged or not a quanser-im checkpoint (why)'
    otherwise; the caller adds what to do (delete it, restore it, choose another)."""
    state, problem = None, _archive_problem(path)
    if problem is None:
        state, problem = _torch_load(path)
    if problem is None:
        problem = checkpoint_problem(state, like)
    if problem is not None:
        raise RunDirError(f"{path} is damaged or not a quanser-im checkpoint ({problem})")
    return state


def _torch_load(path):
    """(content, None) or (None, why torch cannot read it, never its unsafe advice)."""
    try:
        return torch.load(path, weights_only=True), None
    except pickle.UnpicklingError:          # weights_only refused what the pickle holds
        return None, "it holds objects other than tensors, numbers and containers"
    except Exception as error:  # noqa: BLE001 - whatever torch makes of a damaged file
        reason = first_line(error).split(". ")[0]
        return None, ("torch cannot read it: "
                      + ("its content is not a checkpoint's" if "weights_only" in reason
                         else reason))


def _archive_problem(path):
    """What keeps ``path`` from being a sound torch zip archive, or None."""
    try:
        if os.path.getsize(path) == 0:
            return "it is empty (0 bytes)"
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except OSError as error:
        return f"cannot read it: {error.strerror}"
    except zipfile.BadZipFile:
        return "not a complete zip archive (torch.save's format): cut off, or another file"
    except Exception as error:  # noqa: BLE001 - a damaged archive fails in many ways
        return f"a damaged zip archive: {first_line(error)}"
    return None if bad is None else f"its record {bad} fails its CRC check: bytes changed"


def checkpoint_problem(state, like=None):
    """What makes ``state`` (a loaded checkpoint) unusable, or None: CHECKPOINT_TYPES
    missing or of other types, an agent state with a non-finite number or (given
    ``like``, a fresh agent's state_dict) not of its structure and tensor shapes, a row
    that is not its epoch's metrics row, generator states numpy refuses."""
    if not isinstance(state, dict):
        return f"it holds {_shown(state)}, not a mapping"
    for key, kind in CHECKPOINT_TYPES.items():
        problem = (f"no {key!r}" if key not in state
                   else _type_problem(repr(key), state[key], kind))
        if problem:
            return problem
    problem = _rows_problem(state)
    if problem is not None:
        return problem
    problem = _generator_problem(state.get("env_random_state"))
    if problem is not None:
        return problem
    try:
        require_finite_state("agent", state["agent"])
    except NonFiniteError as error:
        return str(error)
    return None if like is None else _like_problem(state["agent"], like, "agent")


def checkpoint_rows(state):
    """The metrics rows a checkpoint holds (``rows``; an older version's ``row``), [] if
    none."""
    if state.get("rows") is not None:
        return state["rows"]
    return [] if state.get("row") is None else [state["row"]]


def _rows_problem(state):
    """Why the checkpoint's metrics rows are not rows of epochs rising to its own, or
    None."""
    rows = checkpoint_rows(state)
    if not isinstance(rows, list):
        return f"'rows' is {_shown(rows)}, not a list"
    for row in rows:
        problem = _metrics_row_problem(row)
        if problem is not None:
            return f"a metrics row of it is not one ({problem})"
    epochs = [row["epoch"] for row in rows]
    if epochs and (epochs[-1] != state["epoch"] or epochs != sorted(set(epochs))):
        return f"its metrics rows are not of epochs rising to {state['epoch']}"
    return None


def _generator_problem(states):
    if states is None:
        return None
    if not isinstance(states, list):
        return f"'env_random_state' is {_shown(states)}, not a list"
    for i, entry in enumerate(states):
        try:
            BIT_GENERATOR().state = entry
        except (TypeError, ValueError, KeyError, OverflowError):
            return f"'env_random_state' entry {i} is not a {BIT_GENERATOR.__name__} state"
    return None


def _like_problem(value, like, where):
    """Where ``value`` differs from ``like`` in structure, or tensor dtype or shape (a
    tensor of ``like`` with no rows, a buffer, may have any number), or None. Keys
    beyond ``like``'s and the content of an empty mapping of ``like`` (filled as the
    run goes: an optimizer's moments) are left to the loader."""
    if isinstance(like, dict):
        if not isinstance(value, dict):
            return f"{where} is {_shown(value)}, not a mapping"
        for key in like:
            problem = (f"{where} has no {key!r}" if key not in value
                       else _like_problem(value[key], like[key], f"{where}.{key}"))
            if problem:
                return problem
    elif isinstance(like, (list, tuple)):
        if not isinstance(value, (list, tuple)) or len(value) != len(like):
            return f"{where} is {_shown(value)}, not a list of {len(like)}"
        for i, (part, expected) in enumerate(zip(value, like)):
            problem = _like_problem(part, expected, f"{where}[{i}]")
            if problem:
                return problem
    elif isinstance(like, torch.Tensor):
        if not isinstance(value, torch.Tensor):
            return f"{where} is {_shown(value)}, not a tensor"
        fixed = 1 if like.dim() and like.shape[0] == 0 else 0
        if value.dtype != like.dtype or value.dim() != like.dim() or \
                value.shape[fixed:] != like.shape[fixed:]:
            return (f"{where} is a {value.dtype} tensor of shape {tuple(value.shape)}; this "
                    f"run's networks expect {like.dtype} of shape {tuple(like.shape)}")
    elif isinstance(like, (int, float)) and not _is(value, float) and \
            not isinstance(value, bool):
        return f"{where} is {_shown(value)}, not a number"
    return None
