"""The device protocol's client (hw_bridge.link) against a tiny TCP server in the test:
whole samples from short reads, the newest of a backlog, 8-byte commands, clear errors;
then the I/O loop (hw_bridge.io_loop) over a scripted link in device time."""
import math
import socket
import threading
import time

import numpy as np
import pytest

from hw_bridge import link
from hw_bridge.device_model import DeviceModel, PhysicsSource
from hw_bridge.io_loop import DeviceLoop
from hw_bridge.link import DeviceLink, LinkError, pack_sample, rate_problem
from hw_bridge.safety import Safety


class TinyServer:
    """Accepts one client; the test writes raw bytes to it and reads what it sent."""

    def __init__(self):
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.client = None
        self._accepted = threading.Thread(target=self._accept, daemon=True)
        self._accepted.start()

    def _accept(self):
        self.client, _ = self.listener.accept()

    def connected(self, timeout=5.0):
        self._accepted.join(timeout)
        assert self.client is not None, "no client connected"
        return self.client

    def received(self, size, timeout=5.0):
        sock = self.connected()
        sock.settimeout(timeout)
        data = b""
        while len(data) < size:
            chunk = sock.recv(size - len(data))
            if not chunk:
                break
            data += chunk
        return data

    def close(self):
        for sock in (self.client, self.listener):
            if sock is not None:
                sock.close()


@pytest.fixture
def server():
    made = TinyServer()
    yield made
    made.close()


@pytest.fixture
def client(server):
    device = DeviceLink("127.0.0.1", server.port)
    device.connect()
    server.connected()
    yield device
    device.close(final_volts=None)


def test_codec_is_big_endian_32_and_8_bytes():
    data = pack_sample(0.5, -1.0, 2.0, 3.0)
    assert len(data) == 32 and data[:8] == bytes.fromhex("3fe0000000000000")
    assert link.unpack_sample(data) == (0.5, -1.0, 2.0, 3.0)
    assert link.pack_command(-2.5) == bytes.fromhex("c004000000000000")
    assert link.unpack_command(link.pack_command(1.25)) == 1.25


def test_the_connection_is_nodelay(client):
    assert client._socket.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)


def test_short_reads_make_one_whole_sample(server, client):
    data = pack_sample(0.1, 0.2, 0.3, 0.4)
    sock = server.connected()
    for piece in (data[:3], data[3:17], data[17:31]):
        sock.sendall(piece)
        time.sleep(0.005)
    sender = threading.Timer(0.01, lambda: sock.sendall(data[31:]))
    sender.start()
    assert client.read_samples() == [(0.1, 0.2, 0.3, 0.4)]
    sender.join()
    assert (client.samples, client.dropped) == (1, 0)


def test_a_backlog_is_drained_giving_every_sample_in_order(server, client):
    sock = server.connected()
    sock.sendall(b"".join(pack_sample(i, 0.0, 0.0, 0.0) for i in range(5))
                 + pack_sample(9.0, 0, 0, 0)[:10])
    reads = [client.read_samples()]
    while sum(map(len, reads)) < 5:                      # TCP may deliver it in parts
        reads.append(client.read_samples())
    assert [s for read in reads for s in read] == [(float(i), 0.0, 0.0, 0.0) for i in range(5)]
    assert (client.samples, client.dropped) == (5, 5 - len(reads))
    sock.sendall(pack_sample(9.0, 0, 0, 0)[10:])         # the partial sample completes
    assert client.read_samples() == [(9.0, 0.0, 0.0, 0.0)]


def test_commands_are_8_bytes_and_close_sends_0_V(server, client):
    client.send(1.5)
    client.send(-7.25)
    assert server.received(16) == link.pack_command(1.5) + link.pack_command(-7.25)
    client.close()
    assert server.received(8) == link.pack_command(0.0)
    assert server.received(1, timeout=1.0) == b""                       # then closed
    with pytest.raises(LinkError, match="not connected"):
        client.send(1.0)


def test_refused_closed_and_silent_are_clear_errors(server, client):
    free = socket.create_server(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()
    with pytest.raises(LinkError, match=rf"connection to 127.0.0.1:{port} refused"):
        DeviceLink("127.0.0.1", port).connect()
    start = time.monotonic()
    with pytest.raises(LinkError, match=r"no sample from 127.0.0.1:\d+ for 1000 ms"):
        client.read_samples()                       # a new connection's first sample: 1 s
    assert time.monotonic() - start >= 1.0
    server.connected().sendall(pack_sample(0, 0, 0, 0))
    client.read_samples()
    start = time.monotonic()
    with pytest.raises(LinkError, match=r"no sample from 127.0.0.1:\d+ for 50 ms"):
        client.read_samples()
    assert time.monotonic() - start >= 0.05
    server.connected().close()
    with pytest.raises(LinkError, match="closed the connection"):
        client.read_samples()


@pytest.mark.parametrize("rate, words", [
    (500.0, None), (504.9, None), (495.1, None),
    (100.2, "100.2 samples/s, not 500 ± 5 Hz: it seems to be the 100 Hz build"),
    (249.0, "it seems to be the 250 Hz build"),
    (506.0, "the 500 Hz build, but 6.0 Hz off: the control PC's timing is off"),
    (333.0, "no known build of the server model sends at that rate"),
])
def test_rate_problems_name_the_build(rate, words):
    problem = rate_problem(rate)
    if words is None:
        assert problem is None
    else:
        assert words in problem and "the bridge needs the 500 Hz build" in problem


# --- the I/O loop over a scripted link (device time, no sockets) --------------------------

class ModelLink:
    """A Link whose samples come from a DeviceModel: ``pace`` 0, one tick per read, as
    fast as the loop reads; else one tick every ``pace`` seconds of wall time since the
    connection, like a server: a read waits for the next one and gives every one due."""

    def __init__(self, model, pace=0.0):
        self.model = model
        self.pace = pace
        self.connected = False
        self.sent = []
        self.closed_with = []
        self.fail_next_read = False

    def connect(self):
        self.connected = True
        self._since, self._given = time.monotonic(), 0

    def read_samples(self):
        if self.fail_next_read:
            self.fail_next_read = False
            raise LinkError("no sample from model for 50 ms")
        if not self.pace:
            return [self.model.tick()]
        time.sleep(max(0.0, self._since + (self._given + 1) * self.pace - time.monotonic()))
        due = max(1, int((time.monotonic() - self._since) / self.pace) - self._given)
        self._given += due
        return [self.model.tick() for _ in range(due)]

    def send(self, volts):
        self.sent.append(volts)
        self.model.command(volts)

    def close(self, final_volts=0.0):
        if self.connected:
            self.closed_with.append(final_volts)
            self.model.command(final_volts)
        self.connected = False

    def where(self):
        return "model"


class Sink:
    """Collects states; raises once at ``fail_at`` (a bug in the publishing code)."""

    def __init__(self, fail_at=None):
        self.states = []
        self.reports = []
        self.fail_at = fail_at

    def publish_state(self, tick, state, volts):
        if tick == self.fail_at:
            self.fail_at = None
            raise RuntimeError("publishing failed")
        self.states.append((tick, state, volts))

    def report(self, level, text):
        self.reports.append((level, text))


def running_loop(sink, hold_upright=True, pace=0.0):
    """A DeviceLoop running over a ModelLink (cart 0.2 m left of the centre)."""
    model = DeviceModel(PhysicsSource(np.random.default_rng(0), start_x=-0.2,
                                      hold_upright=hold_upright))
    device = ModelLink(model, pace)
    device.connect()
    loop = DeviceLoop(device, Safety(), sink)
    loop.start()
    return loop, device


def test_loop_resets_then_publishes_centred_wrapped_states():
    sink = Sink()
    loop, device = running_loop(sink)
    try:
        success, message = loop.reset("upright")
        assert success, message
        k = int(message.split("tick=")[1])
        assert message == f"episode=1 tick={k}"
        first = next(s for s in sink.states if s[0] == k)
        (x, theta, _, _), volts = first[1], first[2]
        assert abs(x) <= 0.0075 and volts == 0.0
        assert abs(abs(theta) - math.pi) <= 0.1 and -math.pi <= theta < math.pi
        ticks = [s[0] for s in sink.states]
        assert ticks == list(range(1, len(ticks) + 1))        # one state per sample
        assert len(device.sent) >= len(ticks)                  # one command per sample
    finally:
        loop.stop()
    assert device.closed_with == [0.0]


class BurstLink(ModelLink):
    """A server that sends its samples in bursts of ``size`` (a read gets them all)."""

    def __init__(self, model, size):
        super().__init__(model)
        self.size, self.reads = size, 0

    def read_samples(self):
        self.reads += 1
        return [self.model.tick() for _ in range(self.size)]


def test_samples_that_arrive_together_are_each_published_and_the_newest_answered():
    sink = Sink()
    model = DeviceModel(PhysicsSource(np.random.default_rng(0), start_x=-0.2,
                                      hold_upright=True))
    device = BurstLink(model, 5)
    device.connect()
    loop = DeviceLoop(device, Safety(), sink)
    loop.start()
    try:
        success, message = loop.reset("upright")
        assert success, message
        wait_until(lambda: len(sink.states) > 500)
    finally:
        loop.stop()
    ticks = [tick for tick, _, _ in sink.states]
    assert ticks == list(range(1, len(ticks) + 1))             # every sample, once, in order
    reads = len(ticks) // 5
    assert len(device.sent) in (reads, reads + 1)               # one command per read
    # a burst's older samples carry the voltage in force (the last one sent), its newest
    # the one sent in answer to it
    sent = iter(device.sent)
    in_force = 0.0
    for start in range(0, 5 * reads, 5):
        burst = [volts for _, _, volts in sink.states[start:start + 5]]
        answer = next(sent)
        assert burst == [in_force] * 4 + [answer]
        in_force = answer
    assert loop.stats.dropped == 4 * device.reads              # answered together


def test_a_reconnection_to_another_server_build_is_refused():
    sink = Sink()
    model = DeviceModel(PhysicsSource(np.random.default_rng(0), hold_upright=False))
    device = ModelLink(model, pace=link.DEVICE_PERIOD)
    loop = DeviceLoop(device, Safety(), sink)
    loop.open()                                  # the 500 Hz build: accepted
    assert abs(loop.rate_hz - 500.0) <= 5.0
    loop.start()
    try:
        wait_until(lambda: len(sink.states) > 50)
        device.pace = 2 * link.DEVICE_PERIOD      # the model restarted as the 250 Hz build
        device.fail_next_read = True              # (the connection dropped meanwhile)
        wait_until(lambda: any("250 Hz build" in text for _, text in sink.reports), 20.0)
        level, text = next(r for r in sink.reports if "250 Hz build" in r[1])
        assert level == "error" and text.startswith("reconnecting: model: the server sends ")
        published = len(sink.states)
        for _ in range(3):    # a reset asked while the loop reconnects is answered at once
            started = time.monotonic()
            success, message = loop.reset("hanging")
            assert not success and time.monotonic() - started < 5.0, message
            assert "link" in message, message
        assert len(sink.states) == published      # nothing from a refused server
        assert loop.safety.status()[0].value == "fault"
    finally:
        loop.stop()
    assert device.closed_with[-1] == 0.0


def test_an_aborted_reset_answers_and_sends_0_V():
    sink = Sink()
    # paced (1 ms a tick), so the 2 s push at -1.5 V lasts a second of wall time at least
    loop, device = running_loop(sink, hold_upright=False, pace=0.001)
    answers = []
    caller = threading.Thread(target=lambda: answers.append(loop.reset("hanging")))
    try:
        caller.start()
        wait_until(lambda: sink.states and sink.states[-1][2] == -1.5)   # calibrating
        loop.abort_reset("the bridge was deactivated")
        caller.join(10.0)
        assert answers == [(False, "reset aborted: the bridge was deactivated")]
        aborted = sink.states[-1][0]
        wait_until(lambda: sink.states[-1][0] > aborted + 10)
        assert not any(v for k, _, v in sink.states if k > aborted + 1)
        assert loop.safety.status()[0].value == "needs reset"
    finally:
        loop.stop()


def test_an_error_in_the_loop_sends_0_V_reconnects_and_refuses_commands():
    sink = Sink(fail_at=200)      # at the server's pace: the reconnection checks the rate
    loop, device = running_loop(sink, hold_upright=False, pace=link.DEVICE_PERIOD)
    try:
        wait_until(lambda: loop.safety.counters.link_faults == 1 and device.connected
                   and sink.states and sink.states[-1][0] > 1000)
        assert device.closed_with[0] == 0.0
        assert [level for level, _ in sink.reports][:1] == ["error"]
        assert "publishing failed" in sink.reports[0][1]
        ticks = [s[0] for s in sink.states]
        assert 200 not in ticks and ticks[199] > 200          # time went on, never back
        state, reason = loop.safety.status()
        assert state.value == "fault" and "bridge error RuntimeError" in reason
    finally:
        loop.stop()
    assert device.closed_with[-1] == 0.0


def wait_until(predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)
