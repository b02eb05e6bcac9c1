"""Intrinsic rewards from the IM node over ROS (``<agent>/transitions`` → ``<agent>/rewards``,
layout in intrinsic_reward.protocol). A node that stays silent for ``timeout`` seconds,
refuses a batch or answers it with anything but its rewards stops the run with a clear
error; answers to other runs are skipped, and samples that are no answer at all counted
(cartpole_sim.ros_common.refusals). The node keeps this run's model under
the run's id; its state comes into the run's checkpoint (``<agent>/intrinsic_state``) and
goes back into the node on resume, so a resumed run continues exactly."""
import random
from collections import deque

import numpy as np
from std_msgs.msg import Float64MultiArray, UInt8MultiArray

from cartpole_sim.ros_common.names import topic_name
from cartpole_sim.ros_common.process import JobError
from cartpole_sim.ros_common.refusals import RefusalCounter, counted_subscription, say_periodically
from cartpole_sim.ros_common.waiting import spin_until
from intrinsic_reward import protocol
from rl_agent.intrinsic import ScheduledSource


class RosIntrinsic(ScheduledSource):
    """R_im from the IM node (an :class:`rl_agent.intrinsic.IntrinsicSource`); the model
    lives in the node, its state is fetched for every checkpoint."""

    def __init__(self, node, executor, *args, timeout=10.0, **kwargs):
        super().__init__(*args, **kwargs)
        self.node, self.executor, self.timeout = node, executor, float(timeout)
        namespace = node.get_fully_qualified_name()
        self.transitions_topic = topic_name(namespace, protocol.TRANSITIONS_TOPIC)
        self.rewards_topic = topic_name(namespace, protocol.REWARDS_TOPIC)
        self.publisher = node.create_publisher(Float64MultiArray, self.transitions_topic,
                                               protocol.QUEUE_DEPTH)
        self.refusals = RefusalCounter(self.rewards_topic, node.get_logger().warning)
        self.inbox = deque()
        self.subscription = counted_subscription(node, Float64MultiArray, self.rewards_topic,
                                                 self.inbox.append, protocol.QUEUE_DEPTH,
                                                 self.refusals)
        self.batch_id = 0
        # one id per run session: the node keeps a model per id
        self.run_id = random.SystemRandom().randrange(protocol.MAX_RUN_ID)
        self.request_id = 0
        self.state_publisher = node.create_publisher(
            UInt8MultiArray, topic_name(namespace, protocol.STATE_TOPIC), protocol.QUEUE_DEPTH)
        state_reply_topic = topic_name(namespace, protocol.STATE_REPLY_TOPIC)
        self.state_refusals = RefusalCounter(state_reply_topic, node.get_logger().warning)
        self.state_inbox = deque()
        self.state_subscription = counted_subscription(
            node, UInt8MultiArray, state_reply_topic, self.state_inbox.append,
            protocol.QUEUE_DEPTH, self.state_refusals)
        say_periodically(node, self.refusals, self.state_refusals)

    def _spin_until(self, done, what):
        spin_until(self.executor, done, self.timeout, lambda: JobError(
            f"intrinsic reward node: {what}: no answer within {self.timeout:g} s (is "
            f"'ros2 run intrinsic_reward node --ros-args -p method:={self.method}' running?)"))

    def _answer(self, inbox, ids, expected, refusals, what):
        """Spin until ``inbox`` holds the message whose ``ids(msg)`` are ``expected``;
        others (answers to another run or an earlier request) are dropped, and those
        without ids counted in ``refusals``."""
        answer = []

        def answered():
            while inbox and not answer:
                msg = inbox.popleft()
                found = ids(msg)
                if found == expected:
                    answer.append(msg)
                elif found is None:
                    refusals.refuse("no ids", f"waiting for {what}")
            return bool(answer)

        self._spin_until(answered, what)
        return answer[0]

    def _state_request(self, kind, payload=b""):
        """Send a ``get`` or ``set`` of this run's model state; the reply's payload."""
        request = self.request_id
        self.request_id += 1
        self.state_publisher.publish(protocol.pack_state_request(kind, self.run_id, request,
                                                                 payload))
        reply = self._answer(self.state_inbox, protocol.state_reply_ids, (self.run_id, request),
                             self.state_refusals, f"{kind} of the model state")
        try:
            return protocol.unpack_state_reply(reply)[2]
        except protocol.ProtocolError as error:
            raise JobError(f"intrinsic reward node refused the {kind} of the model state: "
                           f"{error}") from None

    def connect(self):
        self._spin_until(lambda: self.publisher.get_subscription_count() > 0
                         and self.subscription.get_publisher_count() > 0
                         and self.state_publisher.get_subscription_count() > 0
                         and self.state_subscription.get_publisher_count() > 0,
                         f"connecting {self.transitions_topic} and {self.rewards_topic}")
        return self

    def state_dict(self):
        """The node's model of this run ({} before its first batch)."""
        payload = self._state_request("get")
        if not payload:
            return {}
        try:
            return protocol.unpack_state(payload)
        except protocol.ProtocolError as error:
            raise JobError(f"intrinsic reward node sent an unusable model state: "
                           f"{error}") from None

    def load_state_dict(self, state):
        """The node's model of this run starts from ``state`` (a resumed run)."""
        if state:
            self._state_request("set", protocol.pack_state(state))

    def request(self, obs, actions, next_obs, r_ex):
        """Publish the batch now; the node answers while the agent goes on."""
        scale = self.scale
        batch_id = self.batch_id
        self.batch_id += 1
        self.publisher.publish(protocol.pack_transitions(
            batch_id, self.run_id, self.method, obs, actions, next_obs, r_ex, scale, self.seed,
            self.normalise))
        return RequestedRewards(self, batch_id, r_ex, scale)

    def answer_of(self, batch_id, r_ex, scale):
        """(r_im, r_aug, C) of batch ``batch_id``, waiting for the node's answer."""
        answer = self._answer(self.inbox, protocol.rewards_ids, (batch_id, self.run_id),
                              self.refusals, f"batch {batch_id}")
        source = f"intrinsic reward node, batch {batch_id}"
        try:
            echoed, r_im, r_aug = protocol.unpack_rewards(answer, len(r_ex))
        except protocol.ProtocolError as error:
            raise JobError(f"{source}: {error}") from None
        if not np.array_equal(echoed, np.asarray(r_ex, dtype=np.float64).ravel()):
            raise JobError(f"{source}: the answer's r_ex are not the batch's (an answer to "
                           "another batch?)")
        return self.checked(source, r_im, r_aug, scale)


class RequestedRewards:
    """A batch sent to the IM node; :meth:`result` waits for its answer."""

    def __init__(self, source, batch_id, r_ex, scale):
        self.source, self.batch_id, self.r_ex, self.scale = source, batch_id, r_ex, scale

    def result(self):
        return self.source.answer_of(self.batch_id, self.r_ex, self.scale)
