<!-- One inactive weld per block: when active, it holds the block's centre at the "ee" site, upright.
     relpose is fixed in the model, so switching a weld on needs only data.eq_active. -->
<mujoco>
  <equality>
    <weld name="grasp_red" body1="gripper" body2="red" relpose="0 0 0 1 0 0 0" active="false" solref="0.01 1"/>
    <weld name="grasp_green" body1="gripper" body2="green" relpose="0 0 0 1 0 0 0" active="false" solref="0.01 1"/>
    <weld name="grasp_blue" body1="gripper" body2="blue" relpose="0 0 0 1 0 0 0" active="false" solref="0.01 1"/>
  </equality>
  <actuator>
    <!-- ctrl 0 open, 0.007 (finger travel, m) closed: fingers are visual, the grasp itself is the weld -->
    <position name="finger_left" joint="finger_left" kp="5" ctrlrange="0 0.007"/>
    <position name="finger_right" joint="finger_right" kp="5" ctrlrange="0 0.007"/>
  </actuator>
</mujoco>
