<!--
  SO-101 follower arm (TheRobotStudio / Hugging Face), primitive-geom MJCF for MuJoCo + MJX.
  Written for tpflow-jax; no meshes. All lengths in m, angles in rad, masses in kg.

  Sources of the numbers (read 2025/2026, see envs/so101/README.md for details):
  * Kinematic chain (body pos/quat, joint axes, joint ranges), inertials (mass, COM, full inertia):
    TheRobotStudio/SO-ARM100 Simulation/SO101/so101_new_calib.urdf + so101_new_calib.xml
    (onshape-to-robot export of the official CAD), identical to the numbers in
    google-deepmind/mujoco_menagerie robotstudio_so101/so101.xml. Quaternions that are
    multiples of 90 deg are written exactly (e.g. "1 -1 -1 -1", MuJoCo normalises).
  * Zero/sign convention = "new calibration" of SO-ARM100: each joint's zero is the middle of its
    range (README of Simulation/SO101). This is the convention LeRobot uses: its calibration
    (so101_follower.py: set_half_turn_homings + record_ranges_of_motion) and MotorNormMode.DEGREES
    (motors_bus.py _normalize: deg = (raw - (min+max)/2) * 360 / 4095) put 0 deg at the middle of
    the recorded range, and LeRobot feeds these degrees unchanged into so101_new_calib.urdf for
    its kinematics (model/kinematics.py, so101_follower_end_effector.py). At q = 0 the upper arm
    is vertical and the forearm horizontal, pointing +x ("L" pose). Gripper: 0 rad = jaws closed
    to the CAD zero, +q opens; LeRobot maps the gripper to RANGE_0_100 (0 = closed, 100 = open).
    wrist_roll carries the 0.0487 rad CAD offset of the latest URDF (range -157.2..162.8 deg).
  * gripperframe = fixed-jaw tip, pos/orientation of gripper_frame_link in the latest
    so101_new_calib.urdf (rpy 0 pi 0: site z = approach direction along the fingers).
    baseframe = base mount origin (base body origin, mount plate bottom plane ~ z = 0).
  * Servo (Feetech STS3215 C018, 12 V, 1/345): stall torque 30 kg*cm = 2.94 N*m (datasheet, as
    also used by menagerie), no-load speed 45 rpm = 4.71 rad/s. Joint damping 0.6 N*m*s/rad
    (~ stall torque / no-load speed, back-EMF), armature 0.028 kg*m^2, frictionloss 0.052 N*m:
    system-identified values from Open_Duck_Playground, via SO-ARM100 joints_properties.xml.
    Gripper forcerange = 50 % of stall (1.47 N*m): LeRobot so_follower.py sets the gripper's
    Max_Torque_Limit to 500/1000. Pads and objects: solref 0.01 1, solimp 0.95 0.99 0.001.
    kp = 18 N*m/rad: Open Duck identified 17.8; robonine.com measured 20-30 ticks (1.8-2.6 deg,
    incl. ~1 deg backlash) sag under 1.04 N*m at the default P gain 32, i.e. ~36 N*m/rad, halved
    for LeRobot's P_Coefficient = 16. kv = 0 (servo damping is the joint damping above).
  * Collisions: arm geoms are visual only (contype = conaffinity = 0). Bits: 1 = table,
    2 = object, 4 = gripper pad. Only objects have conaffinity (= 7), so the only checked pairs
    are object-table, object-object and object-pad.
-->
<mujoco model="so101">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004" integrator="implicitfast" iterations="6" ls_iterations="6"/>

  <default>
    <default class="so101">
      <joint type="hinge" axis="0 0 1" damping="0.6" frictionloss="0.052" armature="0.028"/>
      <position kp="18" kv="0" forcerange="-2.94 2.94"/>
      <site group="4" rgba="1 0 0 1" size="0.004"/>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="2" mass="0" rgba="1 0.82 0.12 1"/>
        <default class="servo">
          <geom type="box" size="0.0225 0.0165 0.0175" rgba="0.1 0.1 0.1 1"/>
        </default>
      </default>
      <default class="pad">
        <geom type="box" contype="4" conaffinity="0" group="3" mass="0" condim="3"
              friction="1.0 0.01 0.001" solref="0.01 1" solimp="0.95 0.99 0.001"
              rgba="0.9 0.1 0.1 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base" childclass="so101">
      <inertial pos="0.0137179 -5.19711e-05 0.0334843" mass="0.147"
                fullinertia="0.000114686 0.000136117 0.000130364 -4.59787e-07 4.97151e-06 9.75275e-08"/>
      <site name="baseframe" pos="0 0 0"/>
      <geom class="visual" type="box" pos="0.005 0 0.012" size="0.05 0.045 0.012"/>
      <geom class="servo" pos="0.0263 0 0.0437" size="0.0225 0.0165 0.0175"/>

      <body name="shoulder" pos="0.0388353 0 0.0624" quat="0 0 1 0">
        <joint name="shoulder_pan" range="-1.91986 1.91986"/>
        <inertial pos="-0.0307604 -1.66727e-05 -0.0252713" mass="0.100006"
                  fullinertia="8.3759e-05 8.10403e-05 2.39783e-05 7.55525e-08 -1.16342e-06 1.54663e-07"/>
        <geom class="servo" pos="-0.0304 0 -0.0387" size="0.0175 0.0225 0.0165"/>
        <geom class="visual" type="box" pos="-0.03 0 -0.005" size="0.03 0.025 0.015"/>

        <body name="upper_arm" pos="-0.0303992 -0.0182778 -0.0542" quat="1 -1 -1 -1">
          <joint name="shoulder_lift" range="-1.74533 1.74533"/>
          <inertial pos="-0.0898471 -0.00838224 0.0184089" mass="0.103"
                    fullinertia="4.08002e-05 0.000147318 0.000142487 -1.97819e-05 -4.03016e-08 8.97326e-09"/>
          <geom class="visual" type="capsule" fromto="0 0 0.0182 -0.11257 -0.028 0.0182" size="0.014"/>
          <geom class="servo" pos="-0.11257 -0.0155 0.0187" size="0.0165 0.0225 0.0175"/>

          <body name="lower_arm" pos="-0.11257 -0.028 0" quat="1 0 0 1">
            <joint name="elbow_flex" range="-1.69 1.69"/>
            <inertial pos="-0.0980701 0.00324376 0.0182831" mass="0.104"
                      fullinertia="2.87438e-05 0.000159844 0.00014529 7.41152e-06 1.26409e-06 -4.90188e-08"/>
            <geom class="visual" type="capsule" fromto="0 0 0.0182 -0.1349 0.0052 0.0182" size="0.012"/>
            <geom class="servo" pos="-0.1224 0.0052 0.0187" size="0.0225 0.0165 0.0175"/>

            <body name="wrist" pos="-0.1349 0.0052 0" quat="1 0 0 -1">
              <joint name="wrist_flex" range="-1.65806 1.65806"/>
              <inertial pos="-0.000103312 -0.0386143 0.0281156" mass="0.079"
                        fullinertia="3.68263e-05 2.5391e-05 2.1e-05 1.7893e-08 -5.28128e-08 3.6412e-06"/>
              <geom class="servo" pos="0 -0.0424 0.0256" size="0.0165 0.0225 0.0175"/>
              <geom class="visual" type="capsule" fromto="0 0 0.0181 0 -0.05 0.0181" size="0.012"/>

              <body name="gripper" pos="0 -0.0611 0.0181" quat="0.0172091 -0.0172091 0.706897 0.706897">
                <joint name="wrist_roll" range="-2.74385 2.84121"/>
                <inertial pos="0.000213627 0.000245138 -0.025187" mass="0.087"
                          fullinertia="2.75087e-05 4.33657e-05 3.45059e-05 -3.35241e-07 -5.7352e-06 -5.17847e-08"/>
                <geom class="servo" pos="0.0077 0.0001 -0.0234" size="0.0225 0.0175 0.0165"/>
                <geom class="visual" type="box" pos="-0.0025 0 -0.022" size="0.03 0.015 0.015"/>
                <!-- fixed jaw finger; its inner (+x) face ends at the tool point -->
                <geom class="visual" type="box" pos="-0.0125 0 -0.072" size="0.0045 0.009 0.028"/>
                <geom name="fixed_pad" class="pad" pos="-0.0100 0 -0.086" size="0.002 0.009 0.013"/>
                <site name="gripperframe" pos="-0.0079 -0.000218121 -0.0981274" quat="0 0 1 0"/>
                <!-- optional wrist camera (EnvConfig.camera="wrist"): looks along the fingers -->
                <camera name="wrist" pos="0.035 0 -0.03" fovy="75"/>

                <body name="moving_jaw" pos="0.0202 0.0188 -0.0234" quat="1 1 0 0">
                  <joint name="gripper" range="-0.174533 1.74533"/>
                  <inertial pos="-0.00157495 -0.0300244 0.0192755" mass="0.012"
                            fullinertia="6.61427e-06 1.89032e-06 5.28738e-06 -3.19807e-07 -5.90717e-09 -1.09945e-07"/>
                  <geom class="visual" type="box" pos="-0.006 -0.045 0.0189" size="0.004 0.035 0.008"/>
                  <geom name="moving_pad" class="pad" pos="-0.0105 -0.072 0.0189" size="0.002 0.012 0.008"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- inheritrange=1: ctrlrange = joint range; forcerange = STS3215 stall torque (class default). -->
  <actuator>
    <position class="so101" name="shoulder_pan" joint="shoulder_pan" inheritrange="1"/>
    <position class="so101" name="shoulder_lift" joint="shoulder_lift" inheritrange="1"/>
    <position class="so101" name="elbow_flex" joint="elbow_flex" inheritrange="1"/>
    <position class="so101" name="wrist_flex" joint="wrist_flex" inheritrange="1"/>
    <position class="so101" name="wrist_roll" joint="wrist_roll" inheritrange="1"/>
    <!-- LeRobot so_follower.configure() writes Max_Torque_Limit = 500 (50 %) to the gripper servo -->
    <position class="so101" name="gripper" joint="gripper" inheritrange="1" forcerange="-1.47 1.47"/>
  </actuator>
</mujoco>
