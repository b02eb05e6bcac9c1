"""Non-finite numbers never enter learning (docs/reliability.md), no ROS.

Learning runs in float32: a value beyond :data:`LEARNING_LIMIT` is as useless as NaN (a
return of such rewards squared in a value loss overflows), so both are refused where
they come in, with one line naming their source."""
import math

import numpy as np
import torch

# Far beyond any reward of these tasks (at most a few per step) and small enough that
# squared value errors of discounted sums of it (x 1e3) stay finite in float32 (3.4e38).
LEARNING_LIMIT = 1e9


class NonFiniteError(RuntimeError):
    """A NaN, an infinity or a number beyond LEARNING_LIMIT where learning would use it."""


def _first_bad(values):
    """(index, value) of the first entry that is not a usable number, or None."""
    array = np.asarray(values, dtype=np.float64).reshape(-1)
    bad = ~(np.abs(array) <= LEARNING_LIMIT)          # NaN compares False: bad too
    if not bad.any():
        return None
    index = int(np.flatnonzero(bad)[0])
    return index, float(array[index])


def require_finite(what, values):
    """NonFiniteError naming ``what`` unless every entry of ``values`` is usable."""
    found = _first_bad(values)
    if found is not None:
        index, value = found
        raise NonFiniteError(f"{what} holds {value!r} (entry {index}); numbers must be "
                             f"finite and within ±{LEARNING_LIMIT:g}")


def require_finite_statistics(what, statistics):
    """NonFiniteError naming ``what`` and the entry unless every value of a {name:
    number} mapping (an update's losses, an epoch's row) is finite."""
    for name, value in statistics.items():
        if not math.isfinite(value):
            raise NonFiniteError(f"{what}: {name} = {value!r}")


def require_finite_state(what, state, path=""):
    """NonFiniteError naming the first floating tensor or number of a (nested) state
    dict that is NaN or infinite (a checkpoint must never hold one)."""
    if isinstance(state, dict):
        for key, value in state.items():
            require_finite_state(what, value, f"{path}.{key}" if path else str(key))
    elif isinstance(state, (list, tuple)):
        for i, value in enumerate(state):
            require_finite_state(what, value, f"{path}[{i}]")
    elif isinstance(state, torch.Tensor):
        if state.is_floating_point() and not bool(torch.isfinite(state).all()):
            raise NonFiniteError(f"{what}: {path} holds non-finite values")
    elif isinstance(state, float) and not math.isfinite(state):
        raise NonFiniteError(f"{what}: {path} = {state!r}")
