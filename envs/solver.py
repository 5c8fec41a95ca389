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

import functools
import math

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


_NEWTON_SOLVE = "envs.solver.newton_solve (physics.line_search='exact', physics.compact_after)"


def _check_options(m: mjx.Model):
    opt = m.opt
    if opt.solver != mjx.SolverType.NEWTON or opt.cone != mjx.ConeType.PYRAMIDAL:
        raise SrsaError(
            f"{_NEWTON_SOLVE} needs physics.solver='newton' and physics.cone='pyramidal'"
        )
    if m._impl.dof_hasfrictionloss.any() or m._impl.tendon_hasfrictionloss.any():
        raise SrsaError(
            f"{_NEWTON_SOLVE} does not model friction loss; "
            "use physics.line_search='zoom', compact_after=0"
        )


def _start(m: mjx.Model, d: mjx.Data):
    """(d with the warm-started qacc, the solver's first Context, its Newton step the search)."""
    qacc = d.qacc_smooth
    if not m.opt.disableflags & mjx.DisableBit.WARMSTART:
        warm = _mjx_solver.Context.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smooth = _mjx_solver.Context.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        qacc = jnp.where(warm.cost < smooth.cost, d.qacc_warmstart, d.qacc_smooth)
    d = d.replace(qacc=qacc)
    return d, _mjx_solver.Context.create(m, d)


def _unfinished(m: mjx.Model, d: mjx.Data, ctx) -> jax.Array:
    """Whether the solve goes on: under the iteration cap and above the tolerance."""
    improvement = _mjx_solver._rescale(m, d, ctx.prev_cost - ctx.cost)
    gradient = _mjx_solver._rescale(m, d, jnp.linalg.norm(ctx.grad))
    done = ctx.solver_niter >= m.opt.iterations
    done |= (improvement < m.opt.tolerance) | (gradient < m.opt.tolerance)
    return ~done


def _iterate(m: mjx.Model, d: mjx.Data, ctx, line_search, cap: int):
    """ctx after Newton iterations until it is finished or has made `cap` in all."""

    def iteration(ctx):
        ctx = line_search(m, d, ctx)
        ctx = _mjx_solver._update_constraint(m, d, ctx)
        ctx = _mjx_solver._update_gradient(m, d, ctx)
        return ctx.replace(search=-ctx.Mgrad, solver_niter=ctx.solver_niter + 1)

    if m.opt.iterations == 1:
        return iteration(ctx)

    def keep_going(ctx):
        return _unfinished(m, d, ctx) & (ctx.solver_niter < cap)

    return jax.lax.while_loop(keep_going, iteration, ctx)


def _plain_solve(m: mjx.Model, d: mjx.Data, line_search) -> mjx.Data:
    d, ctx = _start(m, d)
    return _finish(d, _iterate(m, d, ctx, line_search, m.opt.iterations))


def _finish(d: mjx.Data, ctx) -> mjx.Data:
    return d.tree_replace(
        {
            "qfrc_constraint": ctx.qfrc_constraint,
            "qacc": ctx.qacc,
            "_impl.efc_force": ctx.efc_force,
            "_impl.solver_niter": jnp.asarray(ctx.solver_niter, d._impl.solver_niter.dtype),
        }
    )


def newton_solve(
    m: mjx.Model,
    d: mjx.Data,
    line_search=exact_line_search,
    compact_after: int = 0,
    compact_fraction: float = 0.125,
) -> mjx.Data:
    """mjx.solve's Newton solver (pyramidal cones) with `line_search(m, d, ctx) -> ctx`
    (`exact_line_search`, or MJX's own zoom `_mjx_solver._linesearch`, which makes this
    mjx.solve's loop). Unlike mjx.solve it records each env's iteration count in
    `d._impl.solver_niter` (srsa_jax.tools.newton_iterations).

    compact_after > 0 changes what a vmapped batch computes, not what an env iterates (see
    `_compacted`): every env makes up to `compact_after` iterations, then the unfinished ones
    finish in sub-batches of ceil(compact_fraction * batch) envs.
    """
    _check_options(m)
    if 0 < compact_after < m.opt.iterations:
        return _compacted(line_search, int(compact_after), float(compact_fraction))(m, d)
    return _plain_solve(m, d, line_search)


@functools.cache
def _compacted(line_search, compact_after: int, fraction: float):
    """solve(m, d) -> d, newton_solve's result, which under jax.vmap over B envs runs:

    1. every env up to `compact_after` iterations (a while loop over the batch stops when its
       slowest env does, so this caps what the batch pays for its few slow envs);
    2. then, while any env is unfinished, up to S = ceil(fraction * B) of them gathered into a
       sub-batch that iterates to the end, and written back.

    Each env makes the same iterations in the same order as in newton_solve, so its result is
    newton_solve's up to the float rounding of the batched ops (which can move a tolerance
    test by one iteration). Nested vmaps compact over the innermost only.
    """
    solve = jax.custom_batching.custom_vmap(
        functools.partial(_plain_solve, line_search=line_search)
    )

    @solve.def_vmap
    def batch_of_envs(axis_size, in_batched, m, d):
        axes = jax.tree.map(lambda b: 0 if b else None, tuple(in_batched))
        rows = min(axis_size, max(1, math.ceil(fraction * axis_size)))

        def per_env(fn, *extra_axes):
            return jax.vmap(fn, in_axes=(*axes, *extra_axes))

        d, ctx = per_env(_start)(m, d)
        axes = (axes[0], jax.tree.map(lambda _: 0, d))  # d now batched everywhere
        first = functools.partial(_iterate, line_search=line_search, cap=compact_after)
        ctx = per_env(first, 0)(m, d, ctx)
        cap = m.opt.iterations  # static: the same for every task of the env
        finish = functools.partial(_iterate, line_search=line_search, cap=cap)

        def take(tree_axes, tree, index):
            return jax.tree.map(
                lambda a, x: x if a is None else x[index],
                tree_axes,
                tree,
                is_leaf=lambda a: a is None,
            )

        def unfinished(ctx):
            return per_env(_unfinished, 0)(m, d, ctx)

        def sub_batch(carry):
            ctx, pending = carry
            (index,) = jnp.nonzero(pending, size=rows, fill_value=axis_size)  # B: empty
            index_ = jnp.minimum(index, axis_size - 1)
            m_sub, d_sub = take(axes, (m, d), index_)
            ctx_sub = per_env(finish, 0)(m_sub, d_sub, jax.tree.map(lambda x: x[index_], ctx))
            ctx = jax.tree.map(lambda x, s: x.at[index].set(s, mode="drop"), ctx, ctx_sub)
            return ctx, unfinished(ctx)

        ctx, _ = jax.lax.while_loop(
            lambda carry: jnp.any(carry[1]), sub_batch, (ctx, unfinished(ctx))
        )
        out = jax.vmap(_finish)(d, ctx)
        return out, jax.tree.map(lambda _: True, out)

    return solve


def exact_newton_solve(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """mjx.solve's Newton solver (pyramidal cones) with `exact_line_search`."""
    return newton_solve(m, d, exact_line_search)


def constraint_solver(
    line_search: str = "auto",
    solver: str = "newton",
    cone: str = "pyramidal",
    compact_after: int = 0,
    compact_fraction: float = 0.125,
):
    """fn(m, d) -> d: the constraint solve of physics.line_search (and .solver, .cone,
    .compact_after, .compact_fraction; see newton_solve).

    "auto" is "exact" where it is faster, on a GPU with the Newton solver and pyramidal cones,
    and "zoom" elsewhere: on the CPU it was no faster, so the CPU keeps mjx.solve's line search
    (docs/physics.md). compact_after
    applies to the Newton solver with pyramidal cones, the loop newton_solve writes; the other
    solvers and cones are mjx.solve's as they are.
    """
    if line_search == "auto":
        gpu = jax.default_backend() == "gpu"
        line_search = "exact" if gpu and (solver, cone) == ("newton", "pyramidal") else "zoom"
    searches = {"zoom": _mjx_solver._linesearch, "exact": exact_line_search}
    if line_search not in searches:
        raise SrsaError(f"physics.line_search={line_search!r}; use one of {', '.join(LINE_SEARCH)}")
    if not 0 < compact_fraction <= 1:
        raise SrsaError(f"physics.compact_fraction={compact_fraction}; use one in (0, 1]")
    if compact_after > 0 and (solver, cone) == ("newton", "pyramidal"):
        return functools.partial(
            newton_solve,
            line_search=searches[line_search],
            compact_after=int(compact_after),
            compact_fraction=float(compact_fraction),
        )
    return mjx.solve if line_search == "zoom" else exact_newton_solve
