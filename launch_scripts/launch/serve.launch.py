"""A policy server on a robot stack's own topics: fql_agent --mode serve, acting on the stack's joint states and
commanding its forward_command_controller.

    ros2 launch fql serve.launch.py checkpoint:=/path/to/run namespace:=/robot1 params_file:=my_robot.yaml
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare


def generate_launch_description():
    namespace = LaunchConfiguration("namespace")
    return LaunchDescription([
        DeclareLaunchArgument("checkpoint", description="the run directory, its checkpoint/, or one step-N/ to serve"),
        DeclareLaunchArgument("namespace", default_value="", description="the robot's namespace (its topics are relative to it)"),
        DeclareLaunchArgument("params_file", default_value=PathJoinSubstitution([FindPackageShare("fql"), "config", "ros", "serve.yaml"]),
                              description="the server's parameters, in rcl's layout (topics, control rate, lifecycle, ...)"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="stamp from /clock (simulated time) instead of the wall clock"),
        Node(package="fql", executable="fql_agent", name="fql_agent", namespace=namespace, output="screen",
             parameters=[LaunchConfiguration("params_file"),
                         {"checkpoint": LaunchConfiguration("checkpoint"),
                          "use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"), value_type=bool)}]),
    ])
