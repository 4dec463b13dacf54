<!-- Quadrotor among three vertical cylinders (optimal_control/systems/quadrotor.py).
     A 0.5 kg rigid body on a free joint, "+" layout: rotor 1 on +x, 2 on +y, 3 on -x, 4 on -y,
     0.17 m from the centre. Each rotor is a motor at its site: a thrust along the body z axis
     (ctrl = thrust in N, 0 .. 3.5, thrust/weight 2.9) and a drag moment about it of
     +-0.016 m times the thrust (rotors 1 and 3 spin one way, 2 and 4 the other).
     Inertia diag(2.5e-3, 2.5e-3, 4.5e-3) kg m^2, set explicitly (the geoms carry no mass).
     Collisions: only the vehicle's geoms (contype 2) against the obstacles (conaffinity 2);
     a tracked rollout fails on any such contact. The floor is visual only.
     RK4: the open loop then follows the planning model to ~1e-9 (Euler: 1e-2 within 0.1 s at
     the body rates a random thrust sequence reaches). -->
<mujoco model="quadrotor">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 -9.81" integrator="RK4"/>
  <default>
    <geom contype="0" conaffinity="0" mass="0"/>
    <default class="vehicle">
      <geom contype="2" conaffinity="0" rgba=".2 .3 .8 1"/>
    </default>
    <default class="obstacle">
      <geom type="cylinder" contype="0" conaffinity="2" rgba=".8 .35 .2 1"/>
    </default>
  </default>
  <worldbody>
    <light name="light" pos="0 -2 8" directional="true"/>
    <geom name="floor" type="plane" size="6 8 0.1" pos="0 -2.5 0" rgba=".35 .4 .35 1"/>
    <site name="goal" type="sphere" size="0.08" pos="0 0 1.5" rgba=".9 .8 .1 1"/>
    <!-- obstacle_<k>: radius 0.3 m, from the floor to 3 m (the OCP keeps z <= 2.6: no way over) -->
    <geom name="obstacle_left" class="obstacle" size="0.3 1.5" pos="-1 -3.2 1.5"/>
    <geom name="obstacle_right" class="obstacle" size="0.3 1.5" pos="1 -3.2 1.5"/>
    <geom name="obstacle_back" class="obstacle" size="0.3 1.5" pos="0 -1.5 1.5"/>
    <body name="quadrotor" pos="0 0 1.5">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="2.5e-3 2.5e-3 4.5e-3"/>
      <geom name="core" class="vehicle" type="box" size="0.05 0.05 0.025"/>
      <geom name="arm_x" class="vehicle" type="box" size="0.17 0.01 0.01"/>
      <geom name="arm_y" class="vehicle" type="box" size="0.01 0.17 0.01"/>
      <geom name="rotor_1" class="vehicle" type="cylinder" size="0.05 0.005" pos="0.17 0 0.015" rgba=".9 .2 .2 1"/>
      <geom name="rotor_2" class="vehicle" type="cylinder" size="0.05 0.005" pos="0 0.17 0.015"/>
      <geom name="rotor_3" class="vehicle" type="cylinder" size="0.05 0.005" pos="-0.17 0 0.015"/>
      <geom name="rotor_4" class="vehicle" type="cylinder" size="0.05 0.005" pos="0 -0.17 0.015"/>
      <site name="thrust_1" pos="0.17 0 0"/>
      <site name="thrust_2" pos="0 0.17 0"/>
      <site name="thrust_3" pos="-0.17 0 0"/>
      <site name="thrust_4" pos="0 -0.17 0"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="rotor_1" site="thrust_1" gear="0 0 1 0 0 0.016" ctrlrange="0 3.5"/>
    <motor name="rotor_2" site="thrust_2" gear="0 0 1 0 0 -0.016" ctrlrange="0 3.5"/>
    <motor name="rotor_3" site="thrust_3" gear="0 0 1 0 0 0.016" ctrlrange="0 3.5"/>
    <motor name="rotor_4" site="thrust_4" gear="0 0 1 0 0 -0.016" ctrlrange="0 3.5"/>
  </actuator>
</mujoco>
