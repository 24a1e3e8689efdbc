<!-- Reach3: a three-joint arm written for fql (issue 38), not derived from another model. A turntable
     (yaw about z) carries a shoulder and an elbow (pitch); the fingertip is a site at the end of the
     forearm. The target is a small ball on three slide joints of its own, which the task file places
     anew each episode; it touches nothing (contype 0), and its joints' heavy damping holds it where it
     is put against gravity (it sinks by ~1e-5 m/s). Gravity is on: holding the arm up costs effort. -->
<mujoco model="reach3">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option timestep="0.01"/>
  <default>
    <joint damping="0.3" armature="0.005"/>
    <geom contype="0" conaffinity="0" density="500" rgba="0.55 0.6 0.7 1"/>
    <motor ctrllimited="true" ctrlrange="-1 1"/>
  </default>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.3 0.33 0.36 1"/>
    <geom name="pedestal" type="cylinder" fromto="0 0 0 0 0 0.26" size="0.05" rgba="0.25 0.25 0.25 1"/>
    <body name="turntable" pos="0 0 0.3">
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <geom type="cylinder" fromto="0 0 -0.04 0 0 0.0" size="0.045"/>
      <body name="upper_arm">
        <joint name="shoulder" type="hinge" axis="0 1 0" limited="true" range="-120 120"/>
        <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.025"/>
        <body name="forearm" pos="0.25 0 0">
          <joint name="elbow" type="hinge" axis="0 1 0" limited="true" range="-150 150"/>
          <geom type="capsule" fromto="0 0 0 0.22 0 0" size="0.02" rgba="0.7 0.6 0.5 1"/>
          <site name="fingertip" pos="0.24 0 0" size="0.015" rgba="0.9 0.2 0.2 1"/>
        </body>
      </body>
    </body>
    <body name="target" pos="0 0 0.3">
      <joint name="target_x" type="slide" axis="1 0 0" damping="1000"/>
      <joint name="target_y" type="slide" axis="0 1 0" damping="1000"/>
      <joint name="target_z" type="slide" axis="0 0 1" damping="1000"/>
      <geom type="sphere" size="0.02" mass="0.001" rgba="0.2 0.8 0.3 1"/>
      <site name="target" size="0.005"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="yaw" joint="yaw" gear="2"/>
    <motor name="shoulder" joint="shoulder" gear="4"/>
    <motor name="elbow" joint="elbow" gear="2"/>
  </actuator>
</mujoco>
