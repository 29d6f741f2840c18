<!-- Allegro-like hand for saft-warp, written by assets/allegro/make_allegro.py: do not edit by hand.
     Palm frame: origin at the palm surface's centre, +z the palm normal (palm up), +x to the
     fingertips, thumb on -y. 16 hinges; total mass 1.08 kg; drives are set by the task. -->
<mujoco model="allegro_hand">
  <compiler angle="radian" autolimits="true" />
  <default>
    <joint armature="0.002" frictionloss="0.01" actuatorfrcrange="-0.5 0.5" />
    <geom friction="1 0.005 0.0001" condim="3" />
    <default class="visual">
      <geom contype="0" conaffinity="0" group="2" />
    </default>
  </default>
  <worldbody>
    <body name="palm" pos="0 0 0" quat="1 0 0 0">
      <inertial pos="-0.0475 0 -0.02" mass="0.5405" fullinertia="0.000647203708 0.000478567708 0.000981638083 0 0 0" />
      <geom name="palm_geom0" type="box" pos="-0.0475 0 -0.02" size="0.0475 0.0565 0.02" rgba="0.18 0.18 0.2 1" />
      <body name="index_knuckle" pos="0 -0.0435 -0.012" quat="0.99904749 0 0 -0.0436361401">
        <inertial pos="0.0082 0 0" mass="0.0119" fullinertia="7.72178e-07 1.519167e-06 1.519167e-06 0 0 0" />
        <joint name="index_joint_0" type="hinge" axis="0 0 1" range="-0.47 0.47" />
        <geom name="index_knuckle_geom0" type="capsule" fromto="0 0 0 0.0164 0 0" size="0.012" rgba="0.18 0.18 0.2 1" />
        <body name="index_proximal" pos="0.0164 0 0" quat="1 0 0 0">
          <inertial pos="0.027 0 0" mass="0.065" fullinertia="4.466057e-06 2.9286771e-05 2.9286771e-05 0 0 0" />
          <joint name="index_joint_1" type="hinge" axis="0 -1 0" range="-0.196 1.61" />
          <geom name="index_proximal_geom0" type="capsule" fromto="0 0 0 0.054 0 0" size="0.012" rgba="0.18 0.18 0.2 1" />
          <body name="index_middle" pos="0.054 0 0" quat="1 0 0 0">
            <inertial pos="0.0192 0 0" mass="0.0355" fullinertia="2.405647e-06 1.0236028e-05 1.0236028e-05 0 0 0" />
            <joint name="index_joint_2" type="hinge" axis="0 -1 0" range="-0.174 1.709" />
            <geom name="index_middle_geom0" type="capsule" fromto="0 0 0 0.0384 0 0" size="0.012" rgba="0.18 0.18 0.2 1" />
            <body name="index_distal" pos="0.0384 0 0" quat="1 0 0 0">
              <inertial pos="0.016 0 0" mass="0.0264" fullinertia="1.77408e-06 6.162347e-06 6.162347e-06 0 0 0" />
              <joint name="index_joint_3" type="hinge" axis="0 -1 0" range="-0.227 1.618" />
              <geom name="index_distal_geom0" type="capsule" fromto="0 0 0 0.032 0 0" size="0.012" rgba="0.85 0.85 0.85 1" />
            </body>
          </body>
        </body>
      </body>
      <body name="middle_knuckle" pos="0 0 -0.012" quat="1 0 0 0">
        <inertial pos="0.0082 0 0" mass="0.0119" fullinertia="7.72178e-07 1.519167e-06 1.519167e-06 0 0 0" />
        <joint name="middle_joint_0" type="hinge" axis="0 0 1" range="-0.47 0.47" />
        <geom name="middle_knuckle_geom0" type="capsule" fromto="0 0 0 0.0164 0 0" size="0.012" rgba="0.18 0.18 0.2 1" />
        <body name="middle_proximal" pos="0.0164 0 0" quat="1 0 0 0">
          <inertial pos="0.027 0 0" mass="0.065" fullinertia="4.466057e-06 2.9286771e-05 2.9286771e-05 0 0 0" />
          <joint name="middle_joint_1" type="hinge" axis="0 -1 0" range="-0.196 1.61" />
          <geom name="middle_proximal_geom0" type="capsule" fromto="0 0 0 0.054 0 0" size="0.012" rgba="0.18 0.18 0.2 1" />
          <body name="middle_middle" pos="0.054 0 0" quat="1 0 0 0">
            <inertial pos="0.0192 0 0" mass="0.0355" fullinertia="2.405647e-06 1.0236028e-05 1.0236028e-05 0 0 0" />
            <joint name="middle_joint_2" type="hinge" axis="0 -1 0" range="-0.174 1.709" />
            <geom name="middle_middle_geom0" type="capsule" fromto="0 0 0 0.0384 0 0" size="0.012" rgba="0.18 0.18 0.2 1" />
            <body name="middle_distal" pos="0.0384 0 0" quat="1 0 0 0">
              <inertial pos="0.016 0 0" mass="0.0264" fullinertia="1.77408e-06 6.162347e-06 6.162347e-06 0 0 0" />
              <joint name="middle_joint_3" type="hinge" axis="0 -1 0" range="-0.227 1.618" />
              <geom name="middle_distal_geom0" type="capsule" fromto="0 0 0 0.032 0 0" size="0.012" rgba="0.85 0.85 0.85 1" />
            </body>
          </body>
        </body>
      </body>
      <body name="ring_knuckle" pos="0 0.0435 -0.012" quat="0.99904749 0 0 0.0436361401">
        <inertial pos="0.0082 0 0" mass="0.0119" fullinertia="7.72178e-07 1.519167e-06 1.519167e-06 0 0 0" />
        <joint name="ring_joint_0" type="hinge" axis="0 0 1" range="-0.47 0.47" />
        <geom name="ring_knuckle_geom0" type="capsule" fromto="0 0 0 0.0164 0 0" size="0.012" rgba="0.18 0.18 0.2 1" />
        <body name="ring_proximal" pos="0.0164 0 0" quat="1 0 0 0">
          <inertial pos="0.027 0 0" mass="0.065" fullinertia="4.466057e-06 2.9286771e-05 2.9286771e-05 0 0 0" />
          <joint name="ring_joint_1" type="hinge" axis="0 -1 0" range="-0.196 1.61" />
          <geom name="ring_proximal_geom0" type="capsule" fromto="0 0 0 0.054 0 0" size="0.012" rgba="0.18 0.18 0.2 1" />
          <body name="ring_middle" pos="0.054 0 0" quat="1 0 0 0">
            <inertial pos="0.0192 0 0" mass="0.0355" fullinertia="2.405647e-06 1.0236028e-05 1.0236028e-05 0 0 0" />
            <joint name="ring_joint_2" type="hinge" axis="0 -1 0" range="-0.174 1.709" />
            <geom name="ring_middle_geom0" type="capsule" fromto="0 0 0 0.0384 0 0" size="0.012" rgba="0.18 0.18 0.2 1" />
            <body name="ring_distal" pos="0.0384 0 0" quat="1 0 0 0">
              <inertial pos="0.016 0 0" mass="0.0264" fullinertia="1.77408e-06 6.162347e-06 6.162347e-06 0 0 0" />
              <joint name="ring_joint_3" type="hinge" axis="0 -1 0" range="-0.227 1.618" />
              <geom name="ring_distal_geom0" type="capsule" fromto="0 0 0 0.032 0 0" size="0.012" rgba="0.85 0.85 0.85 1" />
            </body>
          </body>
        </body>
      </body>
      <body name="thumb_base" pos="-0.06 -0.052 -0.022" quat="1 0 0 0">
        <inertial pos="0 -0.0175 0" mass="0.0176" fullinertia="4.5465e-06 1.187689e-06 4.5465e-06 0 0 0" />
        <joint name="thumb_joint_0" type="hinge" axis="-1 0 0" range="0.263 1.396" />
        <geom name="thumb_base_geom0" type="capsule" fromto="0 0 0 0 -0.035 0" size="0.012" rgba="0.18 0.18 0.2 1" />
        <body name="thumb_swing" pos="0 -0.035 0" quat="1 0 0 0">
          <inertial pos="0 -0.00885 0" mass="0.0119" fullinertia="1.606134e-06 7.75442e-07 1.606134e-06 0 0 0" />
          <joint name="thumb_joint_1" type="hinge" axis="0 0 1" range="0.105 1.163" />
          <geom name="thumb_swing_geom0" type="capsule" fromto="0 0 0 0 -0.0177 0" size="0.012" rgba="0.18 0.18 0.2 1" />
          <body name="thumb_proximal" pos="0 -0.0177 0" quat="1 0 0 0">
            <inertial pos="0 -0.0257 0" mass="0.038" fullinertia="1.5987646e-05 2.606101e-06 1.5987646e-05 0 0 0" />
            <joint name="thumb_joint_2" type="hinge" axis="-1 0 0" range="-0.189 1.644" />
            <geom name="thumb_proximal_geom0" type="capsule" fromto="0 0 0 0 -0.0514 0" size="0.012" rgba="0.18 0.18 0.2 1" />
            <body name="thumb_distal" pos="0 -0.0514 0" quat="1 0 0 0">
              <inertial pos="0 -0.021 0" mass="0.0556" fullinertia="1.791432e-05 3.782334e-06 1.791432e-05 0 0 0" />
              <joint name="thumb_joint_3" type="hinge" axis="-1 0 0" range="-0.162 1.719" />
              <geom name="thumb_distal_geom0" type="capsule" fromto="0 0 0 0 -0.042 0" size="0.012" rgba="0.85 0.85 0.85 1" />
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
