"""The agent's side of DESIGN §3's isolation: each plant it drives is one plant with this
node as its one commander (``contract.sharing_problem`` reads the ROS graph), and a plant
that refused resets this node did not ask for (a second reset client that came and went
between looks) stops the run too. :class:`Isolation` serves ``plant_client.RemotePlants``.
"""
from cartpole_sim import contract
from cartpole_sim.ros_common.process import JobError
from cartpole_sim.ros_common.waiting import spin_until

# A killed process's endpoints stay in the ROS graph until its DDS participant lease ends
# (Fast DDS: 20 s), e.g. a resumed run's own killed predecessor: at connect, a sharing
# problem must outlive this before it is taken for a live second commander.
SETTLE_SEC = 30.0


class Isolation:
    """Checks of the plants in ``namespaces`` (by index) for ``node``."""

    def __init__(self, node, executor, namespaces):
        self.node, self.executor, self.namespaces = node, executor, namespaces
        self._own_refusals = [0] * len(namespaces)          # refused resets this node asked
        self._foreign_refusals = [None] * len(namespaces)   # a plant's others, at first look

    def settle(self, indices):
        """Wait until every plant of ``indices`` is alone (up to SETTLE_SEC), else
        JobError."""
        found = []                      # the problems of the last look: (namespace, why)
        namespaces = [self.namespaces[i] for i in indices]

        def alone():
            first_look = not found
            found[:] = [(ns, why) for ns in namespaces
                        for why in [contract.sharing_problem(self.node, ns)] if why]
            if found and first_look:
                self.node.get_logger().warning(
                    f"plant {found[0][0]}: {found[0][1]}; waiting up to {SETTLE_SEC:g} s "
                    "for it to go (a process killed moments ago stays in the ROS graph "
                    "until its DDS lease ends)")
            return not found

        spin_until(self.executor, alone, SETTLE_SEC, lambda: JobError(
            f"plant {found[0][0]}: {found[0][1]} (for {SETTLE_SEC:g} s)"))

    def check(self, indices):
        """JobError unless each plant of ``indices`` is alone now."""
        for i in indices:
            problem = contract.sharing_problem(self.node, self.namespaces[i])
            if problem is not None:
                raise JobError(f"plant {self.namespaces[i]}: {problem}")

    def refused(self, i):
        """Plant i refused one of this node's resets as shared."""
        self._own_refusals[i] += 1

    def check_answer(self, i, message):
        """JobError when plant i's successful reset answer counts refused resets this node
        did not ask for since the plant's first answer (what it refused before that is not
        this run's)."""
        refused = contract.reset_refusals(message)
        if refused is None:                  # a plant that does not count them
            return
        foreign = refused - self._own_refusals[i]
        if self._foreign_refusals[i] is None:
            self._foreign_refusals[i] = foreign
        elif foreign > self._foreign_refusals[i]:
            raise JobError(
                f"plant {self.namespaces[i]} refused {foreign - self._foreign_refusals[i]} "
                "reset(s) from another client since this node's previous reset (its log "
                "says what it found); a plant has exactly one commander")

    def new_process(self, i):
        """Plant i is a new process: its count of refused resets starts afresh."""
        self._foreign_refusals[i] = None
