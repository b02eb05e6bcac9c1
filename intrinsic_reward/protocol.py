"""The agent ↔ IM-node messages (DESIGN §3; docs/intrinsic.md has the whole contract).

``<agent>/transitions`` (agent → IM, Float64MultiArray): ``data = TRANSITIONS_HEADER
values + rows``, each row ``[obs (obs_size), action (act_size), next_obs (obs_size),
r_ex]``. The header carries what makes the node's answer identical to the in-process
computation: the agent run's id (the node keeps one model per run id and never lets
another run's batch touch it), the method, the seed and normalisation of the run's model,
and this batch's scale C (eq. 4.1, already decayed by the agent).

``<agent>/rewards`` (IM → agent, Float64MultiArray): ``data = [batch_id, run_id] + rows
[r_ex, r_im, r_aug]``, ``layout.dim[0].label == "rewards"``; for a batch the node cannot
use, ``layout.dim[0].label == "error: <why>"`` and no rows, so the agent reports it (ids
the node could not read are -1). An agent takes only the answers with its batch and run
id; one of those it cannot read (other rows than its batch, another layout) is an error.

``<agent>/intrinsic_state`` (agent → IM) and ``<agent>/intrinsic_state_reply`` (IM →
agent), UInt8MultiArray: the run's model state for the agent's checkpoint. The label is
``"<kind> run=<id> request=<n>"``; ``get`` asks for the state (the reply's data: the
serialized state, empty when the run has no model yet), ``set`` gives one (data: the
serialized state) that the run's model starts from; replies are ``state …`` or
``error …: <why>``.
"""
import array
import io
import math

import numpy as np
import torch
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, UInt8MultiArray

from cartpole_sim.ros_common.refusals import NON_FINITE
from intrinsic_reward.methods import METHODS

TRANSITIONS_TOPIC = "transitions"     # <agent>/transitions, agent → IM node
REWARDS_TOPIC = "rewards"             # <agent>/rewards, IM node → agent
QUEUE_DEPTH = 100                     # keep-last depth of both, on both sides
STATE_TOPIC = "intrinsic_state"              # <agent>/intrinsic_state, agent → IM node
STATE_REPLY_TOPIC = "intrinsic_state_reply"  # <agent>/intrinsic_state_reply, IM → agent
STATE_KINDS = ("get", "set")
MAX_RUN_ID = 2 ** 53              # ids and seeds travel as exact float64 integers, below it
MAX_FEATURES = 1024               # most values of an observation or an action the node takes
TRANSITIONS_HEADER = ("batch_id", "run_id", "method", "obs_size", "act_size", "scale",
                      "seed", "normalise")
REWARDS_HEADER = ("batch_id", "run_id")
REWARD_COLUMNS = ("r_ex", "r_im", "r_aug")
REWARDS_LABEL = "rewards"
ERROR_PREFIX = "error: "


class ProtocolError(ValueError):
    """A malformed message; the text says what is wrong, ``reason`` what kind of wrong
    (a node counts its refusals by it)."""

    def __init__(self, text, reason="malformed"):
        super().__init__(text)
        self.reason = reason


def _float64_data(values):
    """``values`` as the array.array('d') a float64[] field keeps: assigned without the
    per-element checks a list gets (a 128-row batch: about 20× faster)."""
    data = array.array("d")
    data.frombytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())
    return data


def pack_transitions(batch_id, run_id, method, obs, actions, next_obs, r_ex, scale, seed,
                     normalise):
    obs, actions, next_obs = (np.asarray(a, dtype=np.float64).reshape(len(a), -1)
                              for a in (obs, actions, next_obs))
    rows = np.column_stack([obs, actions, next_obs, np.asarray(r_ex, dtype=np.float64)])
    header = [batch_id, run_id, METHODS.index(method), obs.shape[1], actions.shape[1], scale,
              seed, float(bool(normalise))]
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label="transitions", size=len(rows),
                                          stride=rows.size),
                      MultiArrayDimension(label="row", size=rows.shape[1], stride=rows.shape[1])]
    msg.data = _float64_data(np.concatenate([np.asarray(header, dtype=np.float64),
                                             rows.ravel()]))
    return msg


def _integer(value, name, low, high):
    """An integer header field within [low, high); ProtocolError otherwise (NaN included)."""
    if not (low <= value < high and value == int(value)):
        raise ProtocolError(f"header field {name} must be an integer from {low} to "
                            f"{high - 1}, got {float(value)!r}", "header")
    return int(value)


def unpack_transitions(msg):
    """dict(batch_id, run_id, method, obs, actions, next_obs, r_ex, scale, seed,
    normalise)."""
    data = np.asarray(msg.data, dtype=np.float64)
    if len(data) < len(TRANSITIONS_HEADER):
        raise ProtocolError(f"message of {len(data)} values is shorter than the header "
                            f"({', '.join(TRANSITIONS_HEADER)})", "header")
    head = dict(zip(TRANSITIONS_HEADER, data[:len(TRANSITIONS_HEADER)]))
    batch_id = _integer(head["batch_id"], "batch_id", 0, MAX_RUN_ID)
    run_id = _integer(head["run_id"], "run_id", 0, MAX_RUN_ID)
    method = _integer(head["method"], "method", 0, len(METHODS))
    obs_size = _integer(head["obs_size"], "obs_size", 1, MAX_FEATURES + 1)
    act_size = _integer(head["act_size"], "act_size", 1, MAX_FEATURES + 1)
    seed = _integer(head["seed"], "seed", 0, MAX_RUN_ID)
    normalise = _integer(head["normalise"], "normalise", 0, 2)
    width = 2 * obs_size + act_size + 1
    body = data[len(TRANSITIONS_HEADER):]
    if len(body) == 0 or len(body) % width:
        raise ProtocolError(f"{len(body)} values do not make rows of width {width} "
                            f"(obs {obs_size} + action {act_size} + next obs {obs_size} + r_ex)",
                            "rows")
    if not np.all(np.isfinite(body)) or not math.isfinite(head["scale"]):
        raise ProtocolError("the batch holds NaN or infinite values", NON_FINITE)
    rows = body.reshape(-1, width)
    return {"batch_id": batch_id, "run_id": run_id, "method": METHODS[method],
            "obs": rows[:, :obs_size],
            "actions": rows[:, obs_size:obs_size + act_size],
            "next_obs": rows[:, obs_size + act_size:-1], "r_ex": rows[:, -1],
            "scale": float(head["scale"]), "seed": seed, "normalise": bool(normalise)}


def ids_of(data):
    """(batch_id, run_id) that the first two values of a transitions or rewards
    message's ``data`` hold; -1 for each that is missing or no id."""
    def exact(i):
        value = data[i] if len(data) > i else -1.0
        return int(value) if 0 <= value < MAX_RUN_ID and value == int(value) else -1
    return exact(0), exact(1)


def rewards_ids(msg):
    """(batch_id, run_id) an answer on ``<agent>/rewards`` is for; None without both."""
    ids = ids_of(msg.data)
    return None if -1 in ids else ids


def _rewards_message(label, batch_id, run_id, rows):
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(rows), stride=rows.size),
                      MultiArrayDimension(label=",".join(REWARD_COLUMNS), size=3, stride=3)]
    msg.data = _float64_data(np.concatenate([[float(batch_id), float(run_id)], rows.ravel()]))
    return msg


def pack_rewards(batch_id, run_id, r_ex, r_im, r_aug):
    return _rewards_message(REWARDS_LABEL, batch_id, run_id,
                            np.column_stack([r_ex, r_im, r_aug]).astype(np.float64))


def pack_error(batch_id, run_id, message):
    """The answer to a batch the node refuses (ids -1 where it could not read them)."""
    return _rewards_message(ERROR_PREFIX + message, batch_id, run_id, np.empty((0, 3)))


def unpack_rewards(msg, rows):
    """(r_ex, r_im, r_aug) of an answer that should hold ``rows`` rows; ProtocolError
    carrying the node's error message, or saying what is wrong with the answer."""
    label = msg.layout.dim[0].label if msg.layout.dim else ""
    if label.startswith(ERROR_PREFIX):
        raise ProtocolError(f"refused: {label[len(ERROR_PREFIX):]}")
    if label != REWARDS_LABEL:
        raise ProtocolError(f"an answer labelled {label!r}, not {REWARDS_LABEL!r}")
    body = np.asarray(msg.data, dtype=np.float64)[len(REWARDS_HEADER):]
    if len(body) != 3 * rows:
        raise ProtocolError(f"an answer of {len(body)} values for {rows} rows of "
                            f"{', '.join(REWARD_COLUMNS)}")
    body = body.reshape(rows, 3)
    return body[:, 0], body[:, 1], body[:, 2]


def _state_message(label, payload):
    msg = UInt8MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(payload), stride=len(payload))]
    msg.data = array.array("B", payload)
    return msg


def pack_state_request(kind, run_id, request_id, payload=b""):
    """A ``get`` or ``set`` request of a run's model state (``payload``: the state)."""
    assert kind in STATE_KINDS
    return _state_message(f"{kind} run={run_id} request={request_id}", payload)


def _label_fields(msg):
    label = msg.layout.dim[0].label if msg.layout.dim else ""
    words = label.split(" ", 3)
    try:
        run = int(words[1].removeprefix("run="))
        request = int(words[2].removeprefix("request="))
    except (IndexError, ValueError):
        raise ProtocolError(f"unreadable state message label {label!r}", "label") from None
    return words[0], run, request, words[3] if len(words) > 3 else ""


def unpack_state_request(msg):
    """(kind, run_id, request_id, payload bytes); ProtocolError when unreadable."""
    kind, run, request, _ = _label_fields(msg)
    if kind not in STATE_KINDS:
        raise ProtocolError(f"unknown state request {kind!r}", "label")
    return kind, run, request, bytes(msg.data)


def pack_state(state):
    """The payload of a model state (``torch.save`` of its state dict)."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def unpack_state(payload):
    """The state dict of a payload; ProtocolError (reason ``state``) when it is torn,
    foreign or no state dict."""
    try:
        state = torch.load(io.BytesIO(payload), weights_only=True)
    except Exception as error:  # noqa: BLE001 - a torn or foreign payload: say why
        message = (str(error).strip() or type(error).__name__).splitlines()[0]
        raise ProtocolError(f"unreadable state ({message})", "state") from None
    if not isinstance(state, dict):
        raise ProtocolError(f"the state is a {type(state).__name__}, not a model's state "
                            "dict", "state")
    return state


def pack_state_reply(run_id, request_id, payload=b"", error=None):
    label = f"state run={run_id} request={request_id}" if error is None else \
        f"error run={run_id} request={request_id} {error}"
    return _state_message(label, payload)


def state_reply_ids(msg):
    """(run_id, request_id) a state reply answers, or None when unreadable."""
    try:
        return _label_fields(msg)[1:3]
    except ProtocolError:
        return None


def unpack_state_reply(msg):
    """(run_id, request_id, payload bytes); ProtocolError carrying the node's error."""
    kind, run, request, why = _label_fields(msg)
    if kind == "error":
        raise ProtocolError(why)
    return run, request, bytes(msg.data)
