"""An independent ROS 2 peer (rclpy on Fast DDS) for the interop tests. Prints one JSON line of findings.

  ros_peer.py echo SECONDS    subscribe like `ros2 topic echo` to /fql/observation, /fql/action, /joint_states
  ros_peer.py drive STEPS     answer fql_sim's lockstep observations with actions of rclpy's own
"""
import json
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, DurabilityPolicy, HistoryPolicy
from sensor_msgs.msg import JointState
from fql_msgs.msg import Action, Observation

QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
                 history=HistoryPolicy.KEEP_LAST, depth=10)


def stamp(header):
    return [header.stamp.sec, header.stamp.nanosec]


def echo(seconds):
    node = Node("fql_echo")
    seen = {"observation": [], "action": [], "joint_states": []}
    node.create_subscription(Observation, "/fql/observation", lambda m: seen["observation"].append(m), QOS)
    node.create_subscription(Action, "/fql/action", lambda m: seen["action"].append(m), QOS)
    node.create_subscription(JointState, "/joint_states", lambda m: seen["joint_states"].append(m), QOS)
    end = time.time() + seconds
    while time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    obs_stamps = {tuple(stamp(o.header)) for o in seen["observation"]}
    actions = seen["action"]
    joints = seen["joint_states"]
    print(json.dumps({
        "observations": len(seen["observation"]),
        "observation_sizes": sorted({len(o.observation) for o in seen["observation"]}),
        "actions": len(actions),
        "action_sizes": sorted({len(a.action) for a in actions}),
        "action_max_abs": max((abs(x) for a in actions for x in a.action), default=None),
        "actions_answering_a_seen_observation": sum(tuple(stamp(a.header)) in obs_stamps for a in actions),
        "q_finite": all(a.q == a.q and abs(a.q) != float("inf") for a in actions),
        "joint_states": len(joints),
        "joint_names": list(joints[-1].name) if joints else [],
        "joint_sizes": [len(joints[-1].position), len(joints[-1].velocity), len(joints[-1].effort)] if joints else [],
        "params": params(node, "/fql_sim"),
    }))


def params(node, target):
    """The target node's parameter names, through the standard rcl_interfaces service (as `ros2 param list`)."""
    from rcl_interfaces.srv import ListParameters
    client = node.create_client(ListParameters, f"{target}/list_parameters")
    if not client.wait_for_service(timeout_sec=5.0):
        return None
    future = client.call_async(ListParameters.Request())
    end = time.time() + 5
    while not future.done() and time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    return sorted(future.result().result.names) if future.done() else None


def drive(steps):
    node = Node("fql_driver")
    pub = node.create_publisher(Action, "/fql/action", QOS)
    latest = []
    node.create_subscription(Observation, "/fql/observation", lambda m: latest.append(m), QOS)
    answered = set()
    sent = 0
    last = None
    end = time.time() + 60
    while sent < steps and time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
        while latest:
            o = latest.pop(0)
            last = o
            key = (o.session, o.episode, o.step)
            if o.terminated or o.truncated or key in answered:
                continue
            answered.add(key)
            a = Action()
            a.header = o.header
            a.action = [0.25] * 3
            a.q = 0.0
            pub.publish(a)
            sent += 1
    # Let the last action land and its observation come back.
    end = time.time() + 2
    while time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
        while latest:
            last = latest.pop(0)
    print(json.dumps({"sent": sent, "last_episode": last.episode if last else None, "last_step": last.step if last else None}))


if __name__ == "__main__":
    rclpy.init()
    {"echo": lambda a: echo(float(a)), "drive": lambda a: drive(int(a))}[sys.argv[1]](sys.argv[2])
    rclpy.shutdown()
