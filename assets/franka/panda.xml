<!-- Franka Emika Panda arm for saft-warp, written by assets/franka/make_franka.py: do not edit by hand.
     Kinematics: Franka's published modified-DH table and joint limits. Masses and inertias are
     approximations (total 18.43 kg). End effector (TCP): 0.1034 m along
     panda_hand's z axis. -->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true" />
  <default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="2" />
    </default>
  </default>
  <worldbody>
    <body name="panda_link0" pos="0 0 0">
      <inertial pos="-0.02 0 0.125" mass="2.9" fullinertia="0.02537068101 0.02659481832 0.009380387316 0 -0.004590514935 0" />
      <geom name="panda_link0_visual0" type="capsule" fromto="-0.04 0 0.05 0 0 0.2" size="0.075" rgba="0.95 0.95 0.95 1" class="visual" />
      <body name="panda_link1" pos="0 0 0.333" quat="1 0 0 0">
        <joint name="panda_joint1" type="hinge" axis="0 0 1" range="-2.8973 2.8973" armature="0.1" />
        <inertial pos="0 0 -0.095" mass="2.7" fullinertia="0.025891875 0.025891875 0.00570375 0 0 0" />
        <geom name="panda_link1_visual0" type="capsule" fromto="0 0 -0.19 0 0 0" size="0.065" rgba="0.95 0.95 0.95 1" class="visual" />
        <body name="panda_link2" pos="0 0 0" quat="0.7071067812 -0.7071067812 0 0">
          <joint name="panda_joint2" type="hinge" axis="0 0 1" range="-1.7628 1.7628" armature="0.1" />
          <inertial pos="0 -0.095 0" mass="2.7" fullinertia="0.025891875 0.00570375 0.025891875 0 0 0" />
          <geom name="panda_link2_visual0" type="capsule" fromto="0 0 0 0 -0.19 0" size="0.065" rgba="0.95 0.95 0.95 1" class="visual" />
          <body name="panda_link3" pos="0 -0.316 0" quat="0.7071067812 0.7071067812 0 0">
            <joint name="panda_joint3" type="hinge" axis="0 0 1" range="-2.8973 2.8973" armature="0.1" />
            <inertial pos="0.01584254859 0 -0.04003598405" mass="2.4" fullinertia="0.01282249999 0.01593785083 0.007170348208 0 -0.001522252854 0" />
            <geom name="panda_link3_visual0" type="capsule" fromto="0 0 -0.13 0 0 0" size="0.06" rgba="0.95 0.95 0.95 1" class="visual" />
            <geom name="panda_link3_visual1" type="capsule" fromto="0 0 0 0.0825 0 0" size="0.055" rgba="0.95 0.95 0.95 1" class="visual" />
            <body name="panda_link4" pos="0.0825 0 0" quat="0.7071067812 0.7071067812 0 0">
              <joint name="panda_joint4" type="hinge" axis="0 0 1" range="-3.0718 -0.0698" armature="0.1" />
              <inertial pos="-0.06409009546 0.03322195704 0" mass="2.4" fullinertia="0.01061825981 0.007136771927 0.01412503173 0.001467871338 0 0" />
              <geom name="panda_link4_visual0" type="capsule" fromto="0 0 0 -0.0825 0 0" size="0.055" rgba="0.95 0.95 0.95 1" class="visual" />
              <geom name="panda_link4_visual1" type="capsule" fromto="-0.0825 0 0 -0.0825 0.12 0" size="0.055" rgba="0.95 0.95 0.95 1" class="visual" />
              <body name="panda_link5" pos="-0.0825 0.384 0" quat="0.7071067812 -0.7071067812 0 0">
                <joint name="panda_joint5" type="hinge" axis="0 0 1" range="-2.8973 2.8973" armature="0.1" />
                <inertial pos="0 0 -0.125" mass="2.6" fullinertia="0.03004625 0.03004625 0.0039325 0 0 0" />
                <geom name="panda_link5_visual0" type="capsule" fromto="0 0 -0.25 0 0 0" size="0.055" rgba="0.95 0.95 0.95 1" class="visual" />
                <body name="panda_link6" pos="0 0 0" quat="0.7071067812 0.7071067812 0 0">
                  <joint name="panda_joint6" type="hinge" axis="0 0 1" range="-0.0175 3.7525" armature="0.1" />
                  <inertial pos="0.044 0 0" mass="1.5" fullinertia="0.001875 0.0053555 0.0053555 0 0 0" />
                  <geom name="panda_link6_visual0" type="capsule" fromto="0 0 0 0.088 0 0" size="0.05" rgba="0.95 0.95 0.95 1" class="visual" />
                  <body name="panda_link7" pos="0.088 0 0" quat="0.7071067812 0.7071067812 0 0">
                    <joint name="panda_joint7" type="hinge" axis="0 0 1" range="-2.8973 2.8973" armature="0.1" />
                    <inertial pos="0 0 0.025" mass="0.5" fullinertia="0.001919791667 0.001919791667 0.00050625 0 0 0" />
                    <geom name="panda_link7_visual0" type="capsule" fromto="0 0 -0.03 0 0 0.08" size="0.045" rgba="0.3 0.3 0.3 1" class="visual" />
                    <body name="panda_hand" pos="0 0 0.107" quat="0.9238795325 0 0 -0.3826834324">
                      <inertial pos="0 0 0.03263157895" mass="0.73" fullinertia="0.002647598107 0.000515229686 0.002549877193 0 0 0" />
                      <geom name="panda_hand_visual0" type="box" pos="0 0 0.03" size="0.03 0.1 0.03" rgba="0.3 0.3 0.3 1" class="visual" />
                      <geom name="panda_hand_visual1" type="box" pos="0 0.03 0.08" size="0.01 0.01 0.025" rgba="0.3 0.3 0.3 1" class="visual" />
                      <geom name="panda_hand_visual2" type="box" pos="0 -0.03 0.08" size="0.01 0.01 0.025" rgba="0.3 0.3 0.3 1" class="visual" />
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
</mujoco>
