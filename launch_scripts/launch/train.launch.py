"""Online training: fql_sim (lockstep) and fql_agent (train) in one namespace.

    ros2 launch fql train.launch.py task:=HalfCheetah-v4 steps:=50000 out:=runs/cheetah namespace:=/sim0
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare


def generate_launch_description():
    task = LaunchConfiguration("task")
    namespace = LaunchConfiguration("namespace")
    params_file = LaunchConfiguration("params_file")
    use_sim_time = LaunchConfiguration("use_sim_time")
    return LaunchDescription([
        DeclareLaunchArgument("task", default_value="Hopper-v4", description="a shipped task (Hopper-v4, ...) or a task file (an absolute PATH.toml, docs/tasks.md)"),
        DeclareLaunchArgument("namespace", default_value="", description="the namespace of both nodes and their topics"),
        DeclareLaunchArgument("steps", default_value="50000", description="environment steps the run trains for"),
        DeclareLaunchArgument("out", default_value="runs/ros-train", description="the run directory to create (one that already holds a run is refused)"),
        DeclareLaunchArgument("params_file", default_value=PathJoinSubstitution([FindPackageShare("fql"), "config", "ros", "train.yaml"]),
                              description="parameters of both nodes, in rcl's layout"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="stamp from /clock (simulated time) instead of the wall clock"),
        Node(package="fql", executable="fql_sim", name="fql_sim", namespace=namespace, output="screen",
             parameters=[params_file, {"env": task, "use_sim_time": ParameterValue(use_sim_time, value_type=bool)}]),
        Node(package="fql", executable="fql_agent", name="fql_agent", namespace=namespace, output="screen",
             parameters=[params_file, {"env": task, "use_sim_time": ParameterValue(use_sim_time, value_type=bool),
                                       "steps": ParameterValue(LaunchConfiguration("steps"), value_type=int),
                                       "out": LaunchConfiguration("out")}]),
    ])
