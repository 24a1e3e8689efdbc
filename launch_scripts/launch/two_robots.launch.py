"""Two simulated robots and their policy servers side by side, in /robot1 and /robot2: each fql_sim publishes its
robot's joint states and takes commands under its own namespace, and each server acts on its own robot only. Both
robots' frames share /tf under their prefixes (robot1/odom, robot2/odom); only the first simulator publishes
/clock, so the graph has one.

    ros2 launch fql two_robots.launch.py task:=Hopper-v4 checkpoint1:=runs/a checkpoint2:=runs/b
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare


def generate_launch_description():
    task = LaunchConfiguration("task")
    share = FindPackageShare("fql")
    sim_params = PathJoinSubstitution([share, "config", "ros", "sim.yaml"])
    serve_params = PathJoinSubstitution([share, "config", "ros", "serve.yaml"])
    use_sim_time = ParameterValue(LaunchConfiguration("use_sim_time"), value_type=bool)
    nodes = []
    for i in (1, 2):
        namespace = f"/robot{i}"
        nodes.append(Node(package="fql", executable="fql_sim", name="fql_sim", namespace=namespace, output="screen",
                          parameters=[sim_params, {"env": task, "seed": i, "publish_clock": i == 1, "use_sim_time": use_sim_time}]))
        nodes.append(Node(package="fql", executable="fql_agent", name="fql_agent", namespace=namespace, output="screen",
                          parameters=[serve_params, {"env": task, "checkpoint": LaunchConfiguration(f"checkpoint{i}"), "use_sim_time": use_sim_time}]))
    return LaunchDescription([
        DeclareLaunchArgument("task", default_value="Hopper-v4", description="the task both robots run: a shipped one (Hopper-v4, ...) or a task file (an absolute PATH.toml)"),
        DeclareLaunchArgument("checkpoint1", description="the policy /robot1 is served"),
        DeclareLaunchArgument("checkpoint2", description="the policy /robot2 is served"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="stamp from /robot1's simulator's /clock instead of the wall clock"),
        *nodes,
    ])
