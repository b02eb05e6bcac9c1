"""The Quanser device protocol (DESIGN §9), ROS-free: plain TCP, no framing or handshake.

The server sends one sample every 2 ms whether or not the client sends: four big-endian
float64 ``(x_raw m, θ_raw rad, ẋ m/s, θ̇ rad/s)``. The client sends one big-endian
float64, volts; the server holds the last value it received and clips at ±10 V.

:class:`DeviceLink` is the client: connect with a timeout and ``TCP_NODELAY``, read whole
32-byte samples (short reads are joined), drain the backlog (every sample is given, the
newest is the one answered), send exactly 8 bytes per command. Every failure is a
:class:`LinkError` that says what happened (refused, closed, silent).
"""
import select
import socket
import struct
import time

DEFAULT_PORT = 9095
DEVICE_PERIOD = 0.002                 # s between samples of the 500 Hz server build
SAMPLE = struct.Struct(">4d")         # x_raw, theta_raw, x_dot, theta_dot
COMMAND = struct.Struct(">d")         # volts
SAMPLE_SIZE = SAMPLE.size             # 32
COMMAND_SIZE = COMMAND.size           # 8

CONNECT_TIMEOUT = 2.0                 # s for the TCP connect
SILENCE_TIMEOUT = 0.05                # s without a sample: the link is lost (DESIGN §9)
FIRST_SAMPLE_TIMEOUT = 1.0            # s a new connection may take to send its first one
RECEIVE_CHUNK = 256 * SAMPLE_SIZE     # bytes asked of one recv

RATE_HZ = 500.0                       # the server build the bridge needs
RATE_TOLERANCE_HZ = 5.0
KNOWN_BUILDS_HZ = (500.0, 250.0, 100.0)
BUILD_MATCH = 0.05                    # a rate within 5 % of a build's is that build
RATE_WINDOW = 1.0                     # s of samples that measure the rate


def pack_sample(x_raw, theta_raw, x_dot, theta_dot):
    """The 32 bytes of one device sample."""
    return SAMPLE.pack(x_raw, theta_raw, x_dot, theta_dot)


def unpack_sample(data):
    """(x_raw, θ_raw, ẋ, θ̇) of 32 bytes."""
    return SAMPLE.unpack(data)


def pack_command(volts):
    """The 8 bytes of one voltage command."""
    return COMMAND.pack(volts)


def unpack_command(data):
    """The volts of 8 bytes."""
    return COMMAND.unpack(data)[0]


class LinkError(ConnectionError):
    """The device cannot be reached or stopped talking; the message says which."""


class DeviceLink:
    """One TCP connection to the device's server. Not thread-safe: one I/O thread owns it."""

    def __init__(self, host, port=DEFAULT_PORT, connect_timeout=CONNECT_TIMEOUT,
                 silence_timeout=SILENCE_TIMEOUT, first_sample_timeout=FIRST_SAMPLE_TIMEOUT):
        self.address = (host, int(port))
        self.connect_timeout = float(connect_timeout)
        self.silence_timeout = float(silence_timeout)
        self.first_sample_timeout = float(first_sample_timeout)
        self._socket = None
        self._buffer = bytearray()
        self.samples = 0          # samples received on this connection
        self.dropped = 0          # of them, older ones skipped by draining the backlog
        self.commands = 0         # commands sent on this connection

    @property
    def connected(self):
        return self._socket is not None

    def where(self):
        return f"{self.address[0]}:{self.address[1]}"

    def connect(self):
        """Open the connection (closing any previous one); LinkError when it fails."""
        self.close()
        try:
            sock = socket.create_connection(self.address, timeout=self.connect_timeout)
        except ConnectionRefusedError:
            raise LinkError(f"connection to {self.where()} refused (is the server model "
                            "running and listening on that port?)") from None
        except socket.timeout:
            raise LinkError(f"no answer from {self.where()} within "
                            f"{self.connect_timeout:g} s") from None
        except OSError as error:
            raise LinkError(f"cannot connect to {self.where()}: {error.strerror or error}") \
                from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self._socket = sock
        self._buffer = bytearray()
        self.samples = self.dropped = self.commands = 0

    def _receive(self, timeout):
        """Append what the socket has to the buffer, waiting up to ``timeout`` for it."""
        readable, _, _ = select.select([self._socket], [], [], max(timeout, 0.0))
        if not readable:
            return False
        try:
            data = self._socket.recv(RECEIVE_CHUNK)
        except BlockingIOError:
            return False
        except OSError as error:
            raise LinkError(f"connection to {self.where()} failed: {error}") from None
        if not data:
            raise LinkError(f"the server at {self.where()} closed the connection")
        self._buffer += data
        return True

    def read_samples(self):
        """Wait for a whole sample, drain what else arrived, return every whole sample
        consumed, oldest first (the answer goes to the newest; the older ones are
        counted as :attr:`dropped`). LinkError when no whole sample came within
        ``silence_timeout`` (``first_sample_timeout`` for the first sample of a
        connection)."""
        if self._socket is None:
            raise LinkError(f"not connected to {self.where()}")
        silence = self.silence_timeout if self.samples else self.first_sample_timeout
        deadline = time.monotonic() + silence
        while len(self._buffer) < SAMPLE_SIZE:
            if self._receive(deadline - time.monotonic()) or time.monotonic() < deadline:
                continue
            if not self._receive(0.0):        # a last look: this process may have slept
                raise LinkError(f"no sample from {self.where()} for {silence * 1000:g} ms")
        while self._receive(0.0):
            pass
        count = len(self._buffer) // SAMPLE_SIZE
        samples = [SAMPLE.unpack_from(self._buffer, i * SAMPLE_SIZE) for i in range(count)]
        del self._buffer[:count * SAMPLE_SIZE]
        self.samples += count
        self.dropped += count - 1
        return samples

    def send(self, volts):
        """Send one command: exactly 8 bytes (LinkError when the connection is gone)."""
        if self._socket is None:
            raise LinkError(f"not connected to {self.where()}")
        data = COMMAND.pack(volts)
        try:
            sent = self._socket.send(data)
            if sent < COMMAND_SIZE:           # a full send buffer: finish this one command
                self._socket.settimeout(self.silence_timeout)
                self._socket.sendall(data[sent:])
                self._socket.setblocking(False)
        except OSError as error:
            raise LinkError(f"sending to {self.where()} failed: {error}") from None
        self.commands += 1

    def close(self, final_volts=0.0):
        """Send ``final_volts`` (0 V; None sends nothing) if still possible, then close."""
        sock, self._socket = self._socket, None
        if sock is None:
            return
        try:
            if final_volts is not None:
                sock.settimeout(self.silence_timeout)
                sock.sendall(COMMAND.pack(final_volts))
        except OSError:
            pass
        finally:
            sock.close()


def measure_rate(link, window=RATE_WINDOW, volts=0.0):
    """The server's sample rate in Hz over ``window`` seconds, answering each sample with
    ``volts``: samples counted over the time between the first and the last read."""
    link.read_samples()
    link.send(volts)
    start = time.monotonic()
    counted, now = 0, start
    while now - start < window:
        counted += len(link.read_samples())
        link.send(volts)
        now = time.monotonic()
    return counted / (now - start)


def rate_problem(rate_hz):
    """Why a server that sends ``rate_hz`` cannot be used, or None (500 ± 5 Hz)."""
    if abs(rate_hz - RATE_HZ) <= RATE_TOLERANCE_HZ:
        return None
    builds = [b for b in KNOWN_BUILDS_HZ if abs(rate_hz - b) <= BUILD_MATCH * b]
    if builds == [RATE_HZ]:
        seems = (f"the {RATE_HZ:g} Hz build, but {abs(rate_hz - RATE_HZ):.1f} Hz off: the "
                 "control PC's timing is off (is it overloaded?)")
    elif builds:
        seems = f"it seems to be the {builds[0]:g} Hz build of the server model"
    else:
        seems = "no known build of the server model sends at that rate"
    return (f"the server sends {rate_hz:.1f} samples/s, not {RATE_HZ:g} ± "
            f"{RATE_TOLERANCE_HZ:g} Hz: {seems}; the bridge needs the {RATE_HZ:g} Hz build")
