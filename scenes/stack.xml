<!-- stack: three blocks on a table and a mocap gripper; the instruction names which block goes on which. -->
<mujoco model="stack">
  <include file="include/tabletop.xml"/>
  <worldbody>
    <light name="key" pos="0 -0.3 1.2" dir="0 0.25 -1" directional="true" castshadow="false" diffuse="0.55 0.55 0.55" ambient="0.25 0.25 0.25"/>
    <camera name="top" pos="0 -0.02 0.9" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <camera name="front" pos="0 -0.65 0.45" xyaxes="1 0 0 0 0.55 0.83" fovy="45"/>
    <geom name="table" type="box" pos="0 0 -0.02" size="0.4 0.3 0.02" rgba="0.72 0.72 0.68 1" contype="1" conaffinity="1"/>
    <include file="include/gripper.xml"/>
    <include file="include/blocks.xml"/>
  </worldbody>
  <include file="include/welds.xml"/>
</mujoco>
