<!-- Cart-pole swing-up: a cart on a frictionless horizontal slide, a uniform rod on an
     undamped hinge. Every mass and inertia is explicit (<inertial>), all geoms are visual only
     (contype=0, mass=0), armature/damping/friction are 0: the rigid-body dynamics are exactly
     the planning model in trajmoe_cartpole/cartpole.py (agreement in qacc ~1e-15).

     State (x, theta, xdot, thetadot) = (qpos, qvel). theta = 0 hangs straight down; positive
     theta swings the pole toward +x (hinge axis -y); upright is theta = +-pi.
     The track is |x| <= 2 m. It is enforced by the OCP state bounds, not by a joint limit:
     a limit is a constraint the smooth planning model does not have (and an open-loop test
     could run into it), so the slide is unlimited here and the rail is drawn only. -->
<mujoco model="cartpole">
  <compiler angle="radian" autolimits="true"/>
  <!-- RK4 at 2 ms, like the pendulum: the open-loop replay matches the ODE's RK4 to round-off -->
  <option timestep="0.002" gravity="0 0 -9.81" integrator="RK4"/>
  <default>
    <joint damping="0" armature="0" frictionloss="0" stiffness="0"/>
    <geom contype="0" conaffinity="0" mass="0"/>
  </default>
  <worldbody>
    <light name="light" pos="0 -3 4" dir="0 3 -4"/>
    <camera name="side" pos="0 -5 0.5" xyaxes="1 0 0 0 0 1"/>
    <geom name="floor" type="plane" size="4 2 0.1" pos="0 0 -1.3" rgba=".3 .3 .35 1"/>
    <geom name="rail" type="box" size="2 0.01 0.01" pos="0 0 -0.06" rgba=".5 .5 .5 1"/>
    <body name="cart" pos="0 0 0">
      <joint name="slider" type="slide" axis="1 0 0"/>
      <!-- cart mass M = 1 kg (its rotational inertia never enters: the cart only translates) -->
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
      <geom name="cart" type="box" size="0.2 0.1 0.05" rgba=".2 .4 .8 1"/>
      <body name="pole" pos="0 0 0">
        <joint name="hinge" type="hinge" axis="0 -1 0"/>
        <!-- uniform rod: m = 0.3 kg, length 1 m, centre of mass 0.5 m below the hinge,
             inertia about its centre m L^2 / 12 = 0.025 kg m^2 (about x and y; ~0 along it) -->
        <inertial pos="0 0 -0.5" mass="0.3" diaginertia="0.025 0.025 1e-6"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 -1" size="0.02" rgba=".8 .8 .8 1"/>
        <geom name="tip" type="sphere" pos="0 0 -1" size="0.04" rgba=".9 .3 .2 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <!-- horizontal force on the cart; ctrlrange = the OCP's control bounds -->
    <motor name="force" joint="slider" gear="1" ctrlrange="-20 20"/>
  </actuator>
</mujoco>
