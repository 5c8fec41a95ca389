"""Scripted insertion: align above the socket, then descend with compliance.

Uses only the actor observation (fingertip pose and goal fingertip pose), so it is a policy like
any other: `scripted_insertion_action(env, state)` works on one state or a batch (leading axes).
Lateral and rotation errors are driven to zero each step (clipped to the action range); once the
fingertip is within `align_tolerance` of the goal's vertical line it pushes down by one action step
(otherwise it holds its height, so a plug resting on the rim slides instead of being pressed),
which with the impedance controller is a compliant push of about kp * action_scale_pos (5 N at the
defaults) rather than a position command, so the plug slides into the chamfer-free hole.
"""

import jax
import jax.numpy as jnp
import numpy as np

from envs import controller as ctl

ALIGN_TOLERANCE = 0.0003  # m; at 1 mm the plug landed on the rim of 0.5 mm-clearance holes
LIFT_ABOVE = 0.003  # m lateral error beyond which the plug rises a little while it aligns


def scripted_insertion_action(env, state, align_tolerance: float = ALIGN_TOLERANCE) -> jax.Array:
    """(…, 6) actions in [-1, 1] from state.obs["state"] (…, 28)."""
    obs = state.obs["state"]
    cfg = env.config
    ft_pos, ft_quat = obs[..., 7:10], obs[..., 10:14]
    goal_pos, goal_quat = obs[..., 14:17], obs[..., 17:21]
    error = goal_pos - ft_pos
    lateral = jnp.linalg.norm(error[..., :2], axis=-1, keepdims=True)
    move_xy = error[..., :2] / cfg.action_scale_pos
    aligned = lateral < align_tolerance
    descend = jnp.where(aligned, -1.0, jnp.where(lateral > LIFT_ABOVE, 0.3, 0.0))
    rot = ctl.rotation_error(goal_quat, ft_quat) / cfg.action_scale_rot
    action = jnp.concatenate([move_xy, descend, rot], axis=-1)
    return jnp.clip(action, -1.0, 1.0)


def rollout_scripted(env, task_indices, seed: int):
    """Final states and per-step success (T, B) of scripted episodes, one per entry of
    `task_indices` (B,), all at once."""
    task_indices = jnp.asarray(task_indices, dtype=jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(seed), task_indices.shape[0])
    return _runner(env)(keys, task_indices)


_RUNNERS = {}


def _runner(env):
    if id(env) in _RUNNERS:
        return _RUNNERS[id(env)][1]
    reset = jax.vmap(env.reset_task)
    step = jax.vmap(env.step)

    @jax.jit
    def run(keys, task_indices):
        state = reset(keys, task_indices)

        def body(state, _):
            state = step(state, scripted_insertion_action(env, state))
            return state, state.metrics["success"]

        state, success = jax.lax.scan(body, state, None, length=env.config.episode_length)
        return state, success

    _RUNNERS[id(env)] = (env, run)  # keeps env alive so its id is not reused
    return run


def insertion_success_table(
    task_ids, episodes: int = 32, seed: int = 0, config=None, batch_size: int = 256
) -> dict:
    """Scripted success rate per task id: {task_id: fraction of `episodes` episodes succeeded}.

    One multi-task env (one compile) runs every task's episodes side by side, `batch_size` envs
    at a time (the last batch padded, so every batch has the same shape).
    """
    from envs.insertion import make_env

    env = make_env(list(task_ids), config)
    order = np.repeat(np.arange(env.num_tasks), episodes)
    successes = []
    for start in range(0, len(order), batch_size):
        chunk = order[start : start + batch_size]
        padded = np.concatenate([chunk, np.zeros(batch_size - len(chunk), dtype=chunk.dtype)])
        size = min(batch_size, len(order))
        state, _ = rollout_scripted(env, padded[:size], seed + start)
        successes.append(np.asarray(state.metrics["success"])[: len(chunk)])
    success = np.concatenate(successes)
    return {t: float(success[order == k].mean()) for k, t in enumerate(env.task_ids)}
