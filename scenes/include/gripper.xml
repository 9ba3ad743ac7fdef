<!-- A mocap-driven parallel gripper. The action moves the mocap body; the end-effector site "ee" sits
     between the fingertips, at the centre of a held block. Fingers are visual (no collisions): grasping
     is "magnetic", a weld constraint per block switched on in capsviz/envs/tabletop.py. -->
<mujoco>
  <body name="gripper" mocap="true" pos="0 -0.05 0.15">
    <site name="ee" pos="0 0 0" size="0.005" rgba="1 1 1 1"/>
    <geom name="palm" type="box" pos="0 0 0.045" size="0.04 0.012 0.008" rgba="0.3 0.3 0.3 1"/>
    <geom name="wrist" type="cylinder" pos="0 0 0.08" size="0.012 0.03" rgba="0.3 0.3 0.3 1"/>
    <body name="finger_left" pos="-0.032 0 0.02">
      <joint name="finger_left" type="slide" axis="1 0 0" range="0 0.007" damping="0.2"/>
      <geom type="box" size="0.005 0.01 0.025" mass="0.02" rgba="0.45 0.45 0.45 1"/>
    </body>
    <body name="finger_right" pos="0.032 0 0.02">
      <joint name="finger_right" type="slide" axis="-1 0 0" range="0 0.007" damping="0.2"/>
      <geom type="box" size="0.005 0.01 0.025" mass="0.02" rgba="0.45 0.45 0.45 1"/>
    </body>
  </body>
</mujoco>
