<!-- fork: a planar puck on a table must reach the goal past a barrier.
     Two routes: a narrow channel through the barrier (short, with a disturbance force inside, see
     capsviz/envs/fork.py) and a wide passage around its left end (long, safe).
     Units: metres, kilograms, seconds. The puck slides in x/y at a fixed height; a velocity servo per
     axis drives it. Only the puck and the walls collide (contype/conaffinity 1); everything else is visual. -->
<mujoco model="fork">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" gravity="0 0 -9.81"/>
  <size nuserdata="2"/>  <!-- userdata[0]: 1 once the puck touched a wall (sticky); userdata[1]: gust direction (+1/-1); both copied with MjData -->
  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.2 0.2 0.2" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0"/>
    <default class="wall">
      <geom type="box" contype="1" conaffinity="1" rgba="0.55 0.45 0.35 1" friction="0.3 0.005 0.0001"/>
    </default>
  </default>
  <worldbody>
    <light name="key" pos="0 -0.3 1.2" dir="0 0.25 -1" directional="true" castshadow="false" diffuse="0.55 0.55 0.55" ambient="0.25 0.25 0.25"/>
    <camera name="top" pos="0 0 1.05" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <camera name="front" pos="0 -0.75 0.65" xyaxes="1 0 0 0 0.65 0.76" fovy="45"/>
    <geom name="table" type="box" pos="0 0 -0.02" size="0.5 0.38 0.02" rgba="0.72 0.72 0.68 1"/>
    <!-- outer arena: inner faces at x = +-0.40, y = +-0.28 -->
    <geom name="wall_left" class="wall" pos="-0.41 0 0.02" size="0.01 0.29 0.02"/>
    <geom name="wall_right" class="wall" pos="0.41 0 0.02" size="0.01 0.29 0.02"/>
    <geom name="wall_back" class="wall" pos="0 0.29 0.02" size="0.42 0.01 0.02"/>
    <geom name="wall_front" class="wall" pos="0 -0.29 0.02" size="0.42 0.01 0.02"/>
    <!-- barrier y in [-0.06, 0.06]: left block x in [-0.22, 0.095], right block x in [0.145, 0.40];
         the channel between them is 0.05 wide (puck radius 0.015: 0.01 clearance a side). -->
    <geom name="wall_barrier_left" class="wall" pos="-0.0625 0 0.02" size="0.1575 0.06 0.02"/>
    <geom name="wall_barrier_right" class="wall" pos="0.2725 0 0.02" size="0.1275 0.06 0.02"/>
    <geom name="goal" type="cylinder" pos="0 0.2 0.0005" size="0.03 0.0005" rgba="0.2 0.8 0.3 1"/>
    <geom name="channel_zone" type="box" pos="0.12 0 0.0005" size="0.025 0.06 0.0005" rgba="0.95 0.6 0.2 0.6"/>
    <body name="puck" pos="0 0 0.015">
      <joint name="puck_x" type="slide" axis="1 0 0" damping="0.05"/>
      <joint name="puck_y" type="slide" axis="0 1 0" damping="0.05"/>
      <geom name="puck" type="cylinder" size="0.015 0.015" mass="0.1" contype="1" conaffinity="1" rgba="0.15 0.35 0.9 1"/>
      <site name="ee" pos="0 0 0" size="0.004" rgba="1 1 1 1"/>
    </body>
  </worldbody>
  <actuator>
    <!-- force = kv * (ctrl - qdot); ctrl is the commanded velocity in m/s -->
    <velocity name="vx" joint="puck_x" kv="10" ctrlrange="-0.4 0.4"/>
    <velocity name="vy" joint="puck_y" kv="10" ctrlrange="-0.4 0.4"/>
  </actuator>
</mujoco>
