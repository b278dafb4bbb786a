<!--
  SO-101 tabletop scene: arm (so101.xml, base mount at the world origin on the table top z = 0),
  a table (collision plane at z = 0 plus a visual slab), one free 3 cm / 30 g cube in front of
  the arm (+x is "front" of the arm) and a fixed front camera `front` looking back at the workspace.
  Collision bits as in so101.xml: 1 = table, 2 = object, 4 = gripper pad.
-->
<mujoco model="so101_scene">
  <include file="so101.xml"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global offwidth="640" offheight="480"/>
  </visual>

  <asset>
    <texture name="wood" type="2d" builtin="flat" rgb1="0.55 0.45 0.35" width="64" height="64"/>
    <material name="table" texture="wood" rgba="1 1 1 1"/>
  </asset>

  <worldbody>
    <light pos="0.3 0 1.2" dir="0 0 -1" directional="true"/>
    <!-- table top: infinite collision plane at z = 0 (only objects collide with it) -->
    <geom name="table" type="plane" size="0.6 0.6 0.01" pos="0.2 0 0" material="table"
          contype="1" conaffinity="0" condim="3" friction="1 0.005 0.0001"/>
    <geom name="table_slab" type="box" size="0.6 0.6 0.02" pos="0.2 0 -0.0201" material="table"
          contype="0" conaffinity="0" group="1"/>

    <body name="cube" pos="0.22 0 0.015">
      <freejoint name="cube"/>
      <geom name="cube" type="box" size="0.015 0.015 0.015" mass="0.03" rgba="0.1 0.6 0.9 1"
            contype="2" conaffinity="7" condim="3" friction="1 0.005 0.0001"
            solref="0.01 1" solimp="0.95 0.99 0.001"/>
    </body>

    <!-- front camera: 0.6 m in front of the base, 0.4 m up, looking at ~(0.2, 0, 0.05) -->
    <camera name="front" mode="fixed" pos="0.6 0 0.4" xyaxes="0 1 0 -0.35 0 0.4" fovy="55"/>
  </worldbody>
</mujoco>
