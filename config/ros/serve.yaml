# Parameters of a policy server on a robot stack's own topics, in rcl's layout (a launch file's
# parameters=[...], or `fql_agent --ros-args --params-file serve.yaml`). Every fql_agent flag is a parameter of
# the same name with _ for - (docs/ros2.md, "In a ROS 2 workspace"); names are relative to the node's namespace.
/**/fql_agent:
  ros__parameters:
    mode: serve
    # The stack's joint states (sensor_msgs/JointState), and where the commands go (std_msgs/Float64MultiArray,
    # one per actuator, a forward_command_controller's commands topic).
    joint_states: joint_states
    command_topic: forward_effort_controller/commands
    # Commands per second on a timer from the newest state (unset: the task's control rate, Hopper-v4 125);
    # a state older than state_timeout seconds stops commanding with safe_command (zero effort, or hold the
    # last command).
    # control_rate: 125.0
    state_timeout: 0.1
    safe_command: zero
    # auto: configures and activates itself; managed: waits for `ros2 lifecycle set ... configure/activate`.
    lifecycle: auto
