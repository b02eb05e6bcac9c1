"""A training run's directory: what it is, its checkpoints and its metrics (no ROS).

```
<out>/run.json          algo, task, config, seed, transport, plants (written once)
<out>/checkpoint.pt     latest state (plain tensors and numbers: torch.load(weights_only=True))
<out>/metrics.jsonl     one JSON object per epoch, fields EPOCH_FIELDS (+ algorithm statistics)
```
Every write is atomic (temporary file, fsync, rename), so a kill at any moment leaves the
previous complete checkpoint; metrics lines are appended and fsynced after each epoch, and
lines past the checkpoint's epoch are dropped on resume.
"""
import json
import os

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

    # -- identity -------------------------------------------------------------------------
    def check(self, description):
        """RunDirError unless the directory is new or holds the same run (algo, task,
        config, seed, intrinsic), so a resume cannot mix two experiments. Writes nothing;
        returns the existing description, or None for a new run."""
        if not os.path.exists(self.run_file):
            if os.path.exists(self.path) and not os.path.isdir(self.path):
                raise RunDirError(f"{self.path} is a file, not a run directory; choose "
                                  "another 'out'")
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
        if not os.path.exists(self.metrics_file):
            return []
        rows = []
        with open(self.metrics_file, encoding="utf-8") as handle:
            for line in handle:
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    break       # a line cut by a kill: everything after it is lost too
        return rows

    def truncate_metrics(self, epochs):
        """Keep the metrics of the first ``epochs`` epochs (those the checkpoint holds)."""
        rows = [r for r in self.read_metrics() if r["epoch"] <= epochs]
        _atomic_write(self.metrics_file, lambda h: h.write(
            "".join(json.dumps(r) + "\n" for r in rows).encode()))


def load_checkpoint_file(path):
    try:
        return torch.load(path, weights_only=True)
    except Exception as error:  # a torn or foreign file: say which and why
        raise RunDirError(f"{path}: not a readable checkpoint ({error})") from None
