"""The host loop of one training run (a population of one): logging, evaluation, checkpoints.

The compiled pieces (rollout, GAE, PPO epochs over LSTM sequences, SIL) are in
`srsa_jax.agents.trainer`; `srsa_jax.agents.population` runs many members in one program.
The env is unbatched; the learner wraps it (wrappers.wrap_for_training). Env observations are a
dict with "state" (actor) and "privileged_state" (critic); `metrics[config.success_key]` is the
(latched) success flag.
"""

import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env
from ml_collections import ConfigDict

from srsa_jax.agents import networks
from srsa_jax.agents.config import PAPER_EPOCH_SAMPLES, default_config
from srsa_jax.agents.run_logs import plot_success_curves, tensorboard_writer
from srsa_jax.agents.trainer import DEVICE_AXIS, Trainer, member
from srsa_jax.agents.trainer_state import (
    Layout,
    MemberInit,
    TrainingState,
    env_spec_of,
    make_layout,
)
from srsa_jax.progress import format_duration

__all__ = [
    "DEVICE_AXIS",
    "Layout",
    "MemberInit",
    "Trainer",
    "TrainingState",
    "TrainSummary",
    "default_config",
    "env_spec_of",
    "make_layout",
    "make_trainer",
    "member",
    "train",
]


def make_trainer(env: Env, config: ConfigDict | None = None, num_devices: int | None = None):
    return Trainer(env, config or default_config(), num_devices)


# ----- the host loop -----


@dataclasses.dataclass
class TrainSummary:
    out_dir: str
    iterations: int
    env_steps: int
    epochs: float  # paper epochs: env_steps / (256 envs x 32 steps)
    wall_time_s: float
    env_steps_per_s: float  # over the whole wall time: compile, evaluations and saves included
    # over the log windows after the first (its compile excluded), their evaluations and saves
    # excluded as in the rates the log lines print; None when there was only one window
    steady_env_steps_per_s: float | None
    train_success_rate: float  # stochastic policy, episodes ended in the last iteration(s)
    eval_success_rate: float | None  # deterministic, last evaluation
    best_success_rate: float | None
    best_checkpoint: str | None
    latest_checkpoint: str | None
    history: list = dataclasses.field(default_factory=list)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def train(
    env: Env,
    config: ConfigDict | None = None,
    out_dir: str | Path = "runs/train",
    init_path: str | Path | None = None,
    resume: bool = False,
    extra_meta: dict | None = None,
    print_fn=print,
    trainer: Trainer | None = None,
) -> TrainSummary:
    """Trains on `env` (unbatched brax Env) and writes checkpoints, logs and a summary to out_dir.

    init_path: start from a saved policy's actor, critic and normaliser (fine-tuning).
    resume: continue the run in out_dir from its latest checkpoint.
    extra_meta: JSON-able facts stored beside each checkpoint (e.g. task id, env config).
    trainer: a Trainer built for the same env and config, to reuse its compiled iteration.
    """
    from srsa_jax.agents import checkpoint as ckpt

    config = config or default_config()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    trainer = trainer or Trainer(env, config)
    layout = trainer.layout
    meta_base = {
        "actor_obs_size": trainer.spec.actor_obs_size,
        "critic_obs_size": trainer.spec.critic_obs_size,
        "action_size": trainer.spec.action_size,
        "episode_length": trainer.episode_length,
        "config": config.to_dict(),
        **(extra_meta or {}),
    }
    store = ckpt.CheckpointStore(
        out,
        keep=config.checkpoint.keep,
        save_env_state=bool(config.checkpoint.save_env_state),
        save_replay=bool(config.checkpoint.save_replay),
    )
    history: list[dict] = []
    if resume and store.latest_step() is not None:
        state, history, _ = store.restore_training(trainer, config.seed)
        print_fn(f"resumed from iteration {int(state.iteration[0, 0])} in {store.directory}")
    else:
        if resume:
            print_fn(f"nothing to resume in {out}; starting fresh")
        params = normalizer = None
        if init_path is not None:
            bundle = ckpt.load_agent_bundle(init_path)
            fresh = trainer.init_params(jax.random.PRNGKey(0))
            ckpt.check_shapes(fresh, bundle.params, "policy from --init")
            ckpt.check_shapes(
                trainer.init_normalizer(), bundle.normalizer, "normaliser from --init"
            )
            params, normalizer = bundle.params, bundle.normalizer
            print_fn(f"initialised actor, critic and normaliser from {init_path}")
        state = trainer.init_state(config.seed, params, normalizer)
    from srsa_jax.io import atomic_write_json

    atomic_write_json(out / "config.json", meta_base)

    evaluator = trainer.evaluator(config.eval.episodes)
    writer = tensorboard_writer(out / "tb")
    num_iterations = max(1, math.ceil(config.total_env_steps / layout.env_steps_per_iteration))
    start_iteration = int(np.asarray(state.iteration)[0, 0])
    steps_per_iteration = layout.env_steps_per_iteration
    print_fn(
        f"training {num_iterations} iterations x {steps_per_iteration} env steps on "
        f"{layout.num_devices} {jax.default_backend()} device(s), "
        f"{config.num_envs} envs, SIL {'on' if trainer.sil_enabled else 'off'}"
    )
    eval_success = None
    t_start = time.time()
    t_window, steps_window, first_window = t_start, 0, True
    steady_steps, steady_s = 0, 0.0  # the windows after the first, as their log lines measure
    episode_keys = ("episodes", "successes", "return_sum")
    recent = None  # episode counts summed on device since the last log line
    last_train_success = float("nan")
    for iteration in range(start_iteration, num_iterations):
        state, metrics = trainer.iteration(state)
        counts = {k: metrics[k] for k in episode_keys}
        recent = counts if recent is None else jax.tree.map(jnp.add, recent, counts)
        done = iteration + 1
        steps_window += steps_per_iteration
        out_of_time = bool(config.time_limit_s) and time.time() - t_start >= config.time_limit_s
        is_last = done == num_iterations or out_of_time
        log_now = done % max(1, config.log_interval) == 0 or is_last
        ckpt_now = is_last or (
            config.checkpoint.interval and done % config.checkpoint.interval == 0
        )
        # every checkpoint is evaluated, so "best" always compares deterministic success rates
        eval_now = config.eval.episodes > 0 and (
            ckpt_now or (config.eval.interval and done % config.eval.interval == 0)
        )
        if not (log_now or eval_now or ckpt_now):
            continue
        host = {k: float(v[0, 0]) for k, v in jax.device_get(metrics).items()}
        host.update({k: float(v[0, 0]) for k, v in jax.device_get(recent).items()})
        if "nan_resets" in state.env_state.info:  # envs reset because their state went NaN
            host["nan_resets"] = float(jnp.sum(state.env_state.info["nan_resets"]))
        recent = None
        now = time.time()
        rate = steps_window / max(now - t_window, 1e-9)
        if not first_window:
            steady_steps, steady_s = steady_steps + steps_window, steady_s + now - t_window
        record = {
            "iteration": done,
            "env_steps": done * steps_per_iteration,
            "epochs": done * steps_per_iteration / PAPER_EPOCH_SAMPLES,
            **host,
        }
        if host["episodes"] > 0:
            last_train_success = host["successes"] / host["episodes"]
            record["train_success_rate"] = last_train_success
            record["train_return"] = host["return_sum"] / host["episodes"]
        # The first window's rate holds the compile; it gets its wall time instead.
        record["first_window_s" if first_window else "env_steps_per_s"] = (
            now - t_window if first_window else rate
        )
        if eval_now:
            policy = networks.policy_params_from(member(state.params), member(state.normalizer))
            result = evaluator(policy, config.seed + 7919 * done)
            eval_success = result.success_rate
            record.update(eval_success_rate=result.success_rate, eval_return=result.mean_return)
        history.append(record)
        if log_now:
            parts = [
                f"it {done}/{num_iterations}",
                f"steps {record['env_steps']:,} ({record['epochs']:g} epochs)",
            ]
            # The first window holds the jit compile: its rate would promise hours for minutes.
            if first_window:
                parts.append(f"{now - t_window:.0f} s incl. any compile")
            else:
                parts.append(f"{rate:,.0f} steps/s")
            if "train_success_rate" in record:
                parts.append(f"success {record['train_success_rate']:.2f}")
                parts.append(f"return {record['train_return']:.3f}")
            if eval_now:
                parts.append(f"eval success {eval_success:.2f}")
            if host.get("nan_resets"):
                parts.append(f"NaN resets {host['nan_resets']:.0f}")
            if not first_window:
                left = (num_iterations - done) * steps_per_iteration / max(rate, 1e-9)
                parts.append(f"left {format_duration(left)}")
            print_fn("  ".join(parts))
        for k, v in record.items():
            if k != "iteration" and isinstance(v, float) and math.isfinite(v):
                writer.add_scalar(k, v, record["env_steps"])
        t_window, steps_window, first_window = time.time(), 0, False
        if ckpt_now:
            metrics_for_ckpt = {
                "iteration": done,
                "env_steps": done * steps_per_iteration,
                "success_rate": eval_success,
            }
            store.save(state, done, {**meta_base, "metrics": metrics_for_ckpt}, history)
        if out_of_time:
            print_fn(f"time limit of {config.time_limit_s:.0f} s reached after {done} iterations")
            break
    writer.close()
    wall = time.time() - t_start
    done = int(np.asarray(state.iteration)[0, 0])
    steps_done = (done - start_iteration) * steps_per_iteration
    steady_rate = steady_steps / steady_s if steady_s > 0 else None
    summary = TrainSummary(
        out_dir=str(out),
        iterations=done,
        env_steps=done * steps_per_iteration,
        epochs=done * steps_per_iteration / PAPER_EPOCH_SAMPLES,
        wall_time_s=wall,
        env_steps_per_s=steps_done / max(wall, 1e-9),
        steady_env_steps_per_s=steady_rate,
        train_success_rate=last_train_success,
        eval_success_rate=eval_success,
        best_success_rate=store.best_success(),
        best_checkpoint=store.best_path(),
        latest_checkpoint=store.latest_path(),
        history=history,
    )
    atomic_write_json(out / "summary.json", summary.to_json())
    (out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in history))
    _plot_curve(history, out / "learning_curve.png")
    return summary


def _plot_curve(history: list[dict], path: Path) -> None:
    series = {}
    for key, label in (
        ("train_success_rate", "train (stochastic)"),
        ("eval_success_rate", "eval (deterministic)"),
    ):
        series[label] = (
            [r["env_steps"] for r in history if key in r],
            [r[key] for r in history if key in r],
        )
    plot_success_curves(series, "env steps", path)
