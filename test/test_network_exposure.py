"""Who can reach a run (ros_common/environment.py): a sim started with the defaults is
reached from this machine only, and the documented opt-in opens it to another host.

The other host is a network namespace joined to this one by a veth pair (one subnet,
multicast on); a probe there tries as hard as a user could (subnet discovery plus a
static peer at this side's address, though multicast alone finds an opted-in sim) to
see the sims' topics and call their resets.
Run as a script this file is that probe: ``python test_network_exposure.py NS...``
prints one JSON line.
"""
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pytest

from cartpole_sim.ros_common.environment import (DISCOVERY_VARIABLES, LOOPBACK_PROFILE,
                                                 PROFILES_VARIABLE, add_profiles,
                                                 prepare_environment)
from cartpole_sim.ros_common.launch import start_child

CLOSED, OPEN = "/exposure_closed", "/exposure_open"
# The probe keeps looking this long after its first answered reset: a closed sim that
# were reachable would have answered by then (the open one answers within ~2 s).
WATCH_AFTER_FIRST_ANSWER = 10.0
PROBE_DEADLINE = 30.0
DEFAULTS = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "", PROFILES_VARIABLE: ""}   # nothing chosen
OPT_IN = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", PROFILES_VARIABLE: ""}
# What a user may set to choose who their processes discover, one example each.
USER_CHOICES = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "ROS_STATIC_PEERS": "192.0.2.7",
                "ROS_DISCOVERY_SERVER": "192.0.2.7:11811",
                PROFILES_VARIABLE: "/home/user/fastdds.xml"}


def test_the_loopback_default_gives_way_to_any_discovery_choice_of_the_user(monkeypatch):
    assert sorted(USER_CHOICES) == sorted(DISCOVERY_VARIABLES)
    for name in DISCOVERY_VARIABLES:
        monkeypatch.setenv(name, "")          # set but empty: nothing chosen
    prepare_environment()
    assert os.environ[PROFILES_VARIABLE] == LOOPBACK_PROFILE
    for chosen, value in USER_CHOICES.items():
        for name in DISCOVERY_VARIABLES:
            monkeypatch.delenv(name, raising=False)
        monkeypatch.setenv(chosen, value)
        prepare_environment()
        assert {name: os.environ.get(name) for name in DISCOVERY_VARIABLES} == {
            name: value if name == chosen else None for name in DISCOVERY_VARIABLES}


def _local_names(path):
    root = ElementTree.fromstring(Path(path).read_bytes())
    return [element.tag.split("}")[-1] for element in root]


def test_added_profiles_keep_the_loopback_ones_and_a_users_file_wins(monkeypatch, tmp_path):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    reader = '<data_reader profile_name="probe_reader" is_default_profile="true"/>'
    monkeypatch.setenv(PROFILES_VARIABLE, LOOPBACK_PROFILE)       # this machine only
    merged = add_profiles(reader, "probe")
    assert os.environ[PROFILES_VARIABLE] == merged and Path(merged).parent == tmp_path
    assert _local_names(merged) == _local_names(LOOPBACK_PROFILE) + ["data_reader"]
    assert "<address>127.0.0.1</address>" in Path(merged).read_text()
    monkeypatch.setenv(PROFILES_VARIABLE, "")                    # opted in: reader only
    assert _local_names(add_profiles(reader, "probe")) == ["data_reader"]
    assert len(list(tmp_path.glob("probe-*.xml"))) == 2            # one file per content
    monkeypatch.setenv(PROFILES_VARIABLE, "/home/user/fastdds.xml")
    assert add_profiles(reader, "probe") is None
    assert os.environ[PROFILES_VARIABLE] == "/home/user/fastdds.xml"


NAMESPACE_PREFIX = "qim_other_host_"


def _ip(*args):
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


def _delete_abandoned_namespaces():
    """Those of test runs killed before their teardown (their pid is gone); deleting a
    namespace deletes its veth pair."""
    for line in _ip("netns", "list").stdout.splitlines():
        name = line.split()[0]
        pid = name[len(NAMESPACE_PREFIX):]
        if name.startswith(NAMESPACE_PREFIX) and pid.isdigit() and \
                not Path(f"/proc/{pid}").exists():
            _ip("netns", "del", name)


@pytest.fixture
def other_host():
    """(network namespace, this side's address): a second host on a /24 with this one;
    deleted at teardown whatever happened."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("a network namespace needs root and iproute2's ip")
    _delete_abandoned_namespaces()
    pid = os.getpid()
    namespace, veth = f"{NAMESPACE_PREFIX}{pid}", f"qimx{pid}"
    subnet = f"198.18.{pid % 250}"          # RFC 2544's test range, never a lab's
    made = _ip("netns", "add", namespace)
    if made.returncode != 0:
        pytest.skip(f"cannot create a network namespace: {made.stderr.strip()}")
    setup = [
        ("link", "add", f"{veth}a", "type", "veth", "peer", "name", f"{veth}b"),
        ("link", "set", f"{veth}b", "netns", namespace),
        ("addr", "add", f"{subnet}.1/24", "dev", f"{veth}a"),
        ("link", "set", f"{veth}a", "up", "multicast", "on"),
        ("-n", namespace, "addr", "add", f"{subnet}.2/24", "dev", f"{veth}b"),
        ("-n", namespace, "link", "set", f"{veth}b", "up", "multicast", "on"),
        ("-n", namespace, "link", "set", "lo", "up"),
    ]
    try:
        for args in setup:
            done = _ip(*args)
            assert done.returncode == 0, f"ip {' '.join(args)}: {done.stderr.strip()}"
        yield namespace, f"{subnet}.1"
    finally:
        _ip("netns", "del", namespace)        # takes its end of the pair, and so both
        _ip("link", "del", f"{veth}a")        # in case the pair never reached it


def _start_probe(env, namespaces, prefix=()):
    return start_child([*prefix, sys.executable, str(Path(__file__).resolve()), *namespaces],
                       env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _seen(probe_process):
    """What a probe saw (it prints one JSON line at its end)."""
    out, err = probe_process.communicate(timeout=PROBE_DEADLINE + 60)
    assert probe_process.returncode == 0, out + err
    return json.loads(out.strip().splitlines()[-1])


def test_a_default_sim_is_reached_from_this_machine_only_and_the_opt_in_opens_it(
        ros_launch, ros_env, other_host):
    namespace, this_side = other_host
    sims = [ros_launch("cartpole_sim", "sim", remaps={"__ns": CLOSED}, env=DEFAULTS),
            ros_launch("cartpole_sim", "sim", remaps={"__ns": OPEN}, env=OPT_IN)]
    for sim in sims:
        sim.wait_for_output(r"ready:")
    # an outside tool of the user's (a ROS install's ros2, Foxglove): Fast DDS's defaults
    outside = {k: v for k, v in ros_env.items() if k != PROFILES_VARIABLE}
    outside.update(ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET", ROS_STATIC_PEERS=this_side)
    probes = [_start_probe(outside, [CLOSED, OPEN], ("ip", "netns", "exec", namespace)),
              _start_probe(outside, [CLOSED])]
    try:
        from_other_host, same_machine = (_seen(p) for p in probes)
    finally:
        for process in probes:
            if process.poll() is None:
                process.kill()
                process.wait()
    closed_state, open_state = (f"{ns}/joint_states" for ns in (CLOSED, OPEN))
    answered = [True, "episode=1 tick=1 refused_resets=0"]
    # another host: the default sim stays unseen, 10 s past the opted-in one's answer
    assert from_other_host["topics"][CLOSED] == [], from_other_host
    assert from_other_host["reset"][CLOSED] is None, from_other_host
    assert not any(n.startswith(CLOSED) for n in from_other_host["nodes"]), from_other_host
    assert open_state in from_other_host["topics"][OPEN], from_other_host
    assert from_other_host["reset"][OPEN] == answered, from_other_host
    # this machine, with Fast DDS's defaults (how the docs say to look from outside)
    assert closed_state in same_machine["topics"][CLOSED], same_machine
    assert same_machine["reset"][CLOSED] == answered, same_machine


def probe(namespaces):
    """Watch ``namespaces`` (topics, nodes) and call each one's reset once it is there,
    until all answered or :data:`WATCH_AFTER_FIRST_ANSWER` after the first answer
    (:data:`PROBE_DEADLINE` at most); what was seen, as a dict."""
    import rclpy
    from std_srvs.srv import Trigger
    rclpy.init()
    node = rclpy.create_node("exposure_probe")
    clients = {ns: node.create_client(Trigger, f"{ns}/reset") for ns in namespaces}
    calls, answers = {}, {}
    start = time.monotonic()
    first_answer = None
    while time.monotonic() - start < PROBE_DEADLINE and len(answers) < len(namespaces):
        if first_answer is not None and time.monotonic() - first_answer > \
                WATCH_AFTER_FIRST_ANSWER:
            break
        rclpy.spin_once(node, timeout_sec=0.1)
        for ns, client in clients.items():
            if ns not in calls and client.service_is_ready():
                calls[ns] = client.call_async(Trigger.Request())
            if ns in calls and ns not in answers and calls[ns].done():
                response = calls[ns].result()
                answers[ns] = [response.success, response.message]
                first_answer = first_answer or time.monotonic()
    topics = [name for name, _ in node.get_topic_names_and_types()]
    seen = {"topics": {ns: sorted(t for t in topics if t.startswith(ns + "/"))
                       for ns in namespaces},
            "reset": {ns: answers.get(ns) for ns in namespaces},
            "nodes": sorted(f"{space.rstrip('/')}/{name}" for name, space
                            in node.get_node_names_and_namespaces())}
    node.destroy_node()
    rclpy.shutdown()
    return seen


if __name__ == "__main__":
    prepare_environment()
    print(json.dumps(probe(sys.argv[1:])), flush=True)


@pytest.mark.parametrize("strategy", [None, "Permissive", "Enforce"])
def test_dds_security_asked_of_these_wheels_is_one_line_and_exit_2(ros_env, strategy):
    # rcl's default (Permissive) would start without security and say nothing
    from conftest import ROS2
    env = dict(ros_env, ROS_SECURITY_ENABLE="true")
    if strategy:
        env["ROS_SECURITY_STRATEGY"] = strategy
    for package, program in (("cartpole_sim", "sim"), ("rl_agent", "system"),
                             ("hw_bridge", "rehearse")):
        result = subprocess.run([str(ROS2), "run", package, program], env=env,
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 2, result
        assert result.stderr == (f"{program}: error: ROS_SECURITY_ENABLE=true asks for DDS "
                                 "security: these wheels' Fast DDS is built without DDS "
                                 "security (docs/reliability.md); unset "
                                 "ROS_SECURITY_ENABLE\n")
