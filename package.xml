<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <!-- The Cargo package's own name: cargo-ament-build installs under it (lib/fql/, share/fql/). -->
  <name>fql</name>
  <version>0.1.0</version>
  <description>Frictional Q-learning as ROS 2 nodes: fql_sim (a MuJoCo task) and fql_agent (online training, or a policy server for a robot stack), in pure Rust with no ROS installation needed to build them.</description>
  <maintainer email="fql@example.com">fql</maintainer>
  <license>MIT</license>

  <!-- The nodes speak fql_msgs' types themselves (CDR in Rust); ros2 topic echo of /fql/action needs them. -->
  <exec_depend>fql_msgs</exec_depend>

  <export>
    <build_type>ament_cargo</build_type>
  </export>
</package>
