"""Run conventions without torch (the recorder and the system command import them):
the metric field names, an epoch's row, and the default run directory."""
import os


def default_run_dir(algo, task, seed):
    """``runs/<algo>-<task>-seed<seed>``: where a run goes when ``out`` is not given."""
    return os.path.join("runs", f"{algo}-{task}-seed{seed}")


# Per-epoch statistics, in this order in metrics.jsonl and on the <agent>/metrics/epoch topic.
EPOCH_FIELDS = (
    "epoch",                 # 1-based training iteration
    "episodes",              # episodes finished this epoch
    "return_mean",           # mean raw return (what the agent perceived, extrinsic)
    "return_min", "return_max",
    "return_fraction",       # return_mean as a fraction of the task's maximum
    "shadow_return_mean",    # dense 1 − cos θ return over the same ticks (sparse tasks)
    "episode_length_mean",   # agent steps
    "samples",               # agent steps this epoch
    "total_samples",
    "sample_time",           # s spent collecting
    "update_time",           # s spent in the algorithm update
    "intrinsic_time",        # s spent computing intrinsic rewards
    "wall_time",             # s since the run started (summed over resumed sessions)
    "deadline_misses",       # realtime plants: answers sent after the period (0 otherwise)
    "state_gaps",            # realtime plants: ticks whose state never arrived (0 otherwise)
    "lost_episodes",         # plants over ROS: episodes dropped, their plant stopped answering
)


def epoch_row(**values):
    """One epoch's metrics row {field: value} in :data:`EPOCH_FIELDS` order, from the
    values by name; ValueError naming any field missing or unknown."""
    missing = [name for name in EPOCH_FIELDS if name not in values]
    unknown = sorted(set(values) - set(EPOCH_FIELDS))
    if missing or unknown:
        raise ValueError(f"epoch row: missing fields {missing}, unknown fields {unknown}")
    return {name: values[name] for name in EPOCH_FIELDS}
