<!-- VIMA-Bench tabletop (spec §1, §2): ground plane, visual table, observation cameras, light.
     vimajax/scene.py loads this with MjSpec, attaches mjcf/ur5e.xml at the world origin and adds
     the object slots. Geom groups: 0 plane/table, 1 objects, 3 collision-only, 4 robot (hidden).
     Contact bits: 1 objects, 2 ground, 4 end effector (see docs/design.md). -->
<mujoco model="vima_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <!-- 1/240 s and g = 9.8 as VIMA-Bench (PyBullet). Newton with few iterations: see design.md.
       Elliptic (isotropic) friction cones: pyramidal ones pulled a block pushed at 16 deg to the
       world axes 1.8-2.9 cm off the line. Cost on the CPU (design.md 5b): MJX-Warp 8 slots, push
       loop 346 -> 336 env-steps/s, pick-place loop 321 -> 298; MJX-JAX resting 8-object scene
       295 -> 211 (a dense-Jacobian MJX-Warp world, under 5 slots, is 2-4x slower). -->
  <option timestep="0.0041666667" gravity="0 0 -9.8" integrator="implicitfast" cone="elliptic"
          solver="Newton" iterations="8" ls_iterations="8">
    <flag warmstart="enable"/>
  </option>
  <size memory="8M"/>
  <visual>
    <!-- One straight-down directional light (diffuse + ambient = 1) so that horizontal surfaces
         render at exactly their RGBA (plane 239, table 47) from both cameras; no headlight. -->
    <headlight active="0" ambient="0 0 0" diffuse="0 0 0" specular="0 0 0"/>
    <quality shadowsize="0" offsamples="0"/>
    <map znear="0.01" zfar="50"/>
    <global offwidth="256" offheight="128"/>
    <rgba haze="0 0 0 0"/>
  </visual>
  <statistic center="0.5 0 0" extent="1.0"/>
  <asset>
    <material name="plane" rgba="0.93725 0.93725 0.93725 1" specular="0" shininess="0" reflectance="0"/>
    <material name="table" rgba="0.18431 0.18431 0.18431 1" specular="0" shininess="0" reflectance="0"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0.5 0 3" dir="0 0 -1" castshadow="false"
           diffuse="0.55 0.55 0.55" ambient="0.45 0.45 0.45" specular="0 0 0"/>
    <!-- Ground: top face at z = -0.001 (spec 1.1), friction 1.0. -->
    <geom name="plane" type="plane" size="100 100 0.1" pos="0 0 -0.001" material="plane"
          contype="2" conaffinity="5" condim="3" friction="1 0.005 0.0001" group="0"/>
    <!-- Table top: visual only, 0.501 x 0.999 m at (0.5, 0, 0); a hair above the plane. -->
    <geom name="table" type="box" size="0.2505 0.4995 0.0001" pos="0.5 0 -0.0009" material="table"
          contype="0" conaffinity="0" group="0"/>
    <!-- Near-orthographic VIMA cameras as orthographic MuJoCo cameras (spec 2.2):
         fovy = vertical extent in metres, 128 x 256. -->
    <camera name="top" mode="fixed" projection="orthographic" fovy="0.51000" resolution="256 128"
            pos="0.5 0 2" xyaxes="0 1 0 -1 0 0"/>
    <camera name="front" mode="fixed" projection="orthographic" fovy="0.50912" resolution="256 128"
            pos="1.8242136 0 1.4142136" xyaxes="0 1 0 -0.70710678 0 0.70710678"/>
  </worldbody>
</mujoco>
