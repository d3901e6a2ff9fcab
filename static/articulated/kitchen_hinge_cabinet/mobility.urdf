<?xml version="1.0" ?>
<robot name="kitchen_hinge_cabinet">
  <link name="base"/>
  <link name="link_0">
    <visual name="link_0"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0.obj"/></geometry></visual>
    <collision name="link_0_collision_0"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_0.obj"/></geometry></collision>
    <collision name="link_0_collision_1"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_1.obj"/></geometry></collision>
    <collision name="link_0_collision_2"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_2.obj"/></geometry></collision>
    <collision name="link_0_collision_3"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_3.obj"/></geometry></collision>
    <collision name="link_0_collision_4"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_4.obj"/></geometry></collision>
    <collision name="link_0_collision_5"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_5.obj"/></geometry></collision>
    <collision name="link_0_collision_6"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_6.obj"/></geometry></collision>
    <collision name="link_0_collision_7"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_7.obj"/></geometry></collision>
    <collision name="link_0_collision_8"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_8.obj"/></geometry></collision>
  </link>
  <link name="link_1">
    <visual name="link_1"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_1.obj"/></geometry></visual>
    <collision name="link_1_collision_0"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_1_collision_0.obj"/></geometry></collision>
  </link>
  <link name="link_2">
    <visual name="link_2"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_2.obj"/></geometry></visual>
    <collision name="link_2_collision_0"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_2_collision_0.obj"/></geometry></collision>
    <collision name="link_2_collision_1"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_2_collision_1.obj"/></geometry></collision>
    <collision name="link_2_collision_2"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_2_collision_2.obj"/></geometry></collision>
  </link>
  <link name="link_3">
    <visual name="link_3"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_3.obj"/></geometry></visual>
    <collision name="link_3_collision_0"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_3_collision_0.obj"/></geometry></collision>
  </link>
  <link name="link_4">
    <visual name="link_4"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_4.obj"/></geometry></visual>
    <collision name="link_4_collision_0"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_4_collision_0.obj"/></geometry></collision>
    <collision name="link_4_collision_1"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_4_collision_1.obj"/></geometry></collision>
    <collision name="link_4_collision_2"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_4_collision_2.obj"/></geometry></collision>
  </link>
  <joint name="joint_0" type="fixed">
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <child link="link_0"/>
    <parent link="base"/>
  </joint>
  <joint name="joint_1" type="revolute">
    <origin xyz="0.235 -0.38 0.2" rpy="0 0 0"/>
    <axis xyz="0 0 -1"/>
    <child link="link_1"/>
    <parent link="link_0"/>
    <limit lower="0" upper="1.57" effort="100" velocity="1"/>
  </joint>
  <joint name="joint_2" type="fixed">
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <child link="link_2"/>
    <parent link="link_1"/>
  </joint>
  <joint name="joint_3" type="revolute">
    <origin xyz="0.235 0.38 0.2" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <child link="link_3"/>
    <parent link="link_0"/>
    <limit lower="0" upper="1.57" effort="100" velocity="1"/>
  </joint>
  <joint name="joint_4" type="fixed">
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <child link="link_4"/>
    <parent link="link_3"/>
  </joint>
</robot>
