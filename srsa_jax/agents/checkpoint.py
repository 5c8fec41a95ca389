"""Orbax checkpoints of training runs and deployable policies.

Layout of a run directory:

    <out>/config.json                 learner config, env facts, network sizes
    <out>/checkpoints/<iteration>/    the last `keep` checkpoints (orbax, atomic: a step folder
        state/                        exists only once complete)
        policy/                       actor, critic and normaliser (what --init and the library use)
        meta/metadata                 JSON: sizes, config, metrics, history up to this iteration
    <out>/best/<iteration>/           policy + meta of the best checkpoint by success rate

Resume (`--resume`) restores the whole `TrainingState` of the latest checkpoint: parameters,
optimiser states, normaliser, RNG keys, iteration count, and, by default, the env states, LSTM
carries, episode rings and SIL replay, so the next iteration is the one an uninterrupted run would
have done. With checkpoint.save_env_state=False the env is re-seeded instead (a fresh reset from
a key derived from the seed and the iteration, zero carries, an emptied episode ring, each
member's curriculum band kept): smaller checkpoints, the same learning state, but not the same
random stream. With
checkpoint.save_replay=False the replay restarts empty. A resume needs the same device count.

Paths are made absolute here (orbax refuses relative ones). A checkpoint that cannot be read back
whole (truncated, half-copied) is one SrsaError naming it; a resume whose config does not fit the
checkpoint names the first differing array instead.
"""

import dataclasses
import json
import logging
import math
import shutil
import sys
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from brax.training import types as brax_types
from brax.training.acme import running_statistics

from srsa_jax.agents import networks, wrappers
from srsa_jax.agents.networks import AgentParams, PolicyParams
from srsa_jax.errors import SrsaError
from srsa_jax.io import corrupt_file_error, read_json, restore_tree_on_host

POLICY_FORMAT = "srsa_jax.policy/1"
CORRUPT_FIX = "delete that step folder (an earlier checkpoint, if any, is then used) or retrain"


def _from_orbax(exc: BaseException | None) -> bool:
    """Whether `exc` was raised inside orbax or tensorstore (or by asyncio after their loop
    closed): leftovers of a failed read whose own error is reported."""
    if exc is None:
        return False
    if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
        return True
    if "tensorstore" in str(exc).lower():
        return True
    tb = exc.__traceback__
    while tb is not None:
        name = tb.tb_frame.f_code.co_filename
        if "/orbax/" in name or "/tensorstore/" in name:
            return True
        tb = tb.tb_next
    return False


class _OrbaxNoiseFilter(logging.Filter):
    """Drops orbax's absl INFO/WARNING records ("Metadata file does not exist" and the like) and
    asyncio's "Task exception was never retrieved" for orbax's own tasks."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.name == "absl":
            return record.levelno >= logging.ERROR or "orbax" not in record.pathname
        return not (record.exc_info and _from_orbax(record.exc_info[1]))


def _quiet_unraisable(previous):
    """A sys.unraisablehook that drops what a failed orbax read leaves behind (tensorstore
    callbacks into its closed asyncio loop, its coroutines closed mid-read); anything else goes
    to the previous hook."""

    def hook(unraisable):
        if not _from_orbax(unraisable.exc_value):
            previous(unraisable)

    hook.srsa_quiet = True
    return hook


for _logger in ("absl", "asyncio"):
    logging.getLogger(_logger).addFilter(_OrbaxNoiseFilter())
if not getattr(sys.unraisablehook, "srsa_quiet", False):
    sys.unraisablehook = _quiet_unraisable(sys.unraisablehook)


def normalizer_to_dict(normalizer) -> dict:
    return {
        "mean": normalizer.mean,
        "std": normalizer.std,
        "summed_variance": normalizer.summed_variance,
        "count_hi": normalizer.count.hi,
        "count_lo": normalizer.count.lo,
    }


def normalizer_from_dict(d: dict) -> running_statistics.RunningStatisticsState:
    return running_statistics.RunningStatisticsState(
        count=brax_types.UInt64(hi=np.asarray(d["count_hi"]), lo=np.asarray(d["count_lo"])),
        mean=d["mean"],
        summed_variance=d["summed_variance"],
        std=d["std"],
        std_eps=np.float32(0.0),
    )


@dataclasses.dataclass(frozen=True)
class AgentBundle:
    params: AgentParams
    normalizer: running_statistics.RunningStatisticsState
    meta: dict


def _manager(directory: Path, keep: int) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, create=True, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager(directory, options=options)


def _to_host(tree):
    return jax.tree.map(np.asarray, jax.device_get(tree))


def _placeholder_empty(tree):
    """Orbax cannot save zero-size arrays (mjx.Data has some): store a 1-element stand-in; the
    real empty array comes back from a fresh state on restore."""
    return jax.tree.map(lambda x: np.zeros((1,), x.dtype) if np.size(x) == 0 else x, tree)


def _restore_empty(restored, reference):
    return jax.tree.map(lambda r, f: f if np.size(f) == 0 else r, restored, reference)


class CheckpointStore:
    """The checkpoints of one run: the last `keep` full states plus the best policy."""

    def __init__(
        self,
        out_dir: str | Path,
        keep: int = 3,
        save_env_state: bool = True,
        save_replay: bool = True,
    ):
        self.out_dir = Path(out_dir).absolute()  # orbax refuses relative paths
        self.save_env_state = save_env_state
        self.save_replay = save_replay
        self.directory = self.out_dir / "checkpoints"
        self.best_directory = self.out_dir / "best"
        self._manager = _manager(self.directory, keep)
        self._best = _manager(self.best_directory, 1)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def latest_path(self) -> str | None:
        step = self.latest_step()
        return None if step is None else str(self.directory / str(step))

    def best_path(self) -> str | None:
        step = self._best.latest_step()
        return None if step is None else str(self.best_directory / str(step))

    def best_success(self) -> float | None:
        path = self.best_path()
        if path is None:
            return None
        return read_meta(Path(path)).get("metrics", {}).get("success_rate")

    @property
    def _saving(self) -> tuple[bool, bool]:
        return self.save_env_state, self.save_replay

    def save(self, state, step: int, meta: dict, history: list) -> bool:
        """Saves the state at `step`; also as the best policy if meta["metrics"]["success_rate"]
        is the best so far. Returns whether it was the best."""
        items = state_items(state, self.directory, "checkpoint", *self._saving)
        policy = _policy_tree(state)
        lstm_size = networks.lstm_size_of(policy["actor"])
        meta = {**meta, "format": POLICY_FORMAT, "lstm_size": lstm_size}
        full_meta = {**meta, "history": history}
        self._manager.save(
            step,
            args=ocp.args.Composite(
                policy=ocp.args.StandardSave(policy),
                meta=ocp.args.JsonSave(_jsonable(full_meta)),
                **items,
            ),
            force=True,
        )
        self._manager.wait_until_finished()
        success = meta.get("metrics", {}).get("success_rate")
        best = self.best_success()
        improved = (
            success is not None
            and math.isfinite(success)
            and (best is None or success > best or self._best.latest_step() is None)
        )
        if improved:
            self._best.save(
                step,
                args=ocp.args.Composite(
                    policy=ocp.args.StandardSave(policy),
                    meta=ocp.args.JsonSave(_jsonable(meta)),
                ),
                force=True,
            )
            self._best.wait_until_finished()
        return improved

    def restore_training(self, trainer, seed: int):
        """(TrainingState, history, best success) of the latest checkpoint; parts that were not
        saved come from a fresh init (env re-seeded from `seed` and the iteration)."""
        step = self.latest_step()
        step_dir = self.directory / str(step)
        fresh = trainer.init_state(seed)
        restored = restore_state(self._manager, step, fresh, trainer, [seed], *self._saving)
        meta = read_meta(step_dir)
        return restored, list(meta.get("history", [])), self.best_success()


def saved_part(state, save_env_state: bool = True, save_replay: bool = True):
    """What a checkpoint stores of a TrainingState: all of it, or without the env states, LSTM
    carries and episode ring (most of a member's state at 256 envs; `restore_state` re-seeds
    them) and/or without the SIL replay."""
    if not save_env_state:
        state = state.replace(env_state=None, carry=None, episode_start=None, ring=None)
    if not save_replay:
        state = state.replace(replay=None)
    return state


def state_items(state, directory: Path, what: str, save_env_state: bool, save_replay: bool):
    """The checkpoint items of a TrainingState: its `saved_part` and, when the env state is left
    out, each member's curriculum band [D, P, 2] that lives in it. One-line SrsaError first when
    they cannot fit the disk at `directory`."""
    saved = saved_part(state, save_env_state, save_replay)
    check_disk_space(directory, saved, what)
    items = {"state": ocp.args.StandardSave(_placeholder_empty(_to_host(saved)))}
    if not save_env_state and wrappers.CURRICULUM_KEY in state.env_state.info:
        band = np.asarray(jax.device_get(wrappers.member_bands(state.env_state)))
        items["curriculum"] = ocp.args.StandardSave({"band": band})
    return items


def restore_state(manager, step: int, fresh, trainer, seeds, save_env_state, save_replay):
    """The TrainingState that `state_items` saved at `step`, made whole: the parts left out come
    from `fresh`, the envs re-seeded from `seeds` and the iteration in each member's saved
    curriculum band; placed as `fresh` is, so the compiled iteration is reused. A checkpoint
    that is corrupt or does not fit `fresh` (shapes) is one SrsaError."""
    step_dir = Path(manager.directory) / str(step)
    reference = _to_host(saved_part(fresh, save_env_state, save_replay))
    target = _placeholder_empty(reference)
    _check_saved_layout(step_dir / "state", target)
    restored = _read(
        step_dir,
        lambda: (
            manager.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target))
            ).state
        ),
    )
    restored = _restore_empty(restored, reference)
    if not save_env_state:
        band = None
        if (step_dir / "curriculum").exists():
            shape = np.shape(wrappers.member_bands(fresh.env_state))
            item = {"band": np.zeros(shape, np.float32)}
            band = _read(
                step_dir,
                lambda: manager.restore(
                    step, args=ocp.args.Composite(curriculum=ocp.args.StandardRestore(item))
                ).curriculum["band"],
            )
        iteration = int(np.asarray(restored.iteration)[0, 0])
        restored = restored.replace(
            env_state=fresh.env_state,
            carry=fresh.carry,
            episode_start=fresh.episode_start,
            ring=fresh.ring,
        )
        band = None if band is None else jnp.asarray(band)
        restored = trainer.reseed_envs(restored, seeds, iteration, band=band)
    if not save_replay:
        restored = restored.replace(replay=fresh.replay)
    return jax.tree.map(lambda x, ref: jax.device_put(x, ref.sharding), restored, fresh)


def check_disk_space(directory: Path, tree, what: str) -> None:
    """SrsaError before a save that cannot fit: `tree`'s bytes against the free space where
    `directory` is (a full disk mid-save leaves a half-written step and a wall of tracebacks)."""
    need = sum(int(getattr(x, "nbytes", 0)) for x in jax.tree.leaves(tree))
    where = Path(directory)
    while not where.exists():
        where = where.parent
    free = shutil.disk_usage(where).free
    if free < need + (256 << 20):
        raise SrsaError(
            f"{what} in {directory} needs about {need / 1e9:.1f} GB and the disk has "
            f"{free / 1e9:.1f} GB free: free space, or save less (checkpoint.keep=1, "
            "checkpoint.save_env_state=False)"
        )


def _policy_tree(state, member: int = 0) -> dict:
    """Actor, critic and normaliser of one population member (a solo run's is member 0)."""
    params = jax.tree.map(lambda x: np.asarray(x[0, member]), jax.device_get(state.params))
    normalizer = jax.tree.map(lambda x: np.asarray(x[0, member]), jax.device_get(state.normalizer))
    return {
        "actor": params.actor,
        "critic": params.critic,
        "normalizer": normalizer_to_dict(normalizer),
    }


def _jsonable(obj: Any):
    return json.loads(json.dumps(obj, default=_json_default))


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, tuple | Path):
        return list(obj) if isinstance(obj, tuple) else str(obj)
    return str(obj)


def _read(step_dir: Path, restore):
    """`restore()`, with any failure to read the checkpoint at `step_dir` as one SrsaError."""
    try:
        return restore()
    except SrsaError:
        raise
    except Exception as err:  # tensorstore and orbax raise ValueError, OSError, KeyError, ...
        raise corrupt_file_error(step_dir, "checkpoint", err, CORRUPT_FIX) from None


def _leaf_name(path) -> str:
    parts = []
    for key in path:
        for attr in ("key", "name", "idx"):
            if hasattr(key, attr):
                parts.append(str(getattr(key, attr)))
                break
    return ".".join(parts)


def _check_saved_layout(item_dir: Path, target) -> None:
    """SrsaError naming the first array whose presence or shape differs between the checkpoint's
    own metadata and `target` (the state this run's config builds). Read failures of the
    metadata itself are corruption, not a mismatch."""
    metadata = _read(item_dir.parent, lambda: ocp.StandardCheckpointer().metadata(item_dir))
    tree = getattr(metadata, "item_metadata", metadata)
    saved = {
        _leaf_name(k): tuple(getattr(v, "shape", ()) or ())
        for k, v in jax.tree_util.tree_leaves_with_path(tree)
    }
    wanted = {
        _leaf_name(k): tuple(np.shape(v)) for k, v in jax.tree_util.tree_leaves_with_path(target)
    }
    for name, shape in wanted.items():
        have = saved.get(name)
        if have is None or have != shape:
            found = "is missing" if have is None else f"has shape {have}, this run needs {shape}"
            raise SrsaError(
                f"checkpoint {item_dir.parent} does not match this run: array {name} {found}; "
                "resume with the config (and device count) it was saved with"
            )
    extra = sorted(set(saved) - set(wanted))
    if extra:
        raise SrsaError(
            f"checkpoint {item_dir.parent} does not match this run: it has arrays this run lacks "
            f"({', '.join(extra[:3])}); resume with the config it was saved with"
        )


def read_meta(step_dir: Path) -> dict:
    """The JSON metadata beside a checkpoint ({} if it has none)."""
    path = Path(step_dir) / "meta" / "metadata"
    if not path.exists():
        return {}
    return read_json(path, "checkpoint metadata", CORRUPT_FIX)


def resolve_policy_dir(path: str | Path) -> Path:
    """A step folder holding `policy/` from a step folder, a manager folder or a run folder
    (the run's best checkpoint, else its latest), as an absolute path (orbax needs one)."""
    path = Path(path).absolute()
    if (path / "policy").is_dir():
        return path
    for sub in ("best", "checkpoints", "."):
        folder = path / sub
        if not folder.is_dir():
            continue
        steps = sorted(
            int(p.name) for p in folder.iterdir() if p.name.isdigit() and (p / "policy").is_dir()
        )
        if steps:
            return folder / str(steps[-1])
    raise SrsaError(
        f"no policy checkpoint at {path}: pass a run folder (with best/ or checkpoints/), "
        "a checkpoints folder, or one checkpoint step folder"
    )


def write_policy(folder: str | Path, tree: dict, meta: dict) -> None:
    """Writes a policy tree {actor, critic, normalizer} to folder/policy and its meta, whole or
    not at all (written beside it, then renamed): the folder load_agent_bundle reads."""
    folder = Path(folder).absolute()
    tmp = folder.with_name(folder.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    saver = ocp.StandardCheckpointer()
    saver.save(tmp / "policy", tree)
    saver.wait_until_finished()
    saver.close()
    full = {**meta, "format": POLICY_FORMAT, "lstm_size": networks.lstm_size_of(tree["actor"])}
    (tmp / "meta").mkdir(parents=True, exist_ok=True)
    (tmp / "meta" / "metadata").write_text(json.dumps(_jsonable(full)))
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)


def load_agent_bundle(path: str | Path) -> AgentBundle:
    """Actor, critic and normaliser of a saved policy (no training script needed)."""
    step_dir = resolve_policy_dir(path)
    tree = _read(step_dir, lambda: restore_tree_on_host(step_dir / "policy"))
    missing = {"actor", "critic", "normalizer"} - set(tree if isinstance(tree, dict) else ())
    if missing:
        raise corrupt_file_error(
            step_dir, "checkpoint", f"no {', '.join(sorted(missing))} in policy/", CORRUPT_FIX
        )
    tree = jax.tree.map(jnp.asarray, tree)
    params = AgentParams(actor=tree["actor"], critic=tree["critic"])
    return AgentBundle(params, normalizer_from_dict(tree["normalizer"]), read_meta(step_dir))


def load_policy_params(path: str | Path) -> PolicyParams:
    """The deployable `PolicyParams` of a saved policy (stack several with jax.tree.map)."""
    bundle = load_agent_bundle(path)
    return networks.policy_params_from(bundle.params, bundle.normalizer)


def load_policy(path: str | Path):
    """(inference function, meta): fn(carry, obs_state [B, Da], episode_start [B]) ->
    (carry, action [B, A]), jitted and deterministic; start with
    networks.init_policy_carry(B, meta["lstm_size"])."""
    policy_params = load_policy_params(path)
    meta = dict(read_meta(resolve_policy_dir(path)))
    meta.setdefault("lstm_size", networks.lstm_size_of(policy_params.actor))

    @jax.jit
    def infer(carry, obs_state, episode_start):
        return networks.policy_step(policy_params, carry, obs_state, episode_start)

    return infer, meta


def check_shapes(expected, got, what: str) -> None:
    """SrsaError naming the first parameter whose presence or shape differs."""
    exp = {
        jax.tree_util.keystr(k): np.shape(v)
        for k, v in jax.tree_util.tree_leaves_with_path(expected)
    }
    have = {
        jax.tree_util.keystr(k): np.shape(v) for k, v in jax.tree_util.tree_leaves_with_path(got)
    }
    for name, shape in exp.items():
        if name not in have:
            raise SrsaError(
                f"{what}: parameter {name} (shape {shape}) is missing from the checkpoint"
            )
        if tuple(have[name]) != tuple(shape):
            raise SrsaError(
                f"{what}: parameter {name} has shape {tuple(have[name])} in the checkpoint but "
                f"this network needs {tuple(shape)}; check the task's observation/action sizes "
                "and network.* settings"
            )
    extra = sorted(set(have) - set(exp))
    if extra:
        raise SrsaError(f"{what}: checkpoint has parameters this network lacks: {extra[:3]}")
