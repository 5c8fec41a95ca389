"""The shared training loop: jitted chunks of `lax.scan` over minibatch steps, optionally vmapped
over seeds; the host loop only records the mean loss of each chunk."""

from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax


@flax.struct.dataclass
class TrainState:
    params: Any
    opt_state: Any
    key: jax.Array
    step: jax.Array


def init_train_state(params: Any, optimizer: optax.GradientTransformation, key: jax.Array):
    return TrainState(
        params=params, opt_state=optimizer.init(params), key=key, step=jnp.zeros((), jnp.int32)
    )


def make_sgd_step(
    loss_fn: Callable[[Any, jax.Array], jax.Array], optimizer: optax.GradientTransformation
) -> Callable[[TrainState], tuple[TrainState, jax.Array]]:
    """One optimiser step on `loss_fn(params, key, *data) -> scalar`, which samples its own
    minibatch (of `data`, where the step is given any)."""

    def step(state: TrainState, *data) -> tuple[TrainState, jax.Array]:
        key, batch_key = jax.random.split(state.key)
        loss, grads = jax.value_and_grad(loss_fn)(state.params, batch_key, *data)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        return TrainState(params, opt_state, key, state.step + 1), loss

    return step


def run_training(
    step_fn: Callable[[TrainState], tuple[TrainState, jax.Array]],
    state: TrainState,
    num_steps: int,
    steps_per_log: int,
    over_seeds: bool = False,
    on_chunk: Callable[[int, int, np.ndarray], None] | None = None,
    member_data: tuple = (),
) -> tuple[TrainState, np.ndarray]:
    """Runs `num_steps` steps (rounded up to whole chunks) as jitted scans of `steps_per_log`
    steps, so one function is compiled; returns the state and the mean loss of every chunk,
    (num_chunks,) or (num_chunks, num_seeds) when `over_seeds` (the state then carries a leading
    seed axis and every seed trains at once under vmap). `on_chunk(chunk, num_chunks, loss)` is
    called on the host after every chunk (progress, timing). `member_data`: arrays every step
    reads (`step_fn(state, *member_data)`), with the seed axis too when `over_seeds`."""
    steps_per_log = max(1, min(steps_per_log, num_steps))
    num_chunks = -(-num_steps // steps_per_log)

    def chunk(state: TrainState, *data):
        state, losses = jax.lax.scan(
            lambda s, _: step_fn(s, *data), state, None, length=steps_per_log
        )
        return state, jnp.mean(losses)

    run_chunk = jax.jit(jax.vmap(chunk) if over_seeds else chunk)
    history = []
    for index in range(num_chunks):
        state, loss = run_chunk(state, *member_data)
        history.append(np.asarray(loss))
        if on_chunk is not None:
            on_chunk(index, num_chunks, history[-1])
    return state, np.stack(history) if history else np.zeros((0,))


def fit(loss_fn, params, optimizer, key: jax.Array, steps_per_epoch: int, config, on_chunk=None):
    """SGD on `loss_fn(params, batch_key)` for `config.epochs * steps_per_epoch` steps.

    The shared tail of the encoders' trainers; returns (params, losses).
    """
    state = init_train_state(params, optimizer, key)
    state, losses = run_training(
        make_sgd_step(loss_fn, optimizer),
        state,
        num_steps=config.epochs * steps_per_epoch,
        steps_per_log=config.steps_per_log,
        on_chunk=on_chunk,
    )
    return state.params, losses
