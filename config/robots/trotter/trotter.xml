<!-- Trotter: a four-legged walker written for fql (issue 38), not derived from another model.
     A flat box body on four two-segment legs, each leg a hip and a knee hinge that swing it in the
     walking plane (x-z); 8 motors. Robot geoms touch the floor only (contype 1, conaffinity 0), so
     legs pass through each other instead of locking up. Standing height ~0.3 m, mass ~8 kg. -->
<mujoco model="trotter">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option timestep="0.005" integrator="Euler"/>
  <default>
    <joint type="hinge" axis="0 1 0" damping="0.5" armature="0.01" stiffness="6" limited="true"/>
    <geom contype="1" conaffinity="0" condim="3" friction="1 0.5 0.5" density="600" rgba="0.75 0.6 0.35 1"/>
    <motor ctrllimited="true" ctrlrange="-1 1" gear="15"/>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="40 40 0.1" contype="1" conaffinity="1" rgba="0.35 0.4 0.45 1"/>
    <body name="body" pos="0 0 0.36">
      <freejoint name="root"/>
      <geom name="body" type="box" size="0.24 0.12 0.04"/>
      <geom name="head" type="sphere" size="0.06" pos="0.27 0 0.04" density="200"/>
      <body name="front_left_thigh" pos="0.2 0.14 0">
        <joint name="front_left_hip" range="-50 50"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.15" size="0.025"/>
        <body name="front_left_shin" pos="0 0 -0.15">
          <joint name="front_left_knee" range="-100 0"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.15" size="0.02"/>
        </body>
      </body>
      <body name="front_right_thigh" pos="0.2 -0.14 0">
        <joint name="front_right_hip" range="-50 50"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.15" size="0.025"/>
        <body name="front_right_shin" pos="0 0 -0.15">
          <joint name="front_right_knee" range="-100 0"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.15" size="0.02"/>
        </body>
      </body>
      <body name="hind_left_thigh" pos="-0.2 0.14 0">
        <joint name="hind_left_hip" range="-50 50"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.15" size="0.025"/>
        <body name="hind_left_shin" pos="0 0 -0.15">
          <joint name="hind_left_knee" range="0 100"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.15" size="0.02"/>
        </body>
      </body>
      <body name="hind_right_thigh" pos="-0.2 -0.14 0">
        <joint name="hind_right_hip" range="-50 50"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.15" size="0.025"/>
        <body name="hind_right_shin" pos="0 0 -0.15">
          <joint name="hind_right_knee" range="0 100"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.15" size="0.02"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="front_left_hip" joint="front_left_hip"/>
    <motor name="front_left_knee" joint="front_left_knee"/>
    <motor name="front_right_hip" joint="front_right_hip"/>
    <motor name="front_right_knee" joint="front_right_knee"/>
    <motor name="hind_left_hip" joint="hind_left_hip"/>
    <motor name="hind_left_knee" joint="hind_left_knee"/>
    <motor name="hind_right_hip" joint="hind_right_hip"/>
    <motor name="hind_right_knee" joint="hind_right_knee"/>
  </actuator>
</mujoco>
