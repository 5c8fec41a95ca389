"""Many PPO + SIL learners trained side by side in one compiled program (a population).

`train_population` is the host loop over `Trainer(members=P)`: it logs every member, checkpoints
the whole population atomically every `checkpoint.interval` iterations (orbax step folders: a
kill -9 loses at most the iterations since the last one, and a resume counts none twice), and at
the end evaluates each member deterministically on its own task and exports its policy as a
folder that `checkpoint.load_agent_bundle` reads (what the library, transfer and --init load).
"""

import dataclasses
import math
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from brax.envs.base import Env
from ml_collections import ConfigDict

from srsa_jax import compile_cache
from srsa_jax.agents import checkpoint as ckpt
from srsa_jax.agents import compiled, networks, wrappers
from srsa_jax.agents.config import PAPER_EPOCH_SAMPLES
from srsa_jax.agents.evaluate import wilson_interval
from srsa_jax.agents.networks import ACTOR_OBS_KEY, PolicyParams
from srsa_jax.agents.run_logs import plot_success_curves, tensorboard_writer
from srsa_jax.agents.trainer import MemberInit, Trainer
from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_json, read_json
from srsa_jax.progress import format_duration


def population_outcomes(
    env: Env,
    policies: PolicyParams,
    task_index: jax.Array,
    keys: jax.Array,
    episode_length: int,
    success_key: str = "success",
):
    """Pure: deterministic episodes of P stacked policies, each on its task.

    policies: leaves [P, ...]; task_index [P]; keys [P, N, 2] -> success [P, N] (bool at the
    episode's end), return [P, N].
    """
    p, n = keys.shape[:2]
    batched = wrappers.wrap_for_eval(env, episode_length)
    state = batched.reset(keys.reshape(p * n, -1), jnp.repeat(task_index, n))
    lstm_size = networks.lstm_size_of(jax.tree.map(lambda x: x[0], policies.actor))
    act = jax.vmap(networks.policy_step)

    def step(c, _):
        env_state, carry, start, ret = c
        obs = env_state.obs[ACTOR_OBS_KEY].reshape(p, n, -1)
        carry, action = act(policies, carry, obs, start)
        nxt = batched.step(env_state, action.reshape(p * n, -1))
        ret = ret + nxt.reward.reshape(p, n)
        return (nxt, carry, jnp.zeros_like(start), ret), None

    carry = jax.tree.map(
        lambda x: x.reshape(p, n, -1), networks.init_policy_carry(p * n, lstm_size)
    )
    init = (state, carry, jnp.ones((p, n), bool), jnp.zeros((p, n)))
    (final, _, _, ret), _ = jax.lax.scan(step, init, None, length=episode_length)
    return final.metrics[success_key].reshape(p, n) > 0.5, ret


def population_policies(state):
    """Every member's policy parameters [P, ...] (device 0) of a [D, P, ...] TrainingState, as
    the population evaluator takes them."""
    return jax.vmap(networks.policy_params_from)(
        jax.tree.map(lambda x: x[0], state.params),
        jax.tree.map(lambda x: x[0], state.normalizer),
    )


def make_population_evaluator(env: Env, episodes: int, episode_length: int, success_key: str):
    """Compiles once; evaluate(policies [P], task_index [P], seed) -> list of dicts per member."""

    @jax.jit
    def run(policies, task_index, key):
        keys = jax.random.split(key, task_index.shape[0] * episodes)
        keys = keys.reshape(task_index.shape[0], episodes, -1)
        return population_outcomes(env, policies, task_index, keys, episode_length, success_key)

    def evaluate(policies, task_index, seed: int) -> list[dict]:
        success, ret = jax.device_get(run(policies, task_index, jax.random.PRNGKey(seed)))
        results = []
        for s, r in zip(success, ret, strict=True):
            k = int(np.sum(s))
            low, high = wilson_interval(k, episodes)
            results.append(
                {
                    "episodes": episodes,
                    "successes": k,
                    "success_rate": k / episodes,
                    "ci_low": low,
                    "ci_high": high,
                    "mean_return": float(np.mean(r)),
                }
            )
        return results

    return evaluate


@dataclasses.dataclass(frozen=True)
class MemberSpec:
    """A member as the host loop knows it: a name (its output folder) and how it starts."""

    name: str
    init: MemberInit
    meta: dict = dataclasses.field(default_factory=dict)  # JSON facts kept with its policy


class PopulationStore:
    """The population's training states under <out>/population/<iteration>/ (orbax: a step
    folder exists only once complete), the last `keep` of them; without the env states and
    episode rings when save_env_state is off (re-seeded on restore), without the SIL replay when
    save_replay is off, as checkpoint.CheckpointStore."""

    def __init__(
        self, out_dir: Path, keep: int = 2, save_env_state: bool = True, save_replay: bool = True
    ):
        self.directory = Path(out_dir).absolute() / "population"
        self.save_env_state, self.save_replay = save_env_state, save_replay
        self._manager = ckpt._manager(self.directory, keep)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def save(self, state, step: int, history: list) -> None:
        items = ckpt.state_items(
            state,
            self.directory,
            "the population checkpoint",
            self.save_env_state,
            self.save_replay,
        )
        meta = ocp.args.JsonSave({"iteration": step, "history": history})
        self._manager.save(step, args=ocp.args.Composite(meta=meta, **items), force=True)
        self._manager.wait_until_finished()

    def restore(self, fresh, trainer: Trainer, seeds: Sequence[int]):
        """(state, history) of the latest step: a one-line SrsaError when it is corrupt or was
        saved by another population (shapes). What was not saved comes from `fresh`, the envs
        re-seeded from each member's seed and the iteration."""
        step = self.latest_step()
        state = ckpt.restore_state(
            self._manager, step, fresh, trainer, seeds, self.save_env_state, self.save_replay
        )
        meta = ckpt._read(
            self.directory / str(step),
            lambda: (
                self._manager.restore(
                    step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())
                ).meta
            ),
        )
        return state, list(meta.get("history", []))


def export_member_policy(state, index: int, folder: Path, meta: dict) -> None:
    """Writes member `index`'s actor, critic and normaliser to folder/policy (+ meta), whole or
    not at all (written beside it, then renamed)."""
    ckpt.write_policy(folder, ckpt._policy_tree(state, index), meta)


@dataclasses.dataclass
class PopulationSummary:
    out_dir: str
    members: list[dict]
    iterations: int
    epochs: float  # paper epochs (PAPER_EPOCH_SAMPLES samples) per member
    env_steps: int  # over all members
    wall_time_s: float
    first_iteration_s: float | None
    env_steps_per_s: float | None  # all members, after the first iteration
    history: list = dataclasses.field(default_factory=list)
    paused: bool = False  # stopped at pause_at: saved, not evaluated; resume to finish

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


# What makes a member the same one on a resume (its meta, e.g. a retrieval's scores, is only
# recorded).
IDENTITY = ("name", "seed", "task_index", "sparse_reward", "sil")


def _describe(member: MemberSpec) -> dict:
    """A member as population.json keeps it."""
    init = member.init
    return {
        "name": member.name,
        "seed": init.seed,
        "task_index": init.task_index,
        "sparse_reward": init.sparse_reward,
        "sil": init.sil,
        **member.meta,
    }


def _check_same_members(out: Path, described: list[dict]) -> None:
    """A checkpoint resumes only the population that saved it: other members (names, tasks,
    seeds, rewards, SIL) would continue its weights under the wrong names."""
    path = out / "population.json"
    if not path.is_file():
        return
    saved = read_json(path, "population record", "delete the folder to start over")
    theirs = [{k: m.get(k) for k in IDENTITY} for m in saved.get("members", [])]
    ours = [{k: m[k] for k in IDENTITY} for m in described]
    if theirs != ours:
        names = [m.get("name") for m in theirs]
        raise SrsaError(
            f"{out} holds the checkpoint of another population ({len(names)} members: "
            f"{', '.join(map(str, names[:4]))}{', ...' if len(names) > 4 else ''}): give this "
            "run another output folder, or delete that one to start over"
        )


def train_population(
    env: Env,
    config: ConfigDict,
    members: Sequence[MemberSpec],
    out_dir: str | Path,
    resume: bool = True,
    print_fn=print,
    trainer: Trainer | None = None,
    pause_at: float | None = None,
    finish_at: float | None = None,
) -> PopulationSummary:
    """Trains every member for config.total_env_steps samples each (or config.time_limit_s),
    then evaluates and exports each; resumes from <out>/population when resume is set.

    pause_at: a time.time() deadline; once an iteration ends after it, the population is saved
    and the summary returned with paused=True, nothing evaluated (the next call resumes).
    finish_at: a time.time() at which training stops early and the members are evaluated and
    exported as they are (config.time_limit_s is the same, counted from the first iteration)."""
    out = Path(out_dir).absolute()
    out.mkdir(parents=True, exist_ok=True)
    names = [m.name for m in members]
    if len(set(names)) != len(names):
        raise SrsaError(f"member names must be unique: {names}")
    trainer = trainer or compiled.trainer_for(env, config, len(members))
    layout = trainer.layout
    samples = layout.env_steps_per_iteration  # per member and iteration
    num_iterations = max(1, math.ceil(config.total_env_steps / samples))
    store = PopulationStore(
        out,
        keep=max(1, int(config.checkpoint.keep)),
        save_env_state=bool(config.checkpoint.save_env_state),
        save_replay=bool(config.checkpoint.save_replay),
    )
    interval = int(config.checkpoint.interval) or num_iterations
    fresh = trainer.init_population([m.init for m in members])
    history: list[dict] = []
    described = [_describe(m) for m in members]
    if resume and store.latest_step() is not None:
        _check_same_members(out, described)
        t_restore = time.time()
        state, history = store.restore(fresh, trainer, [m.init.seed for m in members])
        print_fn(
            f"resumed the population at iteration {int(np.asarray(state.iteration)[0, 0])} "
            f"(restored in {time.time() - t_restore:.0f} s)"
        )
    else:
        state = fresh
    atomic_write_json(out / "population.json", {"members": described, "config": config.to_dict()})
    start = int(np.asarray(state.iteration)[0, 0])
    p = len(members)
    print_fn(
        f"population of {p} x {config.num_envs} envs: {num_iterations} iterations of "
        f"{samples:,} samples a member ({samples / PAPER_EPOCH_SAMPLES:g} paper epochs each); "
        "the first iteration compiles (minutes on a CPU, 1-2 on a GPU)"
    )
    writer = tensorboard_writer(out / "tb")
    cache_before = compile_cache.counts()
    t_start = time.time()
    t_first, t_window, done_window = None, None, 0
    for iteration in range(start, num_iterations):
        state, metrics = trainer.iteration(state)
        done = iteration + 1
        is_last = done == num_iterations
        now = time.time()
        out_of_time = (bool(config.time_limit_s) and now - t_start >= config.time_limit_s) or (
            finish_at is not None and now >= finish_at
        )
        pausing = pause_at is not None and not is_last and now >= pause_at
        log_now = done % max(1, config.log_interval) == 0 or is_last or out_of_time or pausing
        if t_first is None:
            jax.block_until_ready(metrics)
            t_first = time.time() - t_start
            t_window, done_window = time.time(), 0
            log_now = True
        else:
            done_window += 1
        if log_now:
            host = jax.device_get(metrics)
            episodes = np.asarray(host["episodes"])[0]
            success = np.where(
                episodes > 0, np.asarray(host["successes"])[0] / np.maximum(episodes, 1), np.nan
            )
            now = time.time()
            rate = done_window * samples * p / max(now - t_window, 1e-9) if done_window else None
            record = {
                "iteration": done,
                "epochs": _epochs(done, samples),
                "train_success": [None if np.isnan(s) else float(s) for s in success],
                "reward_mean": [float(x) for x in np.asarray(host["reward_mean"])[0]],
            }
            for key in ("approx_kl", "clip_fraction", "value_loss", "value_mean", "grad_norm"):
                if key in host:
                    record[f"{key}_mean"] = float(np.mean(np.asarray(host[key])[0]))
            if rate:
                record["env_steps_per_s"] = rate
            history.append(record)
            parts = [f"it {done}/{num_iterations}", f"epochs {record['epochs']:.0f}"]
            if rate:
                left = (num_iterations - done) * samples * p / rate
                parts += [f"{rate:,.0f} steps/s", f"left {format_duration(left)}"]
            else:
                cache = compile_cache.describe(cache_before)
                cache = f"; {cache}" if cache else ""
                parts.append(f"first iteration {t_first:.0f} s (compile{cache})")
            if np.isfinite(success).any():
                parts.append(
                    f"train success mean {np.nanmean(success):.2f} "
                    f"min {np.nanmin(success):.2f} max {np.nanmax(success):.2f}"
                )
            parts.append(
                f"reward {np.mean(record['reward_mean']):.3f} kl {record['approx_kl_mean']:.4f} "
                f"clip {record['clip_fraction_mean']:.2f} v_loss {record['value_loss_mean']:.3g}"
            )
            print_fn("  ".join(parts))
            step = done * samples
            writer.add_scalar("population/reward_mean", float(np.mean(record["reward_mean"])), step)
            if np.isfinite(success).any():  # no episode ended yet: no success to write
                writer.add_scalar("population/train_success_mean", float(np.nanmean(success)), step)
            for name, s in zip(names, success, strict=True):
                if np.isfinite(s):
                    writer.add_scalar(f"train_success/{name}", float(s), step)
        if is_last or out_of_time or pausing or done % interval == 0:
            t_save = time.time()
            store.save(state, done, history)
            if time.time() - t_save > 5.0:  # a large population: say where the minute went
                print_fn(f"checkpoint of iteration {done} saved in {time.time() - t_save:.0f} s")
        if pausing:
            writer.close()
            epochs = _epochs(done, samples)
            print_fn(
                f"paused after iteration {done}/{num_iterations} ({epochs:.0f} epochs), saved in "
                f"{out}: the same command continues it"
            )
            wall = time.time() - t_start
            return _summary(out, [], done, samples, p, wall, t_first, history, paused=True)
        if out_of_time:
            print_fn(f"time limit reached after {done} iterations: evaluating what there is")
            break
    writer.close()
    done = int(np.asarray(state.iteration)[0, 0])
    results = _evaluate_and_export(trainer, state, members, out, config, done, print_fn)
    summary = _summary(out, results, done, samples, p, time.time() - t_start, t_first, history)
    atomic_write_json(out / "summary.json", summary.to_json())
    plot_population(history, names, out / "learning_curves.png")
    return summary


def _epochs(iterations: int, samples: int) -> float:
    """Paper epochs (PAPER_EPOCH_SAMPLES samples) of `iterations` iterations of `samples`."""
    return iterations * samples / PAPER_EPOCH_SAMPLES


def _summary(out, results, done, samples, p, wall, t_first, history, paused=False):
    steady = [r["env_steps_per_s"] for r in history if "env_steps_per_s" in r]
    return PopulationSummary(
        out_dir=str(out),
        members=results,
        iterations=done,
        epochs=_epochs(done, samples),
        env_steps=done * samples * p,
        wall_time_s=wall,
        first_iteration_s=t_first,
        env_steps_per_s=steady[-1] if steady else None,
        history=history,
        paused=paused,
    )


def plot_population(history: list[dict], names: list[str], path: Path) -> None:
    """Training success over epochs: every member when they are few, else mean, min and max."""
    rows = [r for r in history if any(s is not None for s in r["train_success"])]
    epochs = [r["epochs"] for r in rows]
    rates = np.array([[np.nan if s is None else s for s in r["train_success"]] for r in rows])
    if not rows:
        return
    if len(names) <= 8:
        series = {name: (epochs, list(rates[:, i])) for i, name in enumerate(names)}
    else:
        series = {
            f"mean of {len(names)}": (epochs, list(np.nanmean(rates, axis=1))),
            "min": (epochs, list(np.nanmin(rates, axis=1))),
            "max": (epochs, list(np.nanmax(rates, axis=1))),
        }
    plot_success_curves(series, "epochs (256 x 32 samples)", path)


def _evaluate_and_export(trainer, state, members, out, config, done, print_fn) -> list[dict]:
    episodes = int(config.eval.episodes)
    results = []
    evals = [None] * len(members)
    if episodes > 0:
        print_fn(f"evaluating {len(members)} members, {episodes} deterministic episodes each")
        evaluate = compiled.evaluator_for(
            make_population_evaluator,
            trainer.raw_env,
            episodes,
            trainer.episode_length,
            config.success_key,
        )
        policies = population_policies(state)
        t_eval = time.time()
        evals = evaluate(policies, state.settings.task_index[0], config.seed + 7919 * done)
        print_fn(f"evaluated in {time.time() - t_eval:.0f} s (with its compile)")
    t_export = time.time()
    samples = trainer.layout.env_steps_per_iteration
    # one device-to-host copy of every member's policy, not one of the whole population a member
    state = state.replace(
        params=jax.device_get(state.params), normalizer=jax.device_get(state.normalizer)
    )
    for i, m in enumerate(members):
        metrics = {"iteration": done, "env_steps": done * samples}
        if evals[i] is not None:
            metrics["success_rate"] = evals[i]["success_rate"]
        export_member_policy(
            state, i, out / "members" / m.name, {**m.meta, "name": m.name, "metrics": metrics}
        )
        results.append(
            {
                "name": m.name,
                "seed": m.init.seed,
                "task_index": m.init.task_index,
                "eval": evals[i],
                "policy": str(out / "members" / m.name),
                **m.meta,
            }
        )
    print_fn(f"exported {len(members)} policies in {time.time() - t_export:.0f} s")
    return results
