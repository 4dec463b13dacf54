<!-- Planar vehicle: state (x, y, theta, v) with theta measured from +y, x' = v sin(theta),
     y' = v cos(theta), theta' = u_theta * v, v' = u_v.
     A rigid body on slides x, y and a yaw hinge (axis -z, so yaw = theta). Its actuators:
       drive   - a force along the body's forward axis (gear = mass, so ctrl is the acceleration u_v)
       steer   - a yaw-rate servo; ctrl is the commanded yaw rate u_theta * v (curvature steering)
       tyres   - a stiff lateral damper at the axle: no side slip, enforced physically
     The servo and the damper act through velocities, which the implicit integrator treats
     implicitly, so they can be stiff at a 2 ms step. -->
<mujoco model="vehicle">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 0" integrator="implicit"/>
  <default>
    <joint damping="0" armature="0" frictionloss="0"/>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light name="light" pos="0 0 20" directional="true"/>
    <geom name="ground" type="plane" size="15 15 0.1" pos="0 0 -0.3" rgba=".35 .4 .35 1"/>
    <site name="origin" type="cylinder" size="0.5 0.01" pos="0 0 -0.29" rgba=".9 .8 .1 1"/>
    <body name="car" pos="0 0 0">
      <joint name="slide_x" type="slide" axis="1 0 0"/>
      <joint name="slide_y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 -1"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.02 0.02 0.02"/>
      <geom name="chassis" type="box" size="0.25 0.45 0.1" mass="0" rgba=".2 .4 .8 1"/>
      <geom name="nose" type="box" size="0.15 0.05 0.05" pos="0 0.45 0.1" mass="0" rgba=".9 .9 .2 1"/>
      <site name="axle" pos="0 0 0"/>
    </body>
  </worldbody>
  <actuator>
    <!-- gear = mass (1): a force along the body's +y, i.e. forward -->
    <motor name="drive" site="axle" gear="0 1 0 0 0 0" ctrlrange="-5 5"/>
    <!-- |u_theta * v| <= 1 * 5 (the OCP bounds |v| <= 5) -->
    <velocity name="steer" joint="yaw" kv="200" ctrlrange="-5 5"/>
    <!-- lateral velocity damper: force = -kv * (sideways speed); ctrl unused (held at 0) -->
    <general name="tyres" site="axle" gear="1 0 0 0 0 0" gaintype="fixed" gainprm="0"
             biastype="affine" biasprm="0 0 -20000" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
