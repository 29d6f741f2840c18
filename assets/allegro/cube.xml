<!-- Six-coloured cube for saft-warp's ReposeCube, written by assets/allegro/make_allegro.py: do not edit
     by hand. Edge 60 mm, mass 86.4 g; the pink face is the cube's local +z face. -->
<mujoco model="cube">
  <compiler angle="radian" autolimits="true" />
  <default>
    <joint armature="0.002" frictionloss="0.01" actuatorfrcrange="-0.5 0.5" />
    <geom friction="1 0.005 0.0001" condim="3" />
    <default class="visual">
      <geom contype="0" conaffinity="0" group="2" />
    </default>
  </default>
  <worldbody>
    <body name="cube" pos="0 0 0">
      <freejoint name="cube_joint" />
      <inertial pos="0 0 0" mass="0.0864" diaginertia="5.184e-05 5.184e-05 5.184e-05" />
      <geom name="cube_collision" type="box" size="0.03 0.03 0.03" rgba="0.5 0.5 0.5 1" />
      <geom name="cube_face_pink" type="box" pos="0 0 0.0295" size="0.03 0.03 0.0005" rgba="1 0.4 0.7 1" class="visual" />
      <geom name="cube_face_blue" type="box" pos="0 0 -0.0295" size="0.03 0.03 0.0005" rgba="0.1 0.25 0.85 1" class="visual" />
      <geom name="cube_face_green" type="box" pos="0.0295 0 0" size="0.0005 0.03 0.029" rgba="0.15 0.65 0.2 1" class="visual" />
      <geom name="cube_face_yellow" type="box" pos="-0.0295 0 0" size="0.0005 0.03 0.029" rgba="0.95 0.85 0.1 1" class="visual" />
      <geom name="cube_face_orange" type="box" pos="0 0.0295 0" size="0.029 0.0005 0.029" rgba="1 0.5 0.05 1" class="visual" />
      <geom name="cube_face_white" type="box" pos="0 -0.0295 0" size="0.029 0.0005 0.029" rgba="0.97 0.97 0.97 1" class="visual" />
    </body>
  </worldbody>
</mujoco>
