<!-- Pendulum swing-up: a point mass 1 at length 1 on a hinge, gravity 1, no damping.
     theta = 0 hangs straight down; the planning model is theta'' = u - sin(theta). -->
<mujoco model="pendulum">
  <compiler angle="radian" autolimits="true"/>
  <!-- RK4 at 2 ms: the open-loop replay agrees with the ODE to ~1e-10. -->
  <option timestep="0.002" gravity="0 0 -1" integrator="RK4"/>
  <default>
    <joint damping="0" armature="0" frictionloss="0"/>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light name="light" pos="0 0 3"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -1.5" rgba=".3 .3 .35 1"/>
    <body name="pole" pos="0 0 0">
      <joint name="hinge" type="hinge" axis="0 1 0"/>
      <!-- all of the mass at the tip: inertia about the hinge is m l^2 = 1 -->
      <inertial pos="0 0 -1" mass="1" diaginertia="1e-12 1e-12 1e-12"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0 0 -1" size="0.02" mass="0" rgba=".8 .8 .8 1"/>
      <geom name="bob" type="sphere" pos="0 0 -1" size="0.08" mass="0" rgba=".9 .3 .2 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="torque" joint="hinge" gear="1" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
