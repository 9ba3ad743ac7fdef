<!-- Three 4 cm blocks. Their poses are set at reset; these positions are only defaults. -->
<mujoco>
  <body name="red" pos="-0.1 -0.1 0.02">
    <freejoint name="red"/>
    <geom name="red" type="box" size="0.02 0.02 0.02" mass="0.05" rgba="0.85 0.15 0.15 1" contype="1" conaffinity="1" friction="1 0.005 0.0001"/>
  </body>
  <body name="green" pos="0 -0.1 0.02">
    <freejoint name="green"/>
    <geom name="green" type="box" size="0.02 0.02 0.02" mass="0.05" rgba="0.15 0.7 0.2 1" contype="1" conaffinity="1" friction="1 0.005 0.0001"/>
  </body>
  <body name="blue" pos="0.1 -0.1 0.02">
    <freejoint name="blue"/>
    <geom name="blue" type="box" size="0.02 0.02 0.02" mass="0.05" rgba="0.15 0.3 0.9 1" contype="1" conaffinity="1" friction="1 0.005 0.0001"/>
  </body>
</mujoco>
