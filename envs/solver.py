"""The constraint solve of a physics substep: MJX's Newton solver, with its line search chosen.

`physics.line_search` picks how far each Newton iteration moves along its step ("auto", the
default: "exact" on a GPU, "zoom" on the CPU; see `constraint_solver`):

- "zoom": `mjx.solve` as it is, a bracketing search of `ls_iterations` rounds, each evaluating
  three points along the step (all rounds run under `jax.vmap`, converged or not);
- "exact": `exact_line_search`. The cost along the step is a convex piecewise quadratic, so
  one sort of its breakpoints gives the minimiser. Everything around it is MJX's own functions
  (warm start, constraint update, Newton step, stopping rule). Pyramidal cones and no friction
  loss only, which is what the scene uses.
"""

import jax
import jax.numpy as jnp
from mujoco import mjx
from mujoco.mjx._src import solver as _mjx_solver
from mujoco.mjx._src import support as _mjx_support

from srsa_jax.errors import SrsaError

LINE_SEARCH = ("auto", "zoom", "exact")


def exact_line_search(m: mjx.Model, d: mjx.Data, ctx):
    """ctx moved to the minimiser of the solver's cost along ctx.search (alpha >= 0).

    Along the step, row i's residual is x_i(a) = Jaref_i + a jv_i and costs D_i x_i^2 / 2
    where it is active (equality rows always, the others while x_i < 0); the Gauss term is a
    quadratic. So the cost's slope is piecewise linear and nondecreasing in a, A_k + B_k a
    between consecutive breakpoints a = -Jaref_i / jv_i, where a row switches. Sorting the
    breakpoints and summing their slope changes gives every segment's (A_k, B_k); the first
    segment whose slope at its right end is >= 0 holds the minimiser. Its slope is then summed
    afresh over the rows active inside it (no running sums in the answer), and its root,
    clipped to the segment, is the step.
    """
    search, jaref, dd = ctx.search, ctx.Jaref, d._impl.efc_D
    mv = _mjx_support.mul_m(m, d, search)
    jv = d._impl.efc_J @ search
    always = jnp.arange(jaref.shape[0]) < d._impl.ne + d._impl.nf
    gauss_1 = jnp.dot(search, ctx.Ma - d.qfrc_smooth)
    gauss_2 = jnp.dot(search, mv)
    slope_0, slope_1 = dd * jv * jaref, dd * jv * jv  # a row's slope terms while active

    def slope_at(alpha):
        active = always | (jaref + alpha * jv < 0)
        return gauss_1 + jnp.sum(slope_0 * active), gauss_2 + jnp.sum(slope_1 * active)

    active_0 = always | (jaref < 0) | ((jaref == 0) & (jv < 0))
    safe_jv = jnp.where(jv == 0, 1.0, jv)
    breaks = jnp.where(~always & (jv != 0), -jaref / safe_jv, -1.0)
    switches = breaks > 0
    order = jnp.argsort(jnp.where(switches, breaks, jnp.inf))
    sign = jnp.where(active_0, -1.0, 1.0) * switches  # active rows switch off, the others on
    lo = jnp.concatenate([jnp.zeros(1), jnp.where(switches, breaks, jnp.inf)[order]])
    hi = jnp.concatenate([lo[1:], jnp.full(1, jnp.inf)])
    a_0, b_0 = gauss_1 + jnp.sum(slope_0 * active_0), gauss_2 + jnp.sum(slope_1 * active_0)
    a = a_0 + jnp.concatenate([jnp.zeros(1), jnp.cumsum((sign * slope_0)[order])])
    b = b_0 + jnp.concatenate([jnp.zeros(1), jnp.cumsum((sign * slope_1)[order])])
    finite_hi = jnp.where(jnp.isinf(hi), 0.0, hi)
    rising = jnp.where(jnp.isinf(hi), b > 0, a + b * finite_hi >= 0)
    k = jnp.argmax(rising)  # the first segment whose right end slopes upwards
    seg_lo, seg_hi = lo[k], hi[k]
    inside = jnp.where(jnp.isinf(seg_hi), seg_lo + 1.0, 0.5 * (seg_lo + seg_hi))
    a_k, b_k = slope_at(inside)
    alpha = jnp.clip(-a_k / jnp.maximum(b_k, jnp.finfo(b_k.dtype).tiny), seg_lo, seg_hi)
    alpha = jnp.where(gauss_2 > 0, alpha, 0.0)  # a zero step: nothing to move along
    return ctx.replace(
        qacc=ctx.qacc + alpha * search, Ma=ctx.Ma + alpha * mv, Jaref=jaref + alpha * jv
    )


def newton_solve(m: mjx.Model, d: mjx.Data, line_search=exact_line_search) -> mjx.Data:
    """mjx.solve's Newton solver (pyramidal cones) with `line_search(m, d, ctx) -> ctx`
    (`exact_line_search`, or MJX's own zoom `_mjx_solver._linesearch`, which makes this
    mjx.solve's loop). Unlike mjx.solve it records each env's iteration count in
    `d._impl.solver_niter` (envs.newton_iterations)."""
    opt = m.opt
    if opt.solver != mjx.SolverType.NEWTON or opt.cone != mjx.ConeType.PYRAMIDAL:
        raise SrsaError(
            "physics.line_search='exact' needs physics.solver='newton' and "
            "physics.cone='pyramidal'; use physics.line_search='zoom' for the others"
        )
    if m._impl.dof_hasfrictionloss.any() or m._impl.tendon_hasfrictionloss.any():
        raise SrsaError("physics.line_search='exact' does not model friction loss; use 'zoom'")
    qacc = d.qacc_smooth
    if not opt.disableflags & mjx.DisableBit.WARMSTART:
        warm = _mjx_solver.Context.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smooth = _mjx_solver.Context.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        qacc = jnp.where(warm.cost < smooth.cost, d.qacc_warmstart, d.qacc_smooth)
    d = d.replace(qacc=qacc)
    ctx = _mjx_solver.Context.create(m, d)  # with its Newton step as the first search

    def keep_going(ctx) -> jax.Array:
        improvement = _mjx_solver._rescale(m, d, ctx.prev_cost - ctx.cost)
        gradient = _mjx_solver._rescale(m, d, jnp.linalg.norm(ctx.grad))
        done = ctx.solver_niter >= opt.iterations
        done |= (improvement < opt.tolerance) | (gradient < opt.tolerance)
        return ~done

    def iteration(ctx):
        ctx = line_search(m, d, ctx)
        ctx = _mjx_solver._update_constraint(m, d, ctx)
        ctx = _mjx_solver._update_gradient(m, d, ctx)
        return ctx.replace(search=-ctx.Mgrad, solver_niter=ctx.solver_niter + 1)

    ctx = iteration(ctx) if opt.iterations == 1 else jax.lax.while_loop(keep_going, iteration, ctx)
    return d.tree_replace(
        {
            "qfrc_constraint": ctx.qfrc_constraint,
            "qacc": ctx.qacc,
            "_impl.efc_force": ctx.efc_force,
            "_impl.solver_niter": jnp.asarray(ctx.solver_niter, d._impl.solver_niter.dtype),
        }
    )


def exact_newton_solve(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """mjx.solve's Newton solver (pyramidal cones) with `exact_line_search`."""
    return newton_solve(m, d, exact_line_search)


def constraint_solver(line_search: str = "auto", solver: str = "newton", cone: str = "pyramidal"):
    """fn(m, d) -> d: the constraint solve of physics.line_search (and .solver, .cone).

    "auto" is "exact" where it is faster, on a GPU with the Newton solver and pyramidal cones
    (1.86x the env's physics steps/s on an H200), and "zoom" elsewhere: on the CPU it was no
    faster, so the CPU keeps mjx.solve's physics bit for bit (docs/benchmarks.md).
    """
    if line_search == "auto":
        gpu = jax.default_backend() == "gpu"
        line_search = "exact" if gpu and (solver, cone) == ("newton", "pyramidal") else "zoom"
    if line_search == "zoom":
        return mjx.solve
    if line_search == "exact":
        return exact_newton_solve
    raise SrsaError(f"physics.line_search={line_search!r}; use one of {', '.join(LINE_SEARCH)}")
