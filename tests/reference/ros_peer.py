"""An independent ROS 2 peer (rclpy on Fast DDS) for the interop tests. Prints one JSON line of findings.

  ros_peer.py echo SECONDS    subscribe like `ros2 topic echo` to /fql/observation, /fql/action, /joint_states
  ros_peer.py drive STEPS     answer fql_sim's lockstep observations with actions of rclpy's own
  ros_peer.py use SECONDS COMMAND_TOPIC
                              use a served policy as a robot stack would: its ros2_control commands, the
                              /fql/get_action service beside the topic path, /diagnostics, its parameters
  ros_peer.py set-checkpoint PATH
                              `ros2 param set /fql_agent checkpoint PATH`, then one get_action call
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
        "descriptors": descriptors(node, "/fql_sim", ["env", "seed", "action_timeout"]),
    }))


def descriptors(node, target, names):
    """Each named parameter's descriptor, through the standard service (as `ros2 param describe`)."""
    from rcl_interfaces.srv import DescribeParameters
    client = node.create_client(DescribeParameters, f"{target}/describe_parameters")
    if not client.wait_for_service(timeout_sec=5.0):
        return None
    future = client.call_async(DescribeParameters.Request(names=names))
    end = time.time() + 5
    while not future.done() and time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    if not future.done():
        return None
    return {d.name: {"type": d.type, "read_only": d.read_only, "description": d.description} for d in future.result().descriptors}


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


def call(node, client, request, timeout=5.0):
    future = client.call_async(request)
    end = time.time() + timeout
    while not future.done() and time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.02)
    return future.result() if future.done() else None


def get_action(node, observation):
    from fql_msgs.srv import GetAction
    client = node.create_client(GetAction, "/fql/get_action")
    if not client.wait_for_service(timeout_sec=10.0):
        return None
    request = GetAction.Request()
    request.observation = [float(x) for x in observation]
    return call(node, client, request)


def use(seconds, command_topic):
    from std_msgs.msg import Float64MultiArray
    from diagnostic_msgs.msg import DiagnosticArray
    from rcl_interfaces.srv import GetParameters
    node = Node("fql_policy_user")
    seen = {"observation": [], "action": [], "command": [], "diagnostics": []}
    node.create_subscription(Observation, "/fql/observation", lambda m: seen["observation"].append(m), QOS)
    node.create_subscription(Action, "/fql/action", lambda m: seen["action"].append(m), QOS)
    node.create_subscription(Float64MultiArray, command_topic, lambda m: seen["command"].append(m), QOS)
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: seen["diagnostics"].append(m), QOS)
    end = time.time() + seconds
    while time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    observations = {tuple(stamp(o.header)): list(o.observation) for o in seen["observation"]}
    # The service beside the topic path: the same observation gets the same action.
    answered = [(observations[tuple(stamp(a.header))], list(a.action), a.q) for a in seen["action"] if tuple(stamp(a.header)) in observations]
    same = []
    for obs, action, q in answered[:5]:
        r = get_action(node, obs)
        same.append(r is not None and r.success and list(r.action) == action and r.q == q)
    last = get_action(node, answered[0][0]) if answered else None
    short = get_action(node, [1.0, 2.0])
    nan = get_action(node, [float("nan")] * len(answered[0][0])) if answered else None
    client = node.create_client(GetParameters, "/fql_agent/get_parameters")
    names = None
    if client.wait_for_service(timeout_sec=5.0):
        request = GetParameters.Request()
        request.names = ["actuator_names", "command_topic"]
        r = call(node, client, request)
        names = [list(r.values[0].string_array_value), r.values[1].string_value] if r else None
    # The topics went on arriving during the calls: compare what has arrived by now.
    actions = {tuple(a.action) for a in seen["action"]}
    statuses = [s for d in seen["diagnostics"] for s in d.status]
    by_node = {}
    for s in statuses:
        by_node.setdefault(s.hardware_id, []).append({"name": s.name, "level": int.from_bytes(s.level, "little") if isinstance(s.level, bytes) else int(s.level),
                                                      "message": s.message, "keys": [kv.key for kv in s.values],
                                                      "values": {kv.key: kv.value for kv in s.values}})
    print(json.dumps({
        "commands": len(seen["command"]),
        "command_sizes": sorted({len(c.data) for c in seen["command"]}),
        "commands_that_are_actions": sum(tuple(c.data) in actions for c in seen["command"]),
        "actions": len(seen["action"]),
        "get_action_same_as_topic": same,
        "model_step": last.model_step if last else None,
        "short_request": [short.success, short.message] if short else None,
        "nan_request": [nan.success, nan.message] if nan else None,
        "parameters": names,
        "descriptors": descriptors(node, "/fql_agent", ["checkpoint", "actuator_names"]),
        "diagnostics": by_node,
    }))


def set_checkpoint(path):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    node = Node("fql_param_setter")
    client = node.create_client(SetParameters, "/fql_agent/set_parameters")
    result = None
    if client.wait_for_service(timeout_sec=10.0):
        request = SetParameters.Request()
        request.parameters = [Parameter(name="checkpoint", value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=path))]
        r = call(node, client, request, timeout=30.0)
        result = [r.results[0].successful, r.results[0].reason] if r else None
    print(json.dumps({"result": result}))


if __name__ == "__main__":
    rclpy.init()
    modes = {"echo": lambda a: echo(float(a[0])), "drive": lambda a: drive(int(a[0])), "use": lambda a: use(float(a[0]), a[1]),
             "set-checkpoint": lambda a: set_checkpoint(a[0])}
    modes[sys.argv[1]](sys.argv[2:])
    rclpy.shutdown()
