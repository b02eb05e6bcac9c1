"""One intrinsic model per agent run, as the IM node keeps them (no node: its refusals
are the protocol's, ``protocol.ProtocolError``).

A run's model is made on its first batch, from the state a ``set`` gave it if any (a
resumed run), and answers every later batch of that run id; nothing another run sends
can drop or replace it while it is live (docs/intrinsic.md "Runs"). Every refusal is a
:class:`protocol.ProtocolError` naming its reason.
"""
import time
from collections import OrderedDict

from intrinsic_reward.methods import IntrinsicRewarder
from intrinsic_reward.protocol import ProtocolError, pack_state, unpack_state

MAX_RUNS = 32          # models kept at once, one per agent run
# A full table makes room for a new run by dropping the least recently used model only
# when that one has had no batch for this long: a live run's model is never dropped (a
# flood of foreign run ids is refused instead).
IDLE_SEC = 600.0


class RunModels:
    """The models of ``method`` by run id; ``clock`` gives seconds (monotonic)."""

    def __init__(self, method, max_runs=MAX_RUNS, idle_sec=IDLE_SEC, clock=time.monotonic):
        self.method, self.max_runs, self.idle_sec, self.clock = \
            method, max_runs, idle_sec, clock
        self.models = OrderedDict()   # run id -> (model key, IntrinsicRewarder, last use)
        self.pending = {}             # run id -> the state its model starts from

    def model(self, batch):
        """The model of the batch's run (``protocol.unpack_transitions``'s dict), made on
        its first batch; ProtocolError when the batch does not fit it or the table is full
        of live runs."""
        run = batch["run_id"]
        key = (batch["obs"].shape[1], batch["actions"].shape[1], batch["seed"],
               batch["normalise"])
        now = self.clock()
        if run in self.models:
            model_key, rewarder, _ = self.models[run]
            if model_key != key:
                raise ProtocolError(f"run {run}: the batch's sizes, seed or normalisation "
                                    "differ from its model's", "model")
            self.models[run] = (model_key, rewarder, now)
            self.models.move_to_end(run)                         # the most recent, last
            return rewarder
        if len(self.models) >= self.max_runs:
            oldest = next(iter(self.models))
            if now - self.models[oldest][2] < self.idle_sec:
                raise ProtocolError(
                    f"run {run}: this node serves {self.max_runs} runs that had a batch "
                    f"within {self.idle_sec:g} s; a new run waits until one is idle",
                    "capacity")
            del self.models[oldest]
        rewarder = IntrinsicRewarder(self.method, key[0], key[1], seed=key[2],
                                     normalise=key[3])
        if run in self.pending:
            try:
                rewarder.load_state_dict(self.pending.pop(run))
            except Exception as error:  # noqa: BLE001 - a foreign payload: any misfit is refused
                raise ProtocolError(f"run {run}: its saved state does not fit the model "
                                    f"({error})", "model") from None
        self.models[run] = (key, rewarder, now)
        return rewarder

    def get(self, run):
        """The serialized state of the run's model (or of its pending state); b"" when the
        run has neither."""
        state = self.models[run][1].state_dict() if run in self.models \
            else self.pending.get(run)
        return b"" if state is None else pack_state(state)

    def set(self, run, payload):
        """The serialized state the run's model starts from, before its first batch."""
        state = unpack_state(payload)
        if run in self.models:
            raise ProtocolError(f"run {run} has a model already; a state is set before a "
                                "run's first batch (a resumed run is a new run id)", "state")
        if run not in self.pending and len(self.pending) >= self.max_runs:
            raise ProtocolError(f"run {run}: {self.max_runs} states wait for their runs' "
                                "first batch already", "capacity")
        self.pending[run] = state
