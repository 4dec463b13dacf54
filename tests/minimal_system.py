"""A plugin that states only the System's required fields (the conformance tests run it).

A free hinge (a unit inertia about its axis, the centre of mass on the axis: no gravity torque):
theta'' = u, |u| <= 1, J = tf + int u^2 dt, to rest at theta = -1 or +1: two goals, two
experts. Everything else (25 knots, 2 substeps, the MuJoCo map, straight-line guesses, success
error, expert labels, validation tolerances) is derived.
"""

from optimal_control.system import OCP, Goal, Sampling, System

MJCF = """
<mujoco model="hinge">
  <option timestep="0.01" integrator="RK4"/>
  <worldbody>
    <body name="arm">
      <joint name="hinge" type="hinge" axis="0 1 0"/>
      <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
    </body>
  </worldbody>
  <actuator><motor joint="hinge" ctrlrange="-1 1" ctrllimited="true"/></actuator>
</mujoco>
"""


def dynamics(x, u):
    import casadi as ca

    return ca.vertcat(x[1], u[0])


def make_system() -> System:
    return System(
        name="hinge",
        mjcf=MJCF,
        state_names=("q", "qdot"),
        control_names=("tau",),
        angle_states=(0,),
        dynamics=dynamics,
        ocp=OCP(tf_bounds=(0.1, 10.0), u_lower=(-1.0,), u_upper=(1.0,), control_weights=(1.0,),
                goals=(Goal("q_f=-1", (-1.0, 0.0)), Goal("q_f=+1", (1.0, 0.0)))),
        sampling=Sampling(lower=(-0.5, -0.5), upper=(0.5, 0.5)),
        success_tolerance=0.05,
    )
