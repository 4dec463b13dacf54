<!-- An acrobot: two 1 m, 1 kg capsule links on hinges about y; the shoulder is passive, a motor
     drives the elbow (6 N m at ctrl 1). qpos = 0 hangs straight down; upright is shoulder = +-pi,
     elbow = 0. No contacts: the links pass each other and the floor is drawn only. -->
<mujoco model="acrobot">
  <default>
    <joint damping="0.05"/>
    <geom type="capsule" mass="1" contype="0" conaffinity="0"/>
  </default>

  <option timestep="0.01" integrator="RK4"/>

  <visual>
    <global offwidth="960" offheight="720"/>
  </visual>

  <worldbody>
    <light name="light" pos="0 -2 6"/>
    <geom name="floor" size="3 3 .2" type="plane" rgba=".2 .3 .4 1"/>
    <camera name="fixed" pos="0 -7 2.5" zaxis="0 -1 0"/>
    <body name="upper_arm" pos="0 0 2.5">
      <joint name="shoulder" type="hinge" axis="0 1 0"/>
      <geom name="upper_arm" fromto="0 0 0 0 0 -1" size="0.05" rgba=".8 .6 .3 1"/>
      <body name="lower_arm" pos="0 0 -1">
        <joint name="elbow" type="hinge" axis="0 1 0"/>
        <geom name="lower_arm" fromto="0 0 0 0 0 -1" size="0.049" rgba=".3 .6 .8 1"/>
        <site name="tip" pos="0 0 -1" size="0.01"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="elbow" joint="elbow" gear="6" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
