"""The hand-written planning models the pendulum and the cart-pole used before their dynamics
were derived from the MJCF: kept as references (the derived models must equal them)."""

# the cart-pole's physical constants; they must equal cartpole.xml (test_example_plugin checks)
CART_MASS = 1.0  # M, kg
POLE_MASS = 0.3  # m, kg (uniform rod, length 1 m)
POLE_COM = 0.5  # l, m: hinge to the rod's centre of mass
POLE_INERTIA = POLE_MASS * 1.0**2 / 12.0  # I, kg m^2: about the centre of mass, m L^2 / 12
GRAVITY = 9.81  # g, m/s^2


def pendulum_dynamics(x, u):
    """theta'' = u - sin(theta): a unit point mass at unit length, gravity 1."""
    import casadi as ca

    return ca.vertcat(x[1], u[0] - ca.sin(x[0]))


def cartpole_dynamics(x, u):
    """x = (x, theta, xdot, thetadot), u = (F,). With s = sin(theta), c = cos(theta):

        [M + m      m l c    ] [xddot    ]   [F + m l s thetadot^2]
        [m l c      m l^2 + I] [thetaddot] = [-m g l s            ]

    solved in closed form (the determinant is >= (M + m) I + M m l^2 > 0)."""
    import casadi as ca

    M, m, lc, Ic, g = CART_MASS, POLE_MASS, POLE_COM, POLE_INERTIA, GRAVITY
    s, c = ca.sin(x[1]), ca.cos(x[1])
    thetadot, force = x[3], u[0]
    a = force + m * lc * s * thetadot**2  # generalised force on x, with the centrifugal term
    b = -m * g * lc * s  # generalised force on theta (gravity)
    det = (M + m) * (m * lc**2 + Ic) - (m * lc * c) ** 2
    xddot = ((m * lc**2 + Ic) * a - m * lc * c * b) / det
    thetaddot = ((M + m) * b - m * lc * c * a) / det
    return ca.vertcat(x[2], thetadot, xddot, thetaddot)
