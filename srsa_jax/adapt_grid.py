"""An adaptation grid (targets x seeds x methods x rewards) trained as one population.

Methods (seed Tables 2-3, Fig. 16/17): `srsa` (the retrieved skill fine-tuned with SIL),
`srsa-nosil` (the retrieved skill, PPO alone), `srsa-noretr` (a random policy with SIL) and
`automate` (a random policy, PPO alone). Rewards: `dense` (the env's keypoint reward), `automate`
(AutoMate's reward and curriculum, envs.rewards) and `sparse` (1 at the step success latches, on
either); the env reward is one for the whole population (`env_reward`). Every cell is a member
of one population: one compile, one program, each cell with its own parameters, replay and seed.
Results per cell are `adapt.AdaptResult`s, in <out>/grid.json.
"""

import dataclasses
import itertools
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from ml_collections import ConfigDict

from srsa_jax.adapt import NO_RETRIEVAL, AdaptResult, Retriever, retrieve_source
from srsa_jax.agents import checkpoint as ckpt
from srsa_jax.agents.config import PAPER_EPOCH_SAMPLES
from srsa_jax.agents.population import MemberSpec, train_population
from srsa_jax.agents.trainer import MemberInit
from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_json

# method -> (retrieve a skill, SIL on), and the seed's name of the variant
METHODS = {
    "srsa": (True, True, "SRSA"),
    "srsa-nosil": (True, False, "SRSA-noSIL"),
    "srsa-noretr": (False, True, "SRSA-noRetr"),
    "automate": (False, False, "AutoMate"),
}
REWARDS = ("dense", "sparse", "automate")


def method_of(retrieve: bool, sil: bool) -> str:
    """The grid method that retrieves a skill or not, with SIL or not (METHODS inverted)."""
    return next(m for m, (r, s, _) in METHODS.items() if (r, s) == (bool(retrieve), bool(sil)))


@dataclasses.dataclass(frozen=True)
class Cell:
    target_id: str
    seed: int
    method: str
    reward: str

    @property
    def name(self) -> str:
        return f"{self.target_id}.{self.method}.{self.reward}.s{self.seed}"


def grid_cells(targets, seeds, methods, rewards) -> list[Cell]:
    for method in methods:
        if method not in METHODS:
            raise SrsaError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    for reward in rewards:
        if reward not in REWARDS:
            raise SrsaError(f"unknown reward {reward!r}; choose from {', '.join(REWARDS)}")
    env_reward(rewards)
    return [Cell(*c) for c in itertools.product(targets, seeds, methods, rewards)]


def env_reward(rewards: Sequence[str]) -> str:
    """The env reward of a population over `rewards`: automate if asked, else dense (sparse
    members replace it with their success); dense and automate need two populations."""
    if "dense" in rewards and "automate" in rewards:
        raise SrsaError(
            "--rewards dense,automate: a population has one env reward; run dense and automate "
            "as two grids (sparse goes with either)"
        )
    return "automate" if "automate" in rewards else "dense"


def grid_members(
    cells: Sequence[Cell],
    library,
    target_index: Mapping[str, int],
    retriever: Retriever | None,
    retrieval_method: str = "srsa",
    source_ids: Sequence[str] | None = None,
) -> list[MemberSpec]:
    """One population member per cell: its task, seed, initial policy (the retrieved skill or
    none), SIL switch and reward mode; meta holds the retrieval for the results."""
    retrievals, bundles, members = {}, {}, []
    for cell in cells:
        retrieve, sil, _ = METHODS[cell.method]
        method = retrieval_method if retrieve else NO_RETRIEVAL
        key = (cell.target_id, method)
        if key not in retrievals:
            retrievals[key] = retrieve_source(
                library, cell.target_id, method, retriever, source_ids
            )
        chosen = retrievals[key]
        params = normalizer = None
        if chosen.source_id is not None:
            if chosen.source_id not in bundles:
                path = library.get(chosen.source_id).checkpoint_path
                bundles[chosen.source_id] = ckpt.load_agent_bundle(path)
            bundle = bundles[chosen.source_id]
            params, normalizer = bundle.params, bundle.normalizer
        init = MemberInit(
            seed=cell.seed,
            task_index=target_index[cell.target_id],
            params=params,
            normalizer=normalizer,
            sparse_reward=cell.reward == "sparse",
            sil=sil,
        )
        meta = {"target_id": cell.target_id, "method": cell.method, "reward": cell.reward}
        members.append(MemberSpec(cell.name, init, {**meta, "retrieval": chosen.to_json()}))
    return members


def adapt_grid(
    library,
    cells: Sequence[Cell],
    env,
    config: ConfigDict,
    out_dir: str | Path,
    *,
    target_index: Mapping[str, int],
    retriever: Retriever | None = None,
    retrieval_method: str = "srsa",
    source_ids: Sequence[str] | None = None,
    print_fn=print,
    pause_at: float | None = None,
) -> list[AdaptResult] | None:
    """Trains every cell of the grid for config.total_env_steps samples as one population
    (resumable in out_dir) and returns one AdaptResult per cell (also in <out>/grid.json), or
    None when it paused at `pause_at` (a time.time(); saved, not evaluated: call again)."""
    started = time.time()
    members = grid_members(cells, library, target_index, retriever, retrieval_method, source_ids)
    summary = train_population(
        env, config, members, out_dir, resume=True, print_fn=print_fn, pause_at=pause_at
    )
    if summary.paused:
        return None
    results = grid_results(cells, members, summary, config, out_dir, started)
    atomic_write_json(Path(out_dir) / "grid.json", [r.to_json() for r in results])
    return results


def grid_results(
    cells: Sequence[Cell], members: Sequence[MemberSpec], summary, config, out_dir, started: float
) -> list[AdaptResult]:
    """One AdaptResult per cell of a finished population (members in the order of `cells`)."""
    samples = config.num_envs * config.ppo.horizon  # a member's samples an iteration
    results = []
    for i, (cell, spec, member) in enumerate(zip(cells, members, summary.members, strict=True)):
        curve = [
            {
                "epoch": r["epochs"],
                "env_steps": r["iteration"] * samples,
                "train_success": r["train_success"][i],
            }
            for r in summary.history
            if r["train_success"][i] is not None
        ]
        evaluation = member["eval"] or {}
        _, sil, variant = METHODS[cell.method]
        results.append(
            AdaptResult(
                target_id=cell.target_id,
                variant=variant,
                method=spec.meta["retrieval"]["method"],
                sil=sil,
                seed=cell.seed,
                reward_mode=cell.reward,
                retrieval=spec.meta["retrieval"],
                zero_shot_success=None,
                curve=curve,
                epochs=int(round(summary.epochs)),
                env_steps=summary.env_steps // len(cells),
                final_eval_success=evaluation.get("success_rate"),
                best_success=evaluation.get("success_rate"),
                best_checkpoint=member["policy"],
                out_dir=str(out_dir),
                wall_time_s=time.time() - started,
                config={"cell": dataclasses.asdict(cell), "samples_per_epoch": PAPER_EPOCH_SAMPLES},
            )
        )
    return results
