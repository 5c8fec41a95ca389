<!--
Franka Emika Panda arm with a parallel gripper, written for srsa_jax from the published kinematics
(Craig / modified DH: d1 0.333, d3 0.316, a4 0.0825, a5 -0.0825, d5 0.384, a7 0.088, flange 0.107),
joint limits, link masses and torque limits. Inertias are approximate (diagonal, from a capsule of
the link's size about an estimated centre of mass); the controller compensates gravity with
qfrc_bias, so small inertia errors only change the dynamics slightly.

Body frame i is joint i's DH frame: pos = (a_{i-1}, -sin(alpha_{i-1}) d_i, cos(alpha_{i-1}) d_i),
quat = RotX(alpha_{i-1}), joint axis local z. The hand sits on the flange rotated -45 deg about z.

Contacts: link capsules are visual only (contype = conaffinity = 0). Only the finger pads collide
(contype 2: they touch bodies whose conaffinity has bit 2, the plug); the scene builder sets the rest.
Fingers: two slide joints (0 to 0.04 m) each driven by a position actuator (kp 7500, kv 173 as Isaac
Lab's Factory gripper), with armature so the pair stays stable at the scene's timestep.
Arm: motor actuators (torque), ctrlrange +-87 N m for joints 1-4 and +-12 N m for 5-7.
The site "fingertip" is the fingertip centre, 0.1034 m from the hand frame along its z.
-->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="panda">
      <joint type="hinge" axis="0 0 1" armature="0.1" damping="1.0"/>
      <geom type="capsule" contype="0" conaffinity="0" group="1" density="0" rgba="0.95 0.95 0.95 1"/>
      <default class="panda_wrist">
        <joint armature="0.05" damping="0.5"/>
      </default>
      <default class="finger">
        <joint type="slide" range="0 0.04" armature="0.1" damping="2.0"/>
      </default>
      <default class="pad">
        <geom type="box" group="0" contype="2" conaffinity="0" condim="3" friction="2.0 0.005 0.0001"
              solimp="0.99 0.999 0.001" rgba="0.15 0.15 0.15 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="panda_base" childclass="panda">
      <geom name="link0_c" fromto="-0.04 0 0.05 -0.04 0 0.14" size="0.07" rgba="0.9 0.9 0.9 1"/>
      <body name="link1" pos="0 0 0.333">
        <inertial pos="0 -0.03 -0.07" mass="4.971" diaginertia="0.0230 0.0230 0.0090"/>
        <joint name="joint1" range="-2.8973 2.8973"/>
        <geom name="link1_c" fromto="0 0 -0.19 0 0 -0.05" size="0.06"/>
        <body name="link2" quat="0.70710678 -0.70710678 0 0">
          <inertial pos="0 -0.07 0.03" mass="0.647" diaginertia="0.0030 0.0010 0.0030"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom name="link2_c" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
          <body name="link3" pos="0 -0.316 0" quat="0.70710678 0.70710678 0 0">
            <inertial pos="0.04 0.02 -0.07" mass="3.229" diaginertia="0.0150 0.0150 0.0060"/>
            <joint name="joint3" range="-2.8973 2.8973"/>
            <geom name="link3_c" fromto="0 0 -0.14 0 0 -0.02" size="0.06"/>
            <body name="link4" pos="0.0825 0 0" quat="0.70710678 0.70710678 0 0">
              <inertial pos="-0.05 0.05 0.03" mass="3.588" diaginertia="0.0150 0.0150 0.0070"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom name="link4_c" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="0.70710678 -0.70710678 0 0">
                <inertial pos="0 0.04 -0.11" mass="1.226" diaginertia="0.0130 0.0120 0.0030"/>
                <joint name="joint5" class="panda_wrist" range="-2.8973 2.8973"/>
                <geom name="link5_c" fromto="0 0 -0.26 0 0 -0.02" size="0.05"/>
                <body name="link6" quat="0.70710678 0.70710678 0 0">
                  <inertial pos="0.06 -0.01 0.01" mass="1.667" diaginertia="0.0020 0.0040 0.0050"/>
                  <joint name="joint6" class="panda_wrist" range="-0.0175 3.7525"/>
                  <geom name="link6_c" fromto="0 0 -0.03 0.088 0 -0.03" size="0.05"/>
                  <body name="link7" pos="0.088 0 0" quat="0.70710678 0.70710678 0 0">
                    <inertial pos="0 0 0.08" mass="0.736" diaginertia="0.0010 0.0010 0.0010"/>
                    <joint name="joint7" class="panda_wrist" range="-2.8973 2.8973"/>
                    <geom name="link7_c" fromto="0 0 0.0 0 0 0.09" size="0.045"/>
                    <body name="hand" pos="0 0 0.107" quat="0.92387953 0 0 -0.38268343">
                      <inertial pos="0 0 0.03" mass="0.73" diaginertia="0.0010 0.0025 0.0017"/>
                      <geom name="hand_c" fromto="0 -0.08 0.03 0 0.08 0.03" size="0.025"/>
                      <site name="fingertip" pos="0 0 0.1034" size="0.004" rgba="1 0 0 1"
                            group="2"/>
                      <body name="left_finger" pos="0 0 0.0584">
                        <inertial pos="0 0.01 0.025" mass="0.015" diaginertia="2e-6 2e-6 1e-6"/>
                        <joint name="finger_left" class="finger" axis="0 1 0"/>
                        <geom name="left_finger_c" type="box" size="0.009 0.005 0.02"
                              pos="0 0.011 0.02"/>
                        <geom name="left_pad" class="pad" size="0.009 0.003 0.009"
                              pos="0 0.003 0.045"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584">
                        <inertial pos="0 -0.01 0.025" mass="0.015" diaginertia="2e-6 2e-6 1e-6"/>
                        <joint name="finger_right" class="finger" axis="0 -1 0"/>
                        <geom name="right_finger_c" type="box" size="0.009 0.005 0.02"
                              pos="0 -0.011 0.02"/>
                        <geom name="right_pad" class="pad" size="0.009 0.003 0.009"
                              pos="0 -0.003 0.045"/>
                      </body>
                    </body>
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
    <motor name="torque1" joint="joint1" ctrlrange="-87 87"/>
    <motor name="torque2" joint="joint2" ctrlrange="-87 87"/>
    <motor name="torque3" joint="joint3" ctrlrange="-87 87"/>
    <motor name="torque4" joint="joint4" ctrlrange="-87 87"/>
    <motor name="torque5" joint="joint5" ctrlrange="-12 12"/>
    <motor name="torque6" joint="joint6" ctrlrange="-12 12"/>
    <motor name="torque7" joint="joint7" ctrlrange="-12 12"/>
    <position name="grip_left" joint="finger_left" kp="7500" kv="173" ctrlrange="-0.01 0.04"
              forcerange="-70 70"/>
    <position name="grip_right" joint="finger_right" kp="7500" kv="173" ctrlrange="-0.01 0.04"
              forcerange="-70 70"/>
  </actuator>
</mujoco>
