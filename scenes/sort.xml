<!-- sort: three blocks, three bins in a row and a mocap gripper; three-stage "put X in bin A, then Y in bin B, then Z in bin C".
     Bins: inner floor 0.12 x 0.12 m centred at (-0.24, 0.15), (0, 0.15), (0.24, 0.15), low walls 0.03 m high. -->
<mujoco model="sort">
  <include file="include/tabletop.xml"/>
  <default>
    <default class="bin">
      <geom type="box" contype="1" conaffinity="1" rgba="0.6 0.6 0.65 1"/>
    </default>
  </default>
  <worldbody>
    <light name="key" pos="0 -0.3 1.2" dir="0 0.25 -1" directional="true" castshadow="false" diffuse="0.55 0.55 0.55" ambient="0.25 0.25 0.25"/>
    <camera name="top" pos="0 0.02 0.95" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <camera name="front" pos="0 -0.65 0.5" xyaxes="1 0 0 0 0.6 0.8" fovy="45"/>
    <geom name="table" type="box" pos="0 0 -0.02" size="0.4 0.3 0.02" rgba="0.72 0.72 0.68 1" contype="1" conaffinity="1"/>
    <body name="bin_left" pos="-0.24 0.15 0">
      <geom class="bin" name="bin_left_floor" pos="0 0 0.0025" size="0.07 0.07 0.0025" rgba="0.9 0.75 0.3 1"/>
      <geom class="bin" pos="-0.065 0 0.015" size="0.005 0.07 0.015"/>
      <geom class="bin" pos="0.065 0 0.015" size="0.005 0.07 0.015"/>
      <geom class="bin" pos="0 -0.065 0.015" size="0.07 0.005 0.015"/>
      <geom class="bin" pos="0 0.065 0.015" size="0.07 0.005 0.015"/>
    </body>
    <body name="bin_middle" pos="0 0.15 0">
      <geom class="bin" name="bin_middle_floor" pos="0 0 0.0025" size="0.07 0.07 0.0025" rgba="0.75 0.5 0.85 1"/>
      <geom class="bin" pos="-0.065 0 0.015" size="0.005 0.07 0.015"/>
      <geom class="bin" pos="0.065 0 0.015" size="0.005 0.07 0.015"/>
      <geom class="bin" pos="0 -0.065 0.015" size="0.07 0.005 0.015"/>
      <geom class="bin" pos="0 0.065 0.015" size="0.07 0.005 0.015"/>
    </body>
    <body name="bin_right" pos="0.24 0.15 0">
      <geom class="bin" name="bin_right_floor" pos="0 0 0.0025" size="0.07 0.07 0.0025" rgba="0.4 0.6 0.9 1"/>
      <geom class="bin" pos="-0.065 0 0.015" size="0.005 0.07 0.015"/>
      <geom class="bin" pos="0.065 0 0.015" size="0.005 0.07 0.015"/>
      <geom class="bin" pos="0 -0.065 0.015" size="0.07 0.005 0.015"/>
      <geom class="bin" pos="0 0.065 0.015" size="0.07 0.005 0.015"/>
    </body>
    <include file="include/gripper.xml"/>
    <include file="include/blocks.xml"/>
  </worldbody>
  <include file="include/welds.xml"/>
</mujoco>
