"""An independent ROS 2 peer (rclpy on Fast DDS) for the interop tests. Prints one JSON line of findings.

  ros_peer.py echo SECONDS    subscribe like `ros2 topic echo` to /fql/observation, /fql/action, /joint_states
  ros_peer.py drive STEPS     answer fql_sim's lockstep observations with actions of rclpy's own
  ros_peer.py use SECONDS COMMAND_TOPIC
                              use a served policy as a robot stack would: its ros2_control commands, the
                              /fql/get_action service beside the topic path, /diagnostics, its parameters
  ros_peer.py set-checkpoint PATH
                              `ros2 param set /fql_agent checkpoint PATH`, then one get_action call
  ros_peer.py robot TASK INIT_JSON GYM_PYTHON COMMAND_TOPIC
                              play the robot: Gymnasium (gym_robot.py, run by GYM_PYTHON) simulates one episode
                              from INIT_JSON's state; its joints go out on /joint_states, commands come back
  ros_peer.py rate SECONDS JOINTS_JSON COMMAND_TOPIC
                              publish one joint state at 250 Hz for SECONDS, time the commands, then stop and
                              see what a stale state brings
  ros_peer.py lifecycle GOOD_CHECKPOINT JOINTS_JSON COMMAND_TOPIC
                              drive a managed /fql_agent as `ros2 lifecycle` does, from a corrupt checkpoint
                              to a good one, through activate, deactivate, cleanup and shutdown
  ros_peer.py time-and-frames SECONDS NAMESPACE
                              what RViz2 and `ros2 topic echo` get from a simulator: every /clock (reliably,
                              and as rclcpp's best-effort ClockQoS takes it), every /tf, NAMESPACE's joint
                              states, observations and both nodes' /diagnostics stamps, and the topics' types
  ros_peer.py graph SECONDS NODE_FQN COMMAND_TOPIC PARAM...
                              what `ros2 node list`, `ros2 node info NODE_FQN` and `ros2 param get` show, and
                              how many Float64MultiArray commands arrive on COMMAND_TOPIC in SECONDS
"""
import json
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, DurabilityPolicy, HistoryPolicy
from sensor_msgs.msg import JointState
from fql_msgs.msg import Action, Observation

# A deep queue: at 3 × 125 messages/s a loaded machine's Python falls behind, and a shallow one would drop
# observations here (counting their actions as answering nothing) that the nodes did publish.
QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
                 history=HistoryPolicy.KEEP_LAST, depth=1000)


def stamp(header):
    return [header.stamp.sec, header.stamp.nanosec]


def echo(seconds, wait=False):
    node = Node("fql_echo")
    seen = {"observation": [], "action": [], "joint_states": []}
    node.create_subscription(Observation, "/fql/observation", lambda m: seen["observation"].append(m), QOS)
    node.create_subscription(Action, "/fql/action", lambda m: seen["action"].append(m), QOS)
    node.create_subscription(JointState, "/joint_states", lambda m: seen["joint_states"].append(m), QOS)
    # With `wait`, as a user's `ros2 topic echo` does, wait for every stream to start (the agent loads its
    # checkpoint, and discovery takes its time on a loaded machine), then watch for `seconds`.
    if wait:
        start_by = time.time() + 60
        while not all(seen.values()) and time.time() < start_by:
            rclpy.spin_once(node, timeout_sec=0.05)
        for kind in seen.values():
            kind.clear()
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
        # Actions answering observations stamped within the span the peer saw: one answering an observation
        # published before its observation subscription had matched the simulator cannot be matched.
        "actions_within_the_seen_span": sum(min(obs_stamps) <= tuple(stamp(a.header)) <= max(obs_stamps) for a in actions) if obs_stamps else 0,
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
    from fql_msgs.msg import Unsure
    node = Node("fql_policy_user")
    seen = {"observation": [], "action": [], "command": [], "diagnostics": [], "unsure": []}
    node.create_subscription(Unsure, "/fql/unsure", lambda m: seen["unsure"].append(m), QOS)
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
    action_stamps = {tuple(stamp(a.header)) for a in seen["action"]}
    quantiles = [q for u in seen["unsure"] for q in (u.action_surprise_quantile, u.critic_gap_quantile, u.state_distance_quantile)]
    print(json.dumps({
        "unsure": len(seen["unsure"]),
        "unsure_stamped_as_actions": sum(tuple(stamp(u.header)) in action_stamps for u in seen["unsure"]),
        "unsure_quantiles_in_range": all(0.0 <= q <= 1.0 for q in quantiles),
        "unsure_model_steps": sorted({u.model_step for u in seen["unsure"]}),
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


def joint_state(node, joints):
    m = JointState()
    m.header.stamp = node.get_clock().now().to_msg()
    m.name = list(joints["name"])
    m.position = [float(x) for x in joints["position"]]
    m.velocity = [float(x) for x in joints["velocity"]]
    return m


def wait_matched(node, publisher, subscription, timeout=10.0):
    end = time.time() + timeout
    while time.time() < end and (publisher.get_subscription_count() < 1 or subscription.get_publisher_count() < 1):
        rclpy.spin_once(node, timeout_sec=0.05)


def robot(task, init_file, gym_python, command_topic):
    import os
    import subprocess
    from std_msgs.msg import Float64MultiArray
    node = Node("fql_robot")
    commands = []
    pub = node.create_publisher(JointState, "/joint_states", QOS)
    sub = node.create_subscription(Float64MultiArray, command_topic, lambda m: commands.append(list(m.data)), QOS)
    sim = subprocess.Popen([gym_python, os.path.join(os.path.dirname(__file__), "gym_robot.py"), task],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    with open(init_file) as f:
        sim.stdin.write(f.read().strip() + "\n")
    sim.stdin.flush()
    state = json.loads(sim.stdout.readline())
    wait_matched(node, pub, sub)
    ret, length, lost = 0.0, 0, 0
    while length < 1000:
        pub.publish(joint_state(node, state))
        end = time.time() + 5.0
        while len(commands) <= length and time.time() < end:
            rclpy.spin_once(node, timeout_sec=0.01)
        if len(commands) <= length:
            lost += 1
            break
        sim.stdin.write(json.dumps(commands[length]) + "\n")
        sim.stdin.flush()
        state = json.loads(sim.stdout.readline())
        ret += state["reward"]
        length += 1
        if state["terminated"]:
            break
    sim.stdin.close()
    sim.wait()
    # Nothing more comes: one command per joint state.
    end = time.time() + 0.5
    while time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(json.dumps({"return": ret, "length": length, "commands": len(commands), "lost": lost,
                      "command_sizes": sorted({len(c) for c in commands})}))


def rate(seconds, joints_file, command_topic):
    from std_msgs.msg import Float64MultiArray
    with open(joints_file) as f:
        joints = json.load(f)
    node = Node("fql_rate")
    arrivals = []
    pub = node.create_publisher(JointState, "/joint_states", QOS)
    sub = node.create_subscription(Float64MultiArray, command_topic, lambda m: arrivals.append((time.monotonic(), list(m.data))), QOS)
    wait_matched(node, pub, sub)
    timer = node.create_timer(1 / 250, lambda: pub.publish(joint_state(node, joints)))
    start = time.monotonic()
    while time.monotonic() < start + seconds:
        rclpy.spin_once(node, timeout_sec=0.002)
    node.destroy_timer(timer)
    stopped = time.monotonic()
    while time.monotonic() < stopped + 1.0:
        rclpy.spin_once(node, timeout_sec=0.01)
    # The rate over the steady part (after the first half second), from arrival times.
    steady = [t for t, _ in arrivals if start + 0.5 <= t <= stopped]
    measured = (len(steady) - 1) / (steady[-1] - steady[0]) if len(steady) > 1 else 0.0
    after = [c for t, c in arrivals if t > stopped]
    print(json.dumps({"commands": len(arrivals), "rate_hz": measured, "after_stop": after}))


def lifecycle(good_checkpoint, joints_file, command_topic):
    from std_msgs.msg import Float64MultiArray
    from lifecycle_msgs.msg import Transition, TransitionEvent
    from lifecycle_msgs.srv import ChangeState, GetAvailableStates, GetAvailableTransitions, GetState
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    with open(joints_file) as f:
        joints = json.load(f)
    node = Node("fql_lifecycle_manager")
    events, commands = [], []
    node.create_subscription(TransitionEvent, "/fql_agent/transition_event", lambda m: events.append(
        [m.transition.id, m.transition.label, m.start_state.label, m.goal_state.label]), QOS)
    node.create_subscription(Float64MultiArray, command_topic, lambda m: commands.append((time.monotonic(), list(m.data))), QOS)
    pub = node.create_publisher(JointState, "/joint_states", QOS)
    node.create_timer(1 / 100, lambda: pub.publish(joint_state(node, joints)))
    clients = {name: node.create_client(t, "/fql_agent/" + name) for name, t in
               [("get_state", GetState), ("change_state", ChangeState), ("get_available_states", GetAvailableStates),
                ("get_available_transitions", GetAvailableTransitions)]}
    for c in clients.values():
        c.wait_for_service(timeout_sec=10.0)
    out = {}

    def get_state():
        r = call(node, clients["get_state"], GetState.Request())
        return r.current_state.label if r else None

    def change(transition_id=0, label=""):
        request = ChangeState.Request()
        request.transition = Transition(id=transition_id, label=label)
        r = call(node, clients["change_state"], request, timeout=30.0)
        return r.success if r else None

    def cli_set(transition):
        # `ros2 lifecycle set /fql_agent TRANSITION`: the label or id looked up among the available transitions.
        r = call(node, clients["get_available_transitions"], GetAvailableTransitions.Request())
        found = [t.transition for t in r.available_transitions if t.transition.label == transition or str(t.transition.id) == transition]
        if not found:
            return "unknown transition"
        request = ChangeState.Request()
        request.transition = found[0]
        r = call(node, clients["change_state"], request, timeout=30.0)
        return r.success if r else None

    def spin(seconds):
        end = time.time() + seconds
        while time.time() < end:
            rclpy.spin_once(node, timeout_sec=0.01)

    spin(0.5)
    # `ros2 lifecycle nodes`: the nodes in the graph that offer NODE/get_state of type GetState.
    names = ["/".join([ns.rstrip("/"), n]) if ns != "/" else "/" + n for n, ns in node.get_node_names_and_namespaces()]
    services = node.get_service_names_and_types()
    out["lifecycle_nodes"] = sorted(n for n in names if any(s == n + "/get_state" and "lifecycle_msgs/srv/GetState" in t for s, t in services))
    out["initial"] = get_state()
    r = call(node, clients["get_available_states"], GetAvailableStates.Request())
    out["states"] = [s.label for s in r.available_states] if r else None
    r = call(node, clients["get_available_transitions"], GetAvailableTransitions.Request())
    out["transitions_unconfigured"] = [[t.transition.id, t.transition.label, t.goal_state.label] for t in r.available_transitions] if r else None
    out["activate_from_unconfigured"] = [cli_set("activate"), change(label="activate"), change(transition_id=3)]
    out["configure_corrupt"] = cli_set("configure")
    out["after_corrupt"] = get_state()
    setter = node.create_client(SetParameters, "/fql_agent/set_parameters")
    setter.wait_for_service(timeout_sec=10.0)
    request = SetParameters.Request()
    request.parameters = [Parameter(name="checkpoint", value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=good_checkpoint))]
    r = call(node, setter, request, timeout=30.0)
    out["set_checkpoint"] = r.results[0].successful if r else None
    out["configure_by_id"] = change(transition_id=1)
    out["after_configure"] = get_state()
    spin(0.5)
    out["commands_before_activate"] = len(commands)
    out["activate"] = cli_set("activate")
    out["after_activate"] = get_state()
    spin(1.0)
    out["commands_while_active"] = len(commands)
    out["deactivate"] = cli_set("deactivate")
    deactivated = time.monotonic()
    spin(0.3)
    out["last_command_after_deactivate"] = commands[-1][1] if commands else None
    settled = len(commands)
    spin(1.0)
    out["commands_after_deactivate_settled"] = len(commands) - settled
    out["late_commands"] = sum(1 for t, _ in commands if t > deactivated + 0.3)
    out["after_deactivate"] = get_state()
    out["cleanup"] = cli_set("cleanup")
    out["after_cleanup"] = get_state()
    out["shutdown"] = cli_set("shutdown")
    out["final"] = get_state()
    spin(0.3)
    out["events"] = events
    print(json.dumps(out))


def graph(seconds, fqn, command_topic, params):
    from std_msgs.msg import Float64MultiArray
    from rcl_interfaces.srv import GetParameters
    node = Node("fql_graph_reader")
    ns, name = fqn.rsplit("/", 1)
    ns = ns or "/"
    commands = []
    node.create_subscription(Float64MultiArray, command_topic, lambda m: commands.append(time.time()), QOS)
    # Discovery first, then the count.
    end = time.time() + 10.0
    while time.time() < end and (name, ns) not in node.get_node_names_and_namespaces():
        rclpy.spin_once(node, timeout_sec=0.1)
    spin_end = time.time() + 2.0
    while time.time() < spin_end:
        rclpy.spin_once(node, timeout_sec=0.05)
    commands.clear()
    end = time.time() + seconds
    while time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.01)
    counted = len(commands)
    values = {}
    client = node.create_client(GetParameters, fqn + "/get_parameters")
    if client.wait_for_service(timeout_sec=5.0):
        request = GetParameters.Request()
        request.names = params
        r = call(node, client, request)
        for p, v in zip(params, r.values if r else []):
            values[p] = {1: v.bool_value, 2: v.integer_value, 3: v.double_value, 4: v.string_value, 9: list(v.string_array_value)}.get(v.type, None)
    by_node = lambda f: sorted(t for t, _ in f(name, ns))
    print(json.dumps({
        "nodes": sorted(f"{n_ns.rstrip('/')}/{n}" for n, n_ns in node.get_node_names_and_namespaces()),
        "subscribes": by_node(node.get_subscriber_names_and_types_by_node),
        "publishes": by_node(node.get_publisher_names_and_types_by_node),
        "services": by_node(node.get_service_names_and_types_by_node),
        "commands_per_second": counted / seconds,
        "parameters": values,
    }))


def time_and_frames(seconds, namespace):
    from rosgraph_msgs.msg import Clock
    from tf2_msgs.msg import TFMessage
    from diagnostic_msgs.msg import DiagnosticArray
    node = Node("fql_frames")
    nanos = lambda t: t.sec * 1_000_000_000 + t.nanosec
    clocks, loose, tf, joints, observations, diagnostics = [], [], {}, {}, [], {}
    all_of = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_ALL)
    clock_qos = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST, depth=1)
    node.create_subscription(Clock, "/clock", lambda m: clocks.append(nanos(m.clock)), all_of)
    node.create_subscription(Clock, "/clock", lambda m: loose.append(nanos(m.clock)), clock_qos)

    def on_tf(m):
        # A state sent again (lockstep re-sends an unanswered one) brings the same frames again: keep one.
        frames = {}
        for t in m.transforms:
            r, q = t.transform.translation, t.transform.rotation
            frames.setdefault(nanos(t.header.stamp), []).append([t.header.frame_id, t.child_frame_id, [r.x, r.y, r.z, q.x, q.y, q.z, q.w]])
        tf.update(frames)
    node.create_subscription(TFMessage, "/tf", on_tf, all_of)
    ns = namespace.rstrip("/")
    node.create_subscription(JointState, f"{ns}/joint_states", lambda m: joints.__setitem__(nanos(m.header.stamp), list(m.position)), all_of)
    node.create_subscription(Observation, f"{ns}/fql/observation", lambda m: observations.append([nanos(m.header.stamp), m.episode, m.step]), all_of)
    node.create_subscription(DiagnosticArray, "/diagnostics",
                             lambda m: diagnostics.setdefault(m.status[0].hardware_id if m.status else "", []).append(nanos(m.header.stamp)), all_of)
    end = time.time() + seconds
    while time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.02)
    print(json.dumps({
        "types": {t: types for t, types in node.get_topic_names_and_types() if t in ("/clock", "/tf")},
        "clocks": clocks, "best_effort_clocks": len(loose), "tf": tf, "joints": joints,
        "observations": observations, "diagnostics": diagnostics,
    }))


if __name__ == "__main__":
    rclpy.init()
    modes = {"echo": lambda a: echo(float(a[0]), a[1:] == ["wait"]), "drive": lambda a: drive(int(a[0])), "use": lambda a: use(float(a[0]), a[1]),
             "set-checkpoint": lambda a: set_checkpoint(a[0]), "robot": lambda a: robot(a[0], a[1], a[2], a[3]),
             "rate": lambda a: rate(float(a[0]), a[1], a[2]), "lifecycle": lambda a: lifecycle(a[0], a[1], a[2]),
             "graph": lambda a: graph(float(a[0]), a[1], a[2], a[3:]),
             "time-and-frames": lambda a: time_and_frames(float(a[0]), a[1])}
    modes[sys.argv[1]](sys.argv[2:])
    rclpy.shutdown()
