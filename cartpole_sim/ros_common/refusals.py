"""Input messages a node refuses: counted by reason, said at most once a second
(issue 13 §2; what each node refuses: docs/architecture.md "Bad messages").

:class:`RefusalCounter` (no ROS) counts the refused messages of one topic by reason and
logs one line with all the counts: at once for the first refusal, then at most once per
period while more come; :func:`say_periodically` gives a node the timer that says the
last ones of a burst. :func:`counted_subscription` subscribes raw and deserializes each
sample itself, so a sample that is not a message of the topic's type (truncated or
malformed CDR, which Fast DDS drops unseen before a typed callback) is counted instead.
"""
import math
import time

MALFORMED_CDR = "malformed CDR"     # the reason of a sample that does not deserialize
NON_FINITE = "non-finite"           # the reason of a NaN/inf value where a number is needed
SAY_PERIOD_SEC = 1.0                # at most one line per counter and period


class RefusalCounter:
    """The refused messages of ``topic``: ``counts`` by reason, ``total``; ``log(line)``
    says them (``then``: what the node did with each, e.g. "0 V applied")."""

    def __init__(self, topic, log, then="", period=SAY_PERIOD_SEC, clock=time.monotonic):
        self.topic, self.then = topic, then
        self.counts = {}            # reason -> refused messages, in the order first seen
        self.last = ""              # what the latest refusal was
        self._log, self._period, self._clock = log, period, clock
        self._said_at = -math.inf
        self._unsaid = False

    @property
    def total(self):
        return sum(self.counts.values())

    def refuse(self, reason, detail=""):
        """Count one refused message; ``detail`` says what it was."""
        self.counts[reason] = self.counts.get(reason, 0) + 1
        self.last = f"{reason} ({detail})" if detail else reason
        self._unsaid = True
        self.say_if_due()

    def say_if_due(self):
        """Log :meth:`summary` if refusals came since the last line, a period ago or more."""
        now = self._clock()
        if self._unsaid and now - self._said_at >= self._period:
            self._said_at, self._unsaid = now, False
            self._log(self.summary())

    def summary(self):
        """'refused N message(s) on T so far (reason n, …); the last: …[; then]'."""
        counts = ", ".join(f"{reason} {n}" for reason, n in self.counts.items())
        return (f"refused {self.total} message(s) on {self.topic} so far ({counts}); "
                f"the last: {self.last}" + (f"; {self.then}" if self.then else ""))


def say_periodically(node, *counters):
    """A timer of ``node`` that says the counters' unsaid refusals once a period."""
    def say():
        for counter in counters:
            counter.say_if_due()
    return node.create_timer(SAY_PERIOD_SEC, say)


def counted_subscription(node, msg_type, topic, callback, qos, refusals, **kwargs):
    """``node.create_subscription(msg_type, topic, callback, qos)``, taking the samples
    raw and deserializing them here: one that is no ``msg_type`` is counted in
    ``refusals`` as :data:`MALFORMED_CDR` (the callback never sees it). About 10 µs a
    message more than a typed subscription; the hot path of a plant decodes its own."""
    from rclpy.serialization import deserialize_message

    def on_sample(data):
        try:
            msg = deserialize_message(data, msg_type)
        except RuntimeError:               # rclpy's RMWError: the bytes are not a msg_type
            refusals.refuse(MALFORMED_CDR, f"{len(data)} bytes")
            return
        callback(msg)

    return node.create_subscription(msg_type, topic, on_sample, qos, raw=True, **kwargs)
