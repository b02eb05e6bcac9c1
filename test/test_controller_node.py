"""The classical controller as its own node, driving the sim process over DDS, and the
demo (what `make run` did before training existed) that starts both."""
import re


def test_controller_node_balances_the_sim_over_ros(ros_launch):
    sim = ros_launch("cartpole_sim", "sim", remaps={"__ns": "/plant_a"})
    sim.wait_for_output(r"ready:")
    controller = ros_launch("cartpole_sim", "controller", params={
        "task": "CartpoleStabShort-v0", "namespace": "/plant_a", "seed": 4})
    assert controller.wait(120) == 0, controller.output()
    match = re.search(r"episode 1: return ([\d.]+) \(([\d.]+) of max\).*time limit",
                      controller.stdout())
    assert match, controller.output()
    assert float(match.group(2)) >= 0.9995     # in-process the same controller gets 0.99999


def test_demo_swings_up_and_balances(ros_launch):
    demo = ros_launch("cartpole_sim", "demo")
    assert demo.wait(180) == 0, demo.output()
    out = demo.stdout()
    assert "swinging" in out or "balancing" in out        # progress lines
    match = re.search(r"episode 1: return ([\d.]+) \(([\d.]+) of max\).*time limit", out)
    assert match, out
    assert float(match.group(2)) >= 0.90       # measured 0.927 (swing-up takes ~2 s)
