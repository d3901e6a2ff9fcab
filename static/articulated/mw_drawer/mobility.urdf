<?xml version="1.0" ?>
<robot name="mw_drawer">
  <link name="base"/>
  <link name="link_0">
    <visual name="link_0"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0.obj"/></geometry></visual>
    <collision name="link_0_collision_0"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_0.obj"/></geometry></collision>
    <collision name="link_0_collision_1"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_1.obj"/></geometry></collision>
    <collision name="link_0_collision_2"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_2.obj"/></geometry></collision>
    <collision name="link_0_collision_3"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_3.obj"/></geometry></collision>
    <collision name="link_0_collision_4"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_0_collision_4.obj"/></geometry></collision>
  </link>
  <link name="link_1">
    <visual name="link_1"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_1.obj"/></geometry></visual>
    <collision name="link_1_collision_0"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_1_collision_0.obj"/></geometry></collision>
    <collision name="link_1_collision_1"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_1_collision_1.obj"/></geometry></collision>
    <collision name="link_1_collision_2"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_1_collision_2.obj"/></geometry></collision>
    <collision name="link_1_collision_3"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_1_collision_3.obj"/></geometry></collision>
    <collision name="link_1_collision_4"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_1_collision_4.obj"/></geometry></collision>
  </link>
  <link name="link_2">
    <visual name="link_2"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_2.obj"/></geometry></visual>
    <collision name="link_2_collision_0"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_2_collision_0.obj"/></geometry></collision>
    <collision name="link_2_collision_1"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_2_collision_1.obj"/></geometry></collision>
    <collision name="link_2_collision_2"><origin xyz="0 0 0"/><geometry><mesh filename="textured_objs/link_2_collision_2.obj"/></geometry></collision>
  </link>
  <joint name="joint_0" type="fixed">
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <child link="link_0"/>
    <parent link="base"/>
  </joint>
  <joint name="joint_1" type="prismatic">
    <origin xyz="-0.0245 0 0.09" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <child link="link_1"/>
    <parent link="link_0"/>
    <limit lower="0" upper="0.16" effort="100" velocity="1"/>
  </joint>
  <joint name="joint_2" type="fixed">
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <child link="link_2"/>
    <parent link="link_1"/>
  </joint>
</robot>
