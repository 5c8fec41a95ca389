"""One physics substep: position stage (with the batched collision), control, solve, integrate.

`physics_substep` splits `mjx.step` so the controller sees the kinematics, Jacobian, mass matrix
and bias forces of the current substep (no one-step lag): fwd_position, fwd_velocity, control,
fwd_actuation, fwd_acceleration, the constraint solve (envs.solver), integration.
"""

from mujoco import mjx

from envs.collision import batched_collision
from envs.kinematics import kinematics


def fwd_position(m, d):
    """mjx.fwd_position with envs.kinematics and `batched_collision` in place of MJX's own."""
    d = kinematics(m, d)
    d = mjx.com_pos(m, d)
    d = mjx.camlight(m, d)
    d = mjx.tendon(m, d)
    d = mjx.crb(m, d)
    d = mjx.tendon_armature(m, d)
    d = mjx.factor_m(m, d)
    d = batched_collision(m, d)
    d = mjx.make_constraint(m, d)
    d = mjx.transmission(m, d)
    return d


def pre_solve(m: mjx.Model, d: mjx.Data, ctrl_fn=None) -> mjx.Data:
    """The stages of a physics step before the constraint solve, with ctrl = ctrl_fn(m, d)
    computed from this substep's kinematics (None: d's ctrl as it is)."""
    d = fwd_position(m, d)
    d = mjx.fwd_velocity(m, d)
    if ctrl_fn is not None:
        d = d.replace(ctrl=ctrl_fn(m, d))
    d = mjx.fwd_actuation(m, d)
    return mjx.fwd_acceleration(m, d)


def physics_substep(m: mjx.Model, d: mjx.Data, ctrl_fn, solve=mjx.solve) -> mjx.Data:
    """One physics step with ctrl = ctrl_fn(m, d) computed from this substep's kinematics;
    `solve(m, d)` is the constraint solve (envs.solver.constraint_solver)."""
    d = solve(m, pre_solve(m, d, ctrl_fn))
    if m.opt.integrator == mjx.IntegratorType.EULER:
        return mjx.euler(m, d)
    return mjx.implicit(m, d)
