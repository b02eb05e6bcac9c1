"""``ros2 run intrinsic_reward node``: intrinsic rewards as a service to an agent over ROS.

    ros2 run intrinsic_reward node --ros-args -p method:=prediction_error -p agent:=/train

Subscribes ``<agent>/transitions`` and answers every batch on ``<agent>/rewards`` with
``[r_ex, r_im, r_aug]`` per row and the same batch and run ids (intrinsic_reward.protocol).
Parameters: ``method`` (``prediction_error`` | ``surprisal``), ``scale`` (C of eq. 4.1
for batches whose header leaves it to the node, i.e. sends a negative scale; the agents
send their own, decayed C), ``agent`` (the agent's namespace, default ``/train``),
``threads`` (torch threads, default 1: more only spin against the agent on a small
machine). A malformed batch (wrong width, NaN, another method than this node's) is
answered with an error the agent reports, and counted (one log line a second at most,
the counts by reason: cartpole_sim.ros_common.refusals), as are samples that are no
message of the topic's type; the node keeps running.
"""
import torch
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, UInt8MultiArray

from cartpole_sim.ros_common.names import normalise_namespace, topic_name
from cartpole_sim.ros_common.params import (THREADS_MAX, ParameterError, ParamSpec,
                                            declare_parameters)
from cartpole_sim.ros_common.process import run_node
from cartpole_sim.ros_common.refusals import RefusalCounter, counted_subscription, say_periodically
from intrinsic_reward import protocol
from intrinsic_reward.methods import METHODS
from intrinsic_reward.runs import RunModels

PARAMETERS = (
    ParamSpec("method", "prediction_error", str, choices=METHODS, read_only=True),
    ParamSpec("scale", 1.0, float, minimum=0.0, description="C of eq. 4.1 (see module doc)"),
    ParamSpec("agent", "/train", str, read_only=True, description="the agent's namespace"),
    ParamSpec("threads", 1, int, minimum=1, maximum=THREADS_MAX, read_only=True,
              description="torch threads (at most this machine's CPUs)"),
)


class IntrinsicRewardNode(Node):
    def __init__(self):
        super().__init__("intrinsic_reward")
        self.params = declare_parameters(self, PARAMETERS)
        try:
            agent = normalise_namespace(self.params["agent"])
        except ValueError as error:
            raise ParameterError(f"invalid value for parameter 'agent': {error}") \
                from None
        torch.set_num_threads(self.params["threads"])
        self.runs = RunModels(self.params["method"])
        self.publisher = self.create_publisher(
            Float64MultiArray, topic_name(agent, protocol.REWARDS_TOPIC),
            protocol.QUEUE_DEPTH)
        self.state_publisher = self.create_publisher(
            UInt8MultiArray, topic_name(agent, protocol.STATE_REPLY_TOPIC), protocol.QUEUE_DEPTH)
        self.refusals = {}              # topic -> RefusalCounter
        for msg_type, name, callback in (
                (Float64MultiArray, protocol.TRANSITIONS_TOPIC, self.on_transitions),
                (UInt8MultiArray, protocol.STATE_TOPIC, self.on_state)):
            topic = topic_name(agent, name)
            refusals = self.refusals[name] = RefusalCounter(topic, self.get_logger().warning)
            counted_subscription(self, msg_type, topic, callback, protocol.QUEUE_DEPTH,
                                 refusals)
        say_periodically(self, *self.refusals.values())
        self.get_logger().info(f"ready: method={self.params['method']} agent={agent}")

    def on_transitions(self, msg):
        try:
            batch = protocol.unpack_transitions(msg)
            if batch["method"] != self.params["method"]:
                raise protocol.ProtocolError(f"this node computes {self.params['method']}, the "
                                             f"batch asks for {batch['method']}", "method")
            rewarder = self.runs.model(batch)
            scale = batch["scale"] if batch["scale"] >= 0 else self.params["scale"]
            r_im, r_aug = rewarder(batch["obs"], batch["actions"], batch["next_obs"],
                                   batch["r_ex"], scale)
            self.publisher.publish(protocol.pack_rewards(batch["batch_id"], batch["run_id"],
                                                         batch["r_ex"], r_im, r_aug))
        except protocol.ProtocolError as error:
            batch_id, run_id = protocol.ids_of(msg.data)
            self.refusals[protocol.TRANSITIONS_TOPIC].refuse(
                error.reason, f"batch {batch_id} of run {run_id}: {error}")
            self.publisher.publish(protocol.pack_error(batch_id, run_id, str(error)))

    def on_state(self, msg):
        """``get``: the run's model state (or its pending one; empty without either);
        ``set``: the state the run's model starts from (its next batch makes it)."""
        try:
            kind, run, request, payload = protocol.unpack_state_request(msg)
        except protocol.ProtocolError as error:
            self.refusals[protocol.STATE_TOPIC].refuse(error.reason, str(error))
            return
        try:
            if kind == "get":
                reply = protocol.pack_state_reply(run, request, self.runs.get(run))
            else:
                self.runs.set(run, payload)
                reply = protocol.pack_state_reply(run, request)
        except protocol.ProtocolError as error:
            self.refusals[protocol.STATE_TOPIC].refuse(error.reason, f"{kind} of run {run}: "
                                                       f"{error}")
            reply = protocol.pack_state_reply(run, request, error=str(error))
        self.state_publisher.publish(reply)


def main(args=None):
    return run_node(IntrinsicRewardNode, "intrinsic_reward", args)
