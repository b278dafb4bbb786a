<!--
  SO-101 task-suite scene: one scene serves every task of envs/tasks.py.
  The arm (so101.xml, base mount at the world origin), a table (collision plane z = 0), a pool of
  free objects and a pool of fixtures. Fixtures are mocap bodies, so a task places them per
  episode through mjx.Data.mocap_pos/quat. Objects and fixtures that a task does not use are
  parked out of reach and out of the front camera's view (|y| >= 0.8 m, envs/scene.py).

  Physics: only the contact pairs listed in <contact> are ever checked (all geoms have
  contype = conaffinity = 0): gripper pads with graspable parts, objects with the table and
  with the fixtures they are placed on or into. Receptacles that objects only rest inside (trays,
  paper box, cup) are visual only: objects rest on the table within them; see envs/so101/README.md.
  Geom groups: 0 = objects, 1 = table/fixtures, 2 = arm (visual), 3 = gripper pads.
-->
<mujoco model="so101_tabletop">
  <include file="so101.xml"/>
  <option timestep="0.005" integrator="implicitfast" iterations="6" ls_iterations="6"/>

  <!-- MJX only (the C engine ignores it): per group of pairs with the same geom types (box-box: 24
       pairs, capsule-box: 2), evaluate only the 8 pairs whose bounding spheres are closest. The
       expert's episodes of every task touch at most 5 box-box pairs at once and need the 6 closest
       (bench/contact_budget.py, bench/RESULTS.md); plane pairs are never culled. -->
  <custom>
    <numeric name="max_geom_pairs" data="8"/>
  </custom>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global offwidth="640" offheight="480"/>
  </visual>

  <default>
    <pair condim="3" friction="1 1 0.005 0.0001 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <default class="obj">
      <geom contype="0" conaffinity="0" group="0" condim="3" friction="1 0.005 0.0001"
            solref="0.01 1" solimp="0.95 0.99 0.001"/>
    </default>
    <default class="fix">
      <geom contype="0" conaffinity="0" group="1" condim="3" rgba="0.75 0.75 0.78 1"
            solref="0.01 1" solimp="0.95 0.99 0.001"/>
    </default>
    <default class="fixvis">
      <geom contype="0" conaffinity="0" group="1" mass="0" rgba="0.75 0.75 0.78 1"/>
    </default>
  </default>

  <worldbody>
    <light pos="0.3 0 1.2" dir="0 0 -1" directional="true"/>
    <geom name="table" type="plane" size="0.6 1.6 0.01" pos="0.2 0 0" rgba="0.55 0.45 0.35 1"
          contype="0" conaffinity="0" condim="3" friction="1 0.005 0.0001" group="1"/>

    <!-- ===== free objects (park positions; envs/scene.py places them) ===== -->
    <body name="cube_a" pos="0.2 0.8 0.015">
      <freejoint name="cube_a"/>
      <geom name="cube_a" class="obj" type="box" size="0.015 0.015 0.015" mass="0.03" rgba="0.9 0.15 0.1 1"/>
    </body>
    <body name="cube_b" pos="0.2 0.9 0.015">
      <freejoint name="cube_b"/>
      <geom name="cube_b" class="obj" type="box" size="0.015 0.015 0.015" mass="0.03" rgba="0.1 0.5 0.9 1"/>
    </body>
    <body name="bottle" pos="0.2 1.0 0.05">
      <freejoint name="bottle"/>
      <geom name="bottle" class="obj" type="box" size="0.016 0.016 0.05" mass="0.06" rgba="0.2 0.7 0.3 1"/>
      <geom name="bottle_cap" class="obj" type="box" pos="0 0 0.058" size="0.007 0.007 0.008" mass="0.005" rgba="0.95 0.95 0.95 1"/>
      <site name="bottle_mouth" pos="0 0 0.066" size="0.004"/>
    </body>
    <!-- marker 2.2 cm square: with a 1.8 cm face (= the fixed pad's width) the box-box grasp contacts are
         degenerate and the grasped marker twists and slips out (envs/targets.py, marker_holder) -->
    <body name="marker" pos="0.2 1.1 0.045">
      <freejoint name="marker"/>
      <geom name="marker" class="obj" type="box" size="0.011 0.011 0.045" mass="0.02" rgba="0.1 0.1 0.1 1"/>
    </body>
    <body name="lid" pos="0.2 1.2 0.008">
      <freejoint name="lid"/>
      <geom name="lid" class="obj" type="box" size="0.021 0.021 0.008" mass="0.02" rgba="0.8 0.6 0.2 1"/>
    </body>
    <body name="headphones" pos="0.2 1.3 0.02">
      <freejoint name="headphones"/>
      <geom name="hp_ear_l" class="obj" type="box" pos="0 0.035 0" size="0.014 0.01 0.02" mass="0.03" rgba="0.15 0.15 0.2 1"/>
      <geom name="hp_ear_r" class="obj" type="box" pos="0 -0.035 0" size="0.014 0.01 0.02" mass="0.03" rgba="0.15 0.15 0.2 1"/>
      <geom name="hp_band" class="obj" type="capsule" fromto="0 -0.03 0.03 0 0.03 0.03" size="0.006" mass="0.02" rgba="0.3 0.3 0.35 1"/>
    </body>

    <!-- ===== fixtures (mocap: placed per episode) ===== -->
    <body name="tray_a" mocap="true" pos="0.45 -0.8 0">
      <geom name="tray_a" class="fixvis" type="box" pos="0 0 0.001" size="0.045 0.045 0.001"/>
      <geom class="fixvis" type="box" pos="0.043 0 0.012" size="0.002 0.045 0.008"/>
      <geom class="fixvis" type="box" pos="-0.043 0 0.012" size="0.002 0.045 0.008"/>
      <geom class="fixvis" type="box" pos="0 0.043 0.012" size="0.045 0.002 0.008"/>
      <geom class="fixvis" type="box" pos="0 -0.043 0.012" size="0.045 0.002 0.008"/>
    </body>
    <body name="tray_b" mocap="true" pos="0.45 -0.9 0">
      <geom name="tray_b" class="fixvis" type="box" pos="0 0 0.001" size="0.045 0.045 0.001"/>
      <geom class="fixvis" type="box" pos="0.043 0 0.012" size="0.002 0.045 0.008"/>
      <geom class="fixvis" type="box" pos="-0.043 0 0.012" size="0.002 0.045 0.008"/>
      <geom class="fixvis" type="box" pos="0 0.043 0.012" size="0.045 0.002 0.008"/>
      <geom class="fixvis" type="box" pos="0 -0.043 0.012" size="0.045 0.002 0.008"/>
    </body>
    <body name="cup" mocap="true" pos="0.45 -1.0 0">
      <geom class="fixvis" type="box" pos="0.022 0 0.035" size="0.003 0.025 0.035" rgba="0.9 0.9 0.95 1"/>
      <geom class="fixvis" type="box" pos="-0.022 0 0.035" size="0.003 0.025 0.035" rgba="0.9 0.9 0.95 1"/>
      <geom class="fixvis" type="box" pos="0 0.022 0.035" size="0.025 0.003 0.035" rgba="0.9 0.9 0.95 1"/>
      <geom class="fixvis" type="box" pos="0 -0.022 0.035" size="0.025 0.003 0.035" rgba="0.9 0.9 0.95 1"/>
    </body>
    <body name="holder_a" mocap="true" pos="0.45 -1.1 0">
      <geom name="holder_a_px" class="fix" type="box" pos="0.019 0 0.03" size="0.003 0.022 0.03" rgba="0.3 0.3 0.6 1"/>
      <geom name="holder_a_nx" class="fix" type="box" pos="-0.019 0 0.03" size="0.003 0.022 0.03" rgba="0.3 0.3 0.6 1"/>
      <geom name="holder_a_py" class="fix" type="box" pos="0 0.019 0.03" size="0.022 0.003 0.03" rgba="0.3 0.3 0.6 1"/>
      <geom name="holder_a_ny" class="fix" type="box" pos="0 -0.019 0.03" size="0.022 0.003 0.03" rgba="0.3 0.3 0.6 1"/>
    </body>
    <body name="holder_b" mocap="true" pos="0.45 -1.15 0">
      <geom name="holder_b_px" class="fix" type="box" pos="0.019 0 0.03" size="0.003 0.022 0.03" rgba="0.3 0.3 0.6 1"/>
      <geom name="holder_b_nx" class="fix" type="box" pos="-0.019 0 0.03" size="0.003 0.022 0.03" rgba="0.3 0.3 0.6 1"/>
      <geom name="holder_b_py" class="fix" type="box" pos="0 0.019 0.03" size="0.022 0.003 0.03" rgba="0.3 0.3 0.6 1"/>
      <geom name="holder_b_ny" class="fix" type="box" pos="0 -0.019 0.03" size="0.022 0.003 0.03" rgba="0.3 0.3 0.6 1"/>
    </body>
    <body name="canister" mocap="true" pos="0.45 -1.2 0">
      <geom name="canister" class="fix" type="box" pos="0 0 0.035" size="0.018 0.018 0.035" rgba="0.55 0.2 0.15 1"/>
    </body>
    <body name="paper_box" mocap="true" pos="0.45 -1.3 0">
      <geom name="paper_box" class="fixvis" type="box" pos="0 0 0.001" size="0.06 0.06 0.001" rgba="0.8 0.7 0.5 1"/>
      <geom class="fixvis" type="box" pos="0.058 0 0.02" size="0.002 0.06 0.02" rgba="0.8 0.7 0.5 1"/>
      <geom class="fixvis" type="box" pos="-0.058 0 0.02" size="0.002 0.06 0.02" rgba="0.8 0.7 0.5 1"/>
      <geom class="fixvis" type="box" pos="0 0.058 0.02" size="0.06 0.002 0.02" rgba="0.8 0.7 0.5 1"/>
      <geom class="fixvis" type="box" pos="0 -0.058 0.02" size="0.06 0.002 0.02" rgba="0.8 0.7 0.5 1"/>
    </body>
    <!-- book and stapler: the base is a mocap fixture (visual); the hinged part is its own body on two
         stiff-damped slide joints that envs/sim.py sets to the base's place at reset (MJX does not
         move the children of mocap bodies, so the hinged part cannot hang below the mocap base).
         Book: cover hinged at the base's -x edge, held 40 deg open by a weak spring, pressed shut.
         Stapler: arm hinged at its -x end with a return spring; pressed = angle ~ 0. -->
    <body name="book" mocap="true" pos="0.45 -1.4 0">
      <geom class="fixvis" type="box" pos="0 0 0.01" size="0.045 0.06 0.01" rgba="0.9 0.9 0.85 1"/>
    </body>
    <body name="book_cover" pos="0.405 -1.4 0.022">
      <joint name="book_cover_x" type="slide" axis="1 0 0" damping="2000" armature="1"/>
      <joint name="book_cover_y" type="slide" axis="0 1 0" damping="2000" armature="1"/>
      <joint name="book_cover" type="hinge" axis="0 -1 0" range="0 1.2" stiffness="0.1" springref="0.84"
             damping="0.01" armature="0.0001"/>
      <geom name="book_cover" class="fix" type="box" pos="0.045 0 0.002" size="0.045 0.06 0.002" mass="0.04" rgba="0.2 0.3 0.7 1"/>
    </body>
    <body name="stapler" mocap="true" pos="0.45 -1.5 0">
      <geom class="fixvis" type="box" pos="0 0 0.006" size="0.07 0.014 0.006" rgba="0.2 0.2 0.2 1"/>
    </body>
    <body name="stapler_arm" pos="0.385 -1.5 0.02">
      <joint name="stapler_arm_x" type="slide" axis="1 0 0" damping="2000" armature="1"/>
      <joint name="stapler_arm_y" type="slide" axis="0 1 0" damping="2000" armature="1"/>
      <joint name="stapler_arm" type="hinge" axis="0 1 0" range="-0.25 0" stiffness="0.5" springref="-0.3" damping="0.02" armature="0.0001"/>
      <geom name="stapler_arm" class="fix" type="box" pos="0.065 0 0.006" size="0.065 0.013 0.006" mass="0.05" rgba="0.75 0.1 0.1 1"/>
    </body>
    <!-- visual goal marks on the table -->
    <body name="mark_a" mocap="true" pos="0.45 -1.6 0">
      <geom class="fixvis" type="box" pos="0 0 0.0005" size="0.02 0.02 0.0005" rgba="0.95 0.85 0.1 1"/>
    </body>
    <body name="mark_b" mocap="true" pos="0.45 -1.7 0">
      <geom class="fixvis" type="box" pos="0 0 0.0005" size="0.02 0.02 0.0005" rgba="0.95 0.85 0.1 1"/>
    </body>

    <camera name="front" mode="fixed" pos="0.6 0 0.4" xyaxes="0 1 0 -0.35 0 0.4" fovy="55"/>
  </worldbody>

  <contact>
    <!-- objects on the table -->
    <pair geom1="cube_a" geom2="table"/>
    <pair geom1="cube_b" geom2="table"/>
    <pair geom1="bottle" geom2="table"/>
    <pair geom1="marker" geom2="table"/>
    <pair geom1="lid" geom2="table"/>
    <pair geom1="hp_ear_l" geom2="table"/>
    <pair geom1="hp_ear_r" geom2="table"/>
    <!-- gripper pads with the graspable / pushable parts -->
    <pair geom1="fixed_pad" geom2="cube_a"/>
    <pair geom1="moving_pad" geom2="cube_a"/>
    <pair geom1="fixed_pad" geom2="cube_b"/>
    <pair geom1="moving_pad" geom2="cube_b"/>
    <pair geom1="fixed_pad" geom2="bottle"/>
    <pair geom1="moving_pad" geom2="bottle"/>
    <pair geom1="fixed_pad" geom2="marker"/>
    <pair geom1="moving_pad" geom2="marker"/>
    <pair geom1="fixed_pad" geom2="lid"/>
    <pair geom1="moving_pad" geom2="lid"/>
    <pair geom1="fixed_pad" geom2="hp_band"/>
    <pair geom1="moving_pad" geom2="hp_band"/>
    <pair geom1="fixed_pad" geom2="book_cover"/>
    <pair geom1="moving_pad" geom2="book_cover"/>
    <pair geom1="fixed_pad" geom2="stapler_arm"/>
    <pair geom1="moving_pad" geom2="stapler_arm"/>
    <!-- objects with each other and with the fixtures they go on or into -->
    <pair geom1="cube_a" geom2="cube_b"/>
    <pair geom1="marker" geom2="holder_a_px"/>
    <pair geom1="marker" geom2="holder_a_nx"/>
    <pair geom1="marker" geom2="holder_a_py"/>
    <pair geom1="marker" geom2="holder_a_ny"/>
    <pair geom1="marker" geom2="holder_b_px"/>
    <pair geom1="marker" geom2="holder_b_nx"/>
    <pair geom1="marker" geom2="holder_b_py"/>
    <pair geom1="marker" geom2="holder_b_ny"/>
    <pair geom1="lid" geom2="canister"/>
  </contact>
</mujoco>
