"""The agent's access to its plants' parameters over ROS (DESIGN §3): find each plant's
node, call its parameter services with resends, read every plant's ``mode``. Used by
:class:`cartpole_sim.plant_client.RemotePlants`; a plant that does not answer is a
:class:`PlantTimeoutError` naming only the silent ones.
"""
import time

from rcl_interfaces.srv import GetParameters, ListParameters, SetParameters

from cartpole_sim.ros_common.process import JobError
from cartpole_sim.ros_common.waiting import spin_until

MODES = ("lockstep", "realtime")    # a plant's read-only `mode` parameter (DESIGN §3)
PARAMETER_SERVICES = {"set_parameters": SetParameters, "get_parameters": GetParameters,
                      "list_parameters": ListParameters}
PARAMETER_RESEND_SEC = 2.0          # a parameter request unanswered this long is sent again


class PlantTimeoutError(JobError):
    """A plant did not answer within the timeout."""


def wait_for_plants(executor, done, what, timeout):
    """Spin until ``done()``; PlantTimeoutError naming ``what`` (a string, or a callable
    giving one at that moment) after ``timeout`` seconds."""
    def timed_out():
        return PlantTimeoutError(
            f"{what() if callable(what) else what}: no answer within {timeout:g} s "
            "(is the sim or bridge running, in this ROS_DOMAIN_ID?)")
    spin_until(executor, done, timeout, timed_out)


class PlantParameters:
    """The parameter services of the plant node in each of ``namespaces``."""

    def __init__(self, node, executor, namespaces, timeout):
        self.node, self.executor = node, executor
        self.namespaces, self.timeout = namespaces, timeout
        self._clients = []

    def connect(self):
        """Find each plant's node and wait until its parameter services are ready."""
        for namespace in self.namespaces:
            node = self._plant_node(namespace)
            self._clients.append({name: self.node.create_client(kind, f"{node}/{name}")
                                  for name, kind in PARAMETER_SERVICES.items()})
        for namespace, clients in zip(self.namespaces, self._clients):
            wait_for_plants(self.executor,
                            lambda: all(c.service_is_ready() for c in clients.values()),
                            f"plant {namespace}: its parameter services", self.timeout)

    def _plant_node(self, namespace):
        """``<namespace>/<node>``, the plant node (sim or bridge) living in ``namespace``
        (the owner of a ``set_parameters`` service there), once the ROS graph lists it."""
        found = []

        def lookup():
            for service, _ in self.node.get_service_names_and_types():
                head, _, tail = service.rpartition("/")
                if tail == "set_parameters" and head.rpartition("/")[0] == namespace:
                    found.append(head)
                    return True
            return False

        wait_for_plants(self.executor, lookup,
                        f"plant {namespace}: a node with parameters in {namespace}", self.timeout)
        return found[0]

    def read_mode(self):
        """(the plants' one ``mode``, [the parameter names each declares]); JobError unless
        every plant declares a known mode and all the same one."""
        everything = {i: ListParameters.Request() for i in range(len(self.namespaces))}
        declared = [set(answer.result.names) for answer in
                    self.call_each("list_parameters", everything, "listing parameters")]
        for namespace, names in zip(self.namespaces, declared):
            if "mode" not in names:
                raise JobError(f"plant {namespace} declares no 'mode' parameter (a plant of "
                               f"DESIGN §3 has one of {', '.join(MODES)})")
        ask = {i: GetParameters.Request(names=["mode"]) for i in range(len(self.namespaces))}
        modes = [answer.values[0].string_value for answer in
                 self.call_each("get_parameters", ask, "reading mode")]
        for namespace, value in zip(self.namespaces, modes):
            if value not in MODES:
                raise JobError(f"plant {namespace} has mode {value!r}; known: "
                               f"{', '.join(MODES)}")
        if len(set(modes)) > 1:
            raise JobError("plants of both modes in one run (" + ", ".join(
                f"{ns} {value}" for ns, value in zip(self.namespaces, modes)) + "); drive "
                "lockstep and realtime plants in separate runs")
        return modes[0], declared

    def call_each(self, service, requests, what):
        """Call parameter ``service`` of plant i with ``requests[i]``; the responses in
        plant order. A service's first response can be lost to discovery (the server may
        not know the client's response reader yet, though the client sees the server): the
        same request is sent again every PARAMETER_RESEND_SEC until one answer comes, so
        a request must be one that may be served twice."""
        clients = {i: self._clients[i][service] for i in requests}
        calls = {i: [clients[i].call_async(r)] for i, r in requests.items()}
        resend_at = [time.monotonic() + PARAMETER_RESEND_SEC]

        def answered(i):
            return next((f for f in calls[i] if f.done()), None)

        def all_answered():
            if time.monotonic() >= resend_at[0]:
                resend_at[0] += PARAMETER_RESEND_SEC
                for i in calls:
                    if answered(i) is None:
                        calls[i].append(clients[i].call_async(requests[i]))
            return all(answered(i) is not None for i in calls)

        wait_for_plants(self.executor, all_answered, lambda: "plants " + ", ".join(
            self.namespaces[i] for i in calls if answered(i) is None) + f" ({what})",
            self.timeout)
        return [answered(i).result() for i in sorted(requests)]

    def destroy(self):
        for clients in self._clients:
            for client in clients.values():
                self.node.destroy_client(client)
