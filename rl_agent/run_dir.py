"""A training run's directory: what it is, its checkpoints and its metrics (no ROS).

```
<out>/run.json              algo, task, config, seed, transport, plants (written once)
<out>/checkpoint.pt         latest state (plain tensors and numbers: weights_only loads it)
<out>/metrics.jsonl         one JSON object per epoch, fields EPOCH_FIELDS (+ statistics)
<out>/metrics.damaged.jsonl lines of metrics.jsonl that could not be read, kept aside
<out>/run.lock              held (flock) by the one process writing the run
```
The checkpoint is the commit point of an epoch: it is written (atomically: temporary
file, fsync, rename) with the epoch's metrics row inside, then the row is appended to
metrics.jsonl. A kill at any moment leaves at most one row missing, which
:meth:`RunDir.repair_metrics` restores from the checkpoint on resume; a row past the
checkpoint (an older version's order) is dropped; a damaged line is moved aside and
reported, never a reason to drop the rows after it. The lock is the kernel's (flock):
a process that dies releases it, so a lock file left behind never blocks.
"""
import datetime
import fcntl
import json
import os
import socket

import torch


IDENTITY_KEYS = ("algo", "task", "config", "seed", "intrinsic")   # what makes two runs one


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
            if existing.get(key) != description.get(key):
                raise RunDirError(
                    f"{self.path} holds another run ({key} = {existing.get(key)!r}, this "
                    f"one has {description.get(key)!r}); choose a new 'out' or delete it")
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

    def read_description(self):
        try:
            with open(self.run_file, encoding="utf-8") as handle:
                return json.load(handle)
        except (OSError, json.JSONDecodeError) as error:
            raise RunDirError(f"{self.run_file}: cannot read the run description ({error})") \
                from None

    # -- checkpoints ----------------------------------------------------------------------
    def save_checkpoint(self, state):
        _atomic_write(self.checkpoint_file, lambda h: torch.save(state, h))

    def load_checkpoint(self):
        """The latest checkpoint, or None for a new run."""
        if not os.path.exists(self.checkpoint_file):
            return None
        return load_checkpoint_file(self.checkpoint_file)

    # -- metrics --------------------------------------------------------------------------
    def append_metrics(self, row):
        with open(self.metrics_file, "a", encoding="utf-8") as handle:
            handle.write(json.dumps(row) + "\n")
            handle.flush()
            os.fsync(handle.fileno())

    def read_metrics(self):
        """The readable rows, in file order (damaged lines are skipped: see
        :meth:`damaged_lines`)."""
        return self._scan_metrics()[0]

    def damaged_lines(self):
        """The lines of metrics.jsonl that are not a metrics row."""
        return self._scan_metrics()[1]

    def _scan_metrics(self):
        rows, damaged = [], []
        if not os.path.exists(self.metrics_file):
            return rows, damaged
        with open(self.metrics_file, encoding="utf-8", errors="replace") as handle:
            for line in handle:
                try:
                    row = json.loads(line)
                    if not isinstance(row, dict) or not isinstance(row.get("epoch"), int):
                        raise ValueError("not a metrics row")
                    rows.append(row)
                except ValueError:
                    if line.strip():
                        damaged.append(line.rstrip("\n"))
        return rows, damaged

    def repair_metrics(self, epochs, last_row=None):
        """Make metrics.jsonl hold exactly the rows of epochs 1…``epochs`` (those the
        checkpoint holds): rows past it are dropped, a later duplicate of an epoch wins,
        ``last_row`` (the checkpoint's own row of epoch ``epochs``) fills in when the kill
        came before its append, damaged lines go to metrics.damaged.jsonl. Returns
        (damaged lines moved aside, epochs still without a row)."""
        rows, damaged = self._scan_metrics()
        by_epoch = {row["epoch"]: row for row in rows if 1 <= row["epoch"] <= epochs}
        if last_row is not None and epochs >= 1 and epochs not in by_epoch:
            by_epoch[epochs] = last_row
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


def load_checkpoint_file(path):
    try:
        return torch.load(path, weights_only=True)
    except Exception as error:  # a torn or foreign file: say which and why
        raise RunDirError(f"{path}: not a readable checkpoint ({error})") from None
