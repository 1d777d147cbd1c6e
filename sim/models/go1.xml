<!--
  gaitd's own Unitree Go1 model, written from the project's reference facts (section 1).
  Kinematics, joint ranges and axes: Unitree's published values (identical in every source).
  Masses: the MuJoCo Menagerie column of the facts: trunk 5.204, hip 0.68, thigh 1.009,
  calf 0.196 (foot included) = 12.744 kg in total.
  Trunk centre of mass and principal inertia: the facts' values. Leg-link centres of mass and
  inertias are this project's estimates from primitive solids (motor cylinder + rod + foot mass).
  Collision: primitive geoms only; robot geoms collide with the floor and not with each other.
  No actuators: gaitd-sim applies motor torques itself through qfrc_applied.
-->
<mujoco model="gaitd_go1">
  <compiler angle="radian" autolimits="true"/>
  <!-- The timestep is replaced at load time by control_dt / substeps. Elliptic cones with a
       high impratio keep soft-contact foot creep small. -->
  <option timestep="0.00075757575" cone="elliptic" impratio="100"/>

  <default>
    <joint damping="1" armature="0.01" frictionloss="0.2"/>
    <geom contype="1" conaffinity="0" condim="3" friction="0.8 0.02 0.01" rgba="0.25 0.25 0.3 1"/>
    <default class="hip">
      <joint axis="1 0 0" range="-0.863 0.863"/>
    </default>
    <default class="thigh">
      <joint axis="0 1 0" range="-0.686 4.501"/>
    </default>
    <default class="calf">
      <joint axis="0 1 0" range="-2.818 -0.888"/>
    </default>
    <default class="foot">
      <geom type="sphere" size="0.02" pos="0 0 -0.213" rgba="0.1 0.1 0.1 1"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" contype="1" conaffinity="1"
          friction="0.8 0.02 0.01" rgba="0.6 0.65 0.7 1"/>

    <body name="trunk" pos="0 0 0.3">
      <freejoint name="root"/>
      <inertial pos="0.0223 0.002 -0.0005" mass="5.204" diaginertia="0.0168 0.0630 0.0717"/>
      <geom name="trunk" type="box" size="0.188 0.047 0.057"/>
      <site name="imu" pos="0 0 0" size="0.01"/>

      <body name="FR_hip" pos="0.1881 -0.04675 0">
        <joint name="FR_hip_joint" class="hip"/>
        <inertial pos="0 -0.04 0" mass="0.68" diaginertia="0.00072 0.00072 0.00072"/>
        <geom name="FR_hip" type="cylinder" size="0.046 0.02" pos="0 -0.08 0" zaxis="0 1 0"/>
        <body name="FR_thigh" pos="0 -0.08 0">
          <joint name="FR_thigh_joint" class="thigh"/>
          <inertial pos="0 0 -0.0432" mass="1.009" diaginertia="0.0048 0.0049 0.0006"/>
          <geom name="FR_thigh" type="capsule" fromto="0 0 0 0 0 -0.213" size="0.02"/>
          <body name="FR_calf" pos="0 0 -0.213">
            <joint name="FR_calf_joint" class="calf"/>
            <inertial pos="0 0 -0.139" mass="0.196" diaginertia="0.0010 0.0010 0.00003"/>
            <geom name="FR_calf" type="capsule" fromto="0 0 0 0 0 -0.19" size="0.013"/>
            <geom name="FR" class="foot"/>
          </body>
        </body>
      </body>

      <body name="FL_hip" pos="0.1881 0.04675 0">
        <joint name="FL_hip_joint" class="hip"/>
        <inertial pos="0 0.04 0" mass="0.68" diaginertia="0.00072 0.00072 0.00072"/>
        <geom name="FL_hip" type="cylinder" size="0.046 0.02" pos="0 0.08 0" zaxis="0 1 0"/>
        <body name="FL_thigh" pos="0 0.08 0">
          <joint name="FL_thigh_joint" class="thigh"/>
          <inertial pos="0 0 -0.0432" mass="1.009" diaginertia="0.0048 0.0049 0.0006"/>
          <geom name="FL_thigh" type="capsule" fromto="0 0 0 0 0 -0.213" size="0.02"/>
          <body name="FL_calf" pos="0 0 -0.213">
            <joint name="FL_calf_joint" class="calf"/>
            <inertial pos="0 0 -0.139" mass="0.196" diaginertia="0.0010 0.0010 0.00003"/>
            <geom name="FL_calf" type="capsule" fromto="0 0 0 0 0 -0.19" size="0.013"/>
            <geom name="FL" class="foot"/>
          </body>
        </body>
      </body>

      <body name="RR_hip" pos="-0.1881 -0.04675 0">
        <joint name="RR_hip_joint" class="hip"/>
        <inertial pos="0 -0.04 0" mass="0.68" diaginertia="0.00072 0.00072 0.00072"/>
        <geom name="RR_hip" type="cylinder" size="0.046 0.02" pos="0 -0.08 0" zaxis="0 1 0"/>
        <body name="RR_thigh" pos="0 -0.08 0">
          <joint name="RR_thigh_joint" class="thigh"/>
          <inertial pos="0 0 -0.0432" mass="1.009" diaginertia="0.0048 0.0049 0.0006"/>
          <geom name="RR_thigh" type="capsule" fromto="0 0 0 0 0 -0.213" size="0.02"/>
          <body name="RR_calf" pos="0 0 -0.213">
            <joint name="RR_calf_joint" class="calf"/>
            <inertial pos="0 0 -0.139" mass="0.196" diaginertia="0.0010 0.0010 0.00003"/>
            <geom name="RR_calf" type="capsule" fromto="0 0 0 0 0 -0.19" size="0.013"/>
            <geom name="RR" class="foot"/>
          </body>
        </body>
      </body>

      <body name="RL_hip" pos="-0.1881 0.04675 0">
        <joint name="RL_hip_joint" class="hip"/>
        <inertial pos="0 0.04 0" mass="0.68" diaginertia="0.00072 0.00072 0.00072"/>
        <geom name="RL_hip" type="cylinder" size="0.046 0.02" pos="0 0.08 0" zaxis="0 1 0"/>
        <body name="RL_thigh" pos="0 0.08 0">
          <joint name="RL_thigh_joint" class="thigh"/>
          <inertial pos="0 0 -0.0432" mass="1.009" diaginertia="0.0048 0.0049 0.0006"/>
          <geom name="RL_thigh" type="capsule" fromto="0 0 0 0 0 -0.213" size="0.02"/>
          <body name="RL_calf" pos="0 0 -0.213">
            <joint name="RL_calf_joint" class="calf"/>
            <inertial pos="0 0 -0.139" mass="0.196" diaginertia="0.0010 0.0010 0.00003"/>
            <geom name="RL_calf" type="capsule" fromto="0 0 0 0 0 -0.19" size="0.013"/>
            <geom name="RL" class="foot"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
