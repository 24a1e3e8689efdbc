# Parameters of a simulated robot for a policy server: fql_sim in real time, taking ros2_control-style commands.
/**/fql_sim:
  ros__parameters:
    mode: realtime
    command_topic: forward_effort_controller/commands
    action_timeout: 0.5
