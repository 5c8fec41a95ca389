"""How fast a Trainer trains: init, the first iteration (compile) and the steady iterations.

The one timing loop of the learner benches (train_bench, population_bench, learner_bench).
"""

import time
from collections.abc import Sequence

import jax
from brax.envs.base import Env
from ml_collections import ConfigDict

from srsa_jax import provenance
from srsa_jax.agents.trainer import MemberInit, Trainer


def time_trainer(
    env: Env,
    config: ConfigDict,
    inits: Sequence[MemberInit],
    iterations: int,
    phases: bool = False,
):
    """Builds a Trainer of len(inits) members, then times its init, first and next `iterations`
    iterations. Returns (record, trainer, state); env_steps_per_s counts every member.
    `phases`: the first iteration is cut into trace and lower, XLA compile and the first run
    (lower_s, compile_s, first_run_s; their sum is first_iteration_s), and every iteration runs
    that compiled program."""
    t0 = time.perf_counter()
    trainer = Trainer(env, config, members=len(inits))
    state = trainer.init_population(list(inits))
    jax.block_until_ready(state)
    init_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    step = trainer.iteration
    if phases:
        lowered = step.lower(state)
        t_lowered = time.perf_counter()
        step = lowered.compile()
    t_compiled = time.perf_counter()
    state, metrics = step(state)
    jax.block_until_ready(metrics)
    t_ran = time.perf_counter()
    first_s = t_ran - t0
    split = {}
    if phases:
        split["lower_s"] = round(t_lowered - t0, 2)
        split["compile_s"] = round(t_compiled - t_lowered, 2)
        split["first_run_s"] = round(t_ran - t_compiled, 2)
    t0 = time.perf_counter()
    for _ in range(iterations):
        state, metrics = step(state)
    jax.block_until_ready(metrics)
    elapsed = max(time.perf_counter() - t0, 1e-9)
    samples = iterations * trainer.layout.env_steps_per_iteration * len(inits)
    record = {
        "members": len(inits),
        "envs_per_member": int(config.num_envs),
        "devices": trainer.num_devices,
        "iterations": iterations,
        "init_s": round(init_s, 2),
        "first_iteration_s": round(first_s, 2),
        **split,
        "iteration_s": round(elapsed / max(iterations, 1), 4),
        "env_steps_per_s": round(samples / elapsed, 1),
        "peak_memory_gb": provenance.peak_memory_gb(),
    }
    return record, trainer, state
