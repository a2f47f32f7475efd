<!--
  UR5 arm with VIMA-Bench's two end effectors (suction cup, spatula), for vimajax.

  The file keeps the name ur5e.xml (task text), but models the UR5 that VIMA-Bench uses.

  Kinematics: the published UR5 DH parameters (d1 0.089159, a2 -0.425, a3 -0.39225, d4 0.10915,
  d5 0.09465, d6 0.0823; alpha pi/2, 0, 0, pi/2, -pi/2, 0). Each body's frame is DH frame i-1
  rotated by its joint about z, so joint values equal the real robot's (and VIMA's URDF) values.
  VIMA's URDF rotates base_link by pi about z; with that the UR "base" (DH) frame coincides with
  the world frame, so the robot faces +x. Home pose pi*(-1, -0.5, 0.5, -0.5, -0.5, 0) puts
  tool_tip at (0.4869, 0.1092, 0.3119), the tool pointing straight down (the 0.109 y offset is d4).

  Sites:
    tool0     the flange, DH frame 6 (z out of the flange, along the tool axis).
    tool_tip  0.12 m beyond tool0 along the tool axis: VIMA's IK target. Its frame follows VIMA's
              convention: identity orientation = tool straight down (tool axis = -z of the site)
              and the site x axis is the tool's "yaw" axis; at home the site frame is the identity.

  End effectors (children of wrist_3, frame = tool_tip orientation, origin at the flange):
    suction   visual cup + collision sphere suction_tip (r 12 mm, centre 7 mm above tool_tip), so its
              lowest point is 5 mm below tool_tip when pointing down (VIMA: a 1 mm cylinder; a
              bigger sphere keeps its centre out of a pressed object, where the normal would flip).
    spatula   blade box 0.05 wide (site y) x 0.005 thick (site x) x 0.11 tall, lower edge at
              tool_tip height; with tool yaw theta its face is perpendicular to (cos, sin)(theta).
  Both exist in every env; the world switches one off per env (e.g. per-env geom contype or
  conaffinity).

  Collision bits: every arm/visual geom has contype=0 conaffinity=0. Only suction_tip and
  spatula_blade collide, with contype=2 conaffinity=2 (bit 1). They touch a world geom only if that
  geom has bit 1 set in its contype or conaffinity (e.g. objects and the ground plane use
  contype=1 conaffinity=3).

  Joint ranges (radians; VIMA's IK limits): shoulder_pan [-3pi/2, -pi/2], shoulder_lift
  [-2.3562, 0]; the other four are +-17 rad in VIMA, here +-2pi. Joints are limited="false" in the
  physics (the IK keeps commands in range; no limit constraints are spent), the range is kept as
  data for the IK. This file needs <compiler angle="radian"/>, which it sets itself.

  Actuation: position actuators on the 6 joints; gravity compensation (gravcomp=1) on every arm
  body, so the gains only have to track motion. Gains kp 20000 (joints 1-3) / 10000 (4-6), joint
  armature 1.0 / 0.5 and damping 300 / 100 (joint damping is integrated implicitly by MuJoCo's
  Euler and implicitfast integrators). The wrists are this stiff because a held VIMA object has a
  1 kg m^2 inertia. Stable at dt 0.002-0.01 (omega * dt <= 0.6 at 1/240 s).

  Masses (kg): base 4.0, shoulder 3.7, upper_arm 8.393, forearm 2.275, wrist_1 1.219,
  wrist_2 1.219, wrist_3 0.1879 (published UR5 values), centres of mass from UR's published
  dynamics parameters; inertias are solid-cylinder approximations of each link.
-->
<mujoco model="ur5">
  <compiler angle="radian"/>

  <worldbody>
    <body name="base" pos="0 0 0">
      <inertial pos="0 0 0.025" mass="4.0" diaginertia="0.0044333 0.0044333 0.0072"/>
      <geom name="base_vis" type="capsule" fromto="0 0 0.01 0 0 0.07" size="0.06"
            contype="0" conaffinity="0" group="1" rgba="0.7 0.7 0.7 1"/>

      <body name="shoulder" pos="0 0 0" gravcomp="1">
        <joint name="shoulder_pan" type="hinge" axis="0 0 1" limited="false"
               range="-4.71238898 -1.57079633" armature="1.0" damping="300"/>
        <inertial pos="0 -0.00193 0.063549" mass="3.7" diaginertia="0.010267 0.010267 0.00666"/>
        <geom name="shoulder_vis" type="capsule" fromto="0 0 0.05 0 0 0.12" size="0.06"
              contype="0" conaffinity="0" group="1" rgba="0.3 0.5 0.8 1"/>

        <body name="upper_arm" pos="0 0 0.089159" quat="0.70710678 0.70710678 0 0" gravcomp="1">
          <joint name="shoulder_lift" type="hinge" axis="0 0 1" limited="false"
                 range="-2.3562 0" armature="1.0" damping="300"/>
          <inertial pos="-0.2125 0 0.11336" mass="8.393" diaginertia="0.015107 0.13389 0.13389"/>
          <geom name="upper_arm_vis" type="capsule" fromto="0 0 0.136 -0.425 0 0.136" size="0.05"
                contype="0" conaffinity="0" group="1" rgba="0.7 0.7 0.7 1"/>

          <body name="forearm" pos="-0.425 0 0" gravcomp="1">
            <joint name="elbow" type="hinge" axis="0 0 1" limited="false"
                   range="-6.28318531 6.28318531" armature="1.0" damping="300"/>
            <inertial pos="-0.24225 0 0.0265" mass="2.275" diaginertia="0.004095 0.031217 0.031217"/>
            <geom name="forearm_vis" type="capsule" fromto="0 0 0.016 -0.39225 0 0.016" size="0.04"
                  contype="0" conaffinity="0" group="1" rgba="0.7 0.7 0.7 1"/>

            <body name="wrist_1" pos="-0.39225 0 0" gravcomp="1">
              <joint name="wrist_1" type="hinge" axis="0 0 1" limited="false"
                     range="-6.28318531 6.28318531" armature="0.5" damping="100"/>
              <inertial pos="0 -0.01634 0.10735" mass="1.219"
                        diaginertia="0.0025599 0.0025599 0.0021942"/>
              <geom name="wrist_1_vis" type="capsule" fromto="0 0 0.06 0 0 0.14" size="0.04"
                    contype="0" conaffinity="0" group="1" rgba="0.3 0.5 0.8 1"/>

              <body name="wrist_2" pos="0 0 0.10915" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                <joint name="wrist_2" type="hinge" axis="0 0 1" limited="false"
                       range="-6.28318531 6.28318531" armature="0.5" damping="100"/>
                <inertial pos="0 0.01634 0.09285" mass="1.219"
                          diaginertia="0.0025599 0.0025599 0.0021942"/>
                <geom name="wrist_2_vis" type="capsule" fromto="0 0 0.04 0 0 0.11" size="0.04"
                      contype="0" conaffinity="0" group="1" rgba="0.3 0.5 0.8 1"/>

                <body name="wrist_3" pos="0 0 0.09465" quat="0.70710678 -0.70710678 0 0"
                      gravcomp="1">
                  <joint name="wrist_3" type="hinge" axis="0 0 1" limited="false"
                         range="-6.28318531 6.28318531" armature="0.5" damping="100"/>
                  <inertial pos="0 0 0.081141" mass="0.1879"
                            diaginertia="8.4696e-05 8.4696e-05 0.00013212"/>
                  <geom name="wrist_3_vis" type="capsule" fromto="0 0 0.05 0 0 0.075" size="0.0375"
                        contype="0" conaffinity="0" group="1" rgba="0.7 0.7 0.7 1"/>
                  <site name="tool0" pos="0 0 0.0823" size="0.005" group="4"/>
                  <site name="tool_tip" pos="0 0 0.2023" quat="0 0.70710678 -0.70710678 0"
                        size="0.005" group="4"/>

                  <!-- End-effector frames: origin at the flange, axes as tool_tip (tool = -z). -->
                  <body name="suction" pos="0 0 0.0823" quat="0 0.70710678 -0.70710678 0"
                        gravcomp="1">
                    <inertial pos="0 0 -0.05" mass="0.1" diaginertia="1e-4 1e-4 2e-5"/>
                    <geom name="suction_base_vis" type="capsule" fromto="0 0 -0.01 0 0 -0.06"
                          size="0.02" contype="0" conaffinity="0" group="1" rgba="0.2 0.2 0.2 1"/>
                    <geom name="suction_cup_vis" type="capsule" fromto="0 0 -0.06 0 0 -0.1"
                          size="0.006" contype="0" conaffinity="0" group="1" rgba="0.2 0.2 0.2 1"/>
                    <geom name="suction_tip" type="sphere" pos="0 0 -0.113" size="0.012"
                          contype="2" conaffinity="2" condim="3" rgba="0.9 0.3 0.2 1"/>
                  </body>

                  <body name="spatula" pos="0 0 0.0823" quat="0 0.70710678 -0.70710678 0"
                        gravcomp="1">
                    <inertial pos="0 0 -0.06" mass="0.1" diaginertia="1e-4 1e-4 2e-5"/>
                    <geom name="spatula_mount_vis" type="box" pos="0 0 -0.005"
                          size="0.015 0.015 0.005" contype="0" conaffinity="0" group="1"
                          rgba="0.2 0.2 0.2 1"/>
                    <geom name="spatula_blade" type="box" pos="0 0 -0.065"
                          size="0.0025 0.025 0.055" contype="2" conaffinity="2" condim="3"
                          rgba="0.9 0.6 0.2 1"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="shoulder_pan" joint="shoulder_pan" kp="20000"/>
    <position name="shoulder_lift" joint="shoulder_lift" kp="20000"/>
    <position name="elbow" joint="elbow" kp="20000"/>
    <position name="wrist_1" joint="wrist_1" kp="10000"/>
    <position name="wrist_2" joint="wrist_2" kp="10000"/>
    <position name="wrist_3" joint="wrist_3" kp="10000"/>
  </actuator>
</mujoco>
