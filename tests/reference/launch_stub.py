"""Reads a launch file as `ros2 launch` would, without ROS: `launch` and `launch_ros` are not on the registries
the tests reach, so the few classes our launch files use are stood in for here, doing what launch_ros does
with them (ros2/launch_ros, actions/node.py): each Node becomes the command line launch_ros starts,

    EXE [arguments] --ros-args -r __node:=NAME -r __ns:=/NS --params-file FILE ... -r FROM:=TO ...

with a dict of parameters written to a YAML file keyed by the node's full name (or /** without one) and
substituted values read back as YAML, as launch_ros's evaluate_parameters does.

  launch_stub.py LAUNCH_FILE SHARE_DIR LIB_DIR OUT_DIR [NAME:=VALUE ...]

prints one JSON line: the declared arguments, the launch configurations used, and each node's command line;
a configuration used but not declared, an argument without a value, or a parameters file that is not there is
an error (exit 1).
"""
import importlib.util
import json
import os
import sys
import types

import yaml

SHARE, LIB, OUT = None, None, None
declared = {}
given = {}
used = set()
problems = []


def value_of(sub):
    if isinstance(sub, (list, tuple)):
        return "".join(value_of(s) for s in sub)
    if isinstance(sub, str):
        return sub
    return sub.perform()


class LaunchConfiguration:
    def __init__(self, name, default=None):
        self.name = name

    def perform(self):
        used.add(self.name)
        if self.name in given:
            return given[self.name]
        if self.name in declared and declared[self.name] is not None:
            return value_of(declared[self.name])
        problems.append(f"launch argument {self.name} has no value")
        return ""


class PathJoinSubstitution:
    def __init__(self, parts):
        self.parts = parts

    def perform(self):
        return os.path.join(*[value_of(p) for p in self.parts])


class FindPackageShare:
    def __init__(self, package):
        self.package = package

    def perform(self):
        if self.package != "fql":
            problems.append(f"FindPackageShare({self.package!r}): only fql is installed here")
        return SHARE


class DeclareLaunchArgument:
    def __init__(self, name, default_value=None, description=None, **_):
        if not description:
            problems.append(f"launch argument {name} has no description")
        declared[name] = default_value
        self.name = name


class ParameterValue:
    def __init__(self, value, value_type=None):
        self.value, self.value_type = value, value_type

    def evaluate(self):
        text = value_of(self.value)
        if self.value_type is bool:
            return yaml.safe_load(text) is True
        return self.value_type(yaml.safe_load(text)) if self.value_type else yaml.safe_load(text)


class Node:
    def __init__(self, package=None, executable=None, name=None, namespace=None, parameters=None, remappings=None,
                 arguments=None, ros_arguments=None, output=None, **_):
        self.kw = dict(package=package, executable=executable, name=name, namespace=namespace, parameters=parameters or [],
                       remappings=remappings or [], arguments=arguments or [], ros_arguments=ros_arguments or [])

    def command(self, index):
        k = self.kw
        if k["package"] != "fql":
            problems.append(f"a node of package {k['package']!r}")
        cmd = [os.path.join(LIB, k["executable"])] + [value_of(a) for a in k["arguments"]]
        if k["ros_arguments"]:
            cmd += ["--ros-args"] + [value_of(a) for a in k["ros_arguments"]]
        cmd += ["--ros-args"]
        name = value_of(k["name"]) if k["name"] is not None else None
        namespace = None
        if name is not None:
            cmd += ["-r", f"__node:={name}"]
        if k["namespace"] is not None:
            namespace = "/" + value_of(k["namespace"]).strip("/")
            cmd += ["-r", f"__ns:={namespace}"]
        full = (namespace.rstrip("/") + "/" + name) if (name is not None and namespace is not None) else None
        for i, p in enumerate(k["parameters"]):
            if isinstance(p, dict):
                values = {}
                for key, v in p.items():
                    values[key] = v.evaluate() if isinstance(v, ParameterValue) else (v if isinstance(v, (int, float, bool)) else yaml.safe_load(value_of(v)))
                path = os.path.join(OUT, f"launch_params_{index}_{i}.yaml")
                with open(path, "w") as f:
                    yaml.dump({full or "/**": {"ros__parameters": values}}, f, default_flow_style=False)
            else:
                path = value_of(p)
                if not os.path.isfile(path):
                    problems.append(f"parameters file {path} is not there")
            cmd += ["--params-file", path]
        for src, dst in k["remappings"]:
            cmd += ["-r", f"{value_of(src)}:={value_of(dst)}"]
        return {"executable": k["executable"], "name": name, "namespace": namespace, "cmd": cmd}


class LaunchDescription:
    def __init__(self, entities):
        self.entities = entities


def install_stubs():
    modules = {
        "launch": {"LaunchDescription": LaunchDescription},
        "launch.actions": {"DeclareLaunchArgument": DeclareLaunchArgument},
        "launch.substitutions": {"LaunchConfiguration": LaunchConfiguration, "PathJoinSubstitution": PathJoinSubstitution},
        "launch_ros": {},
        "launch_ros.actions": {"Node": Node},
        "launch_ros.parameter_descriptions": {"ParameterValue": ParameterValue},
        "launch_ros.substitutions": {"FindPackageShare": FindPackageShare},
    }
    for name, attrs in modules.items():
        m = types.ModuleType(name)
        m.__dict__.update(attrs)
        sys.modules[name] = m


def main():
    global SHARE, LIB, OUT
    path, SHARE, LIB, OUT = sys.argv[1:5]
    for a in sys.argv[5:]:
        k, v = a.split(":=", 1)
        given[k] = v
    install_stubs()
    spec = importlib.util.spec_from_file_location("launch_file", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    for k in given:
        if k not in declared:
            problems.append(f"{k}:= is not an argument of {os.path.basename(path)}")
    # Arguments first (as ros2 launch declares them), then the nodes.
    nodes = [e.command(i) for i, e in enumerate(x for x in description.entities if isinstance(x, Node))]
    undeclared = sorted(used - set(declared))
    problems.extend(f"launch configuration {u} is used but not declared" for u in undeclared)
    print(json.dumps({"declared": sorted(declared), "used": sorted(used), "nodes": nodes, "problems": problems}))
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
