"""Benchmark of the transfer matrix: pairs x episodes per second on whatever backend jax has.

    python -m srsa_jax.tools.transfer_bench --sources 10 --targets 10 --episodes 64 --chunk 16384

Sources are randomly initialised policies of the learner's real network (default sizes), targets
the first T tasks of a task set on the real insertion env. Prints one summary line, then one JSON
line. The issue's target: 100 x 100 pairs x 1000 episodes of 128 steps within one hour on one
H100, i.e. at least 2,778 pair-episodes per second.
"""

import argparse
import functools
import json
import time

import srsa_jax  # noqa: F401  (XLA flags before jax)
from srsa_jax.config import add_override_option
from srsa_jax.errors import SrsaError

TARGET_EPISODES = 100 * 100 * 1000
TARGET_SECONDS = 3600.0


def random_sources(
    count: int, target_ids, obs_size: int, action_size: int, lstm_size: int, hidden_sizes, seed: int
):
    import jax

    from srsa_jax.agents import networks
    from srsa_jax.transfer import Source

    sources = []
    for i in range(count):
        agent = networks.init_agent_params(
            jax.random.fold_in(jax.random.PRNGKey(seed), i),
            obs_size,
            1,
            action_size,
            lstm_size=lstm_size,
            actor_hidden_sizes=hidden_sizes,
            critic_hidden_sizes=(1,),
        )
        normalizer = networks.sub_normalizer(networks.init_normalizer(obs_size, 1), "state")
        params = networks.PolicyParams(normalizer=normalizer, actor=agent.actor)
        sources.append(Source(f"random-{i}-on-{target_ids[i % len(target_ids)]}", params))
    return sources


@functools.cache
def scripted_policy_fns(action_scale_pos: float, action_scale_rot: float):
    """The scripted insertion (envs.scripted) as a transfer policy; its parameter is the lateral
    gain, so that each source is a different controller. Sources that insert, as trained
    specialists do, take the seated-plug contacts that random networks never reach."""
    import types

    import jax.numpy as jnp

    from envs import scripted
    from srsa_jax.transfer import PolicyFns

    env = types.SimpleNamespace(
        config=types.SimpleNamespace(
            action_scale_pos=action_scale_pos, action_scale_rot=action_scale_rot
        )
    )

    def step(lateral_gain, carry, obs, episode_start):
        state = types.SimpleNamespace(obs={"state": obs})
        return carry, scripted.scripted_insertion_action(env, state, lateral_gain=lateral_gain)

    return PolicyFns(step=step, init_carry=lambda params, batch: jnp.zeros((batch,)))


def scripted_sources(count: int, target_ids):
    """`count` scripted insertions with lateral gains spread over 0.5-1.5x the default."""
    import numpy as np

    from envs import scripted
    from srsa_jax.transfer import Source

    gains = scripted.LATERAL_GAIN * np.linspace(0.5, 1.5, count, dtype=np.float32)
    return [
        Source(f"scripted-{i}-on-{target_ids[i % len(target_ids)]}", np.float32(gain))
        for i, gain in enumerate(gains)
    ]


def _commit() -> str:
    from srsa_jax.library import code_version

    return code_version()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m srsa_jax.tools.transfer_bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--sources", type=int, default=10)
    parser.add_argument("--targets", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=64, help="episodes per pair")
    parser.add_argument("--chunk", type=int, default=16384, help="env slots per chunk")
    parser.add_argument("--task-set", default="procedural")
    parser.add_argument(
        "--episode-length",
        type=int,
        default=None,
        help="override the env's episode length (default: the env's, 128)",
    )
    parser.add_argument("--lstm-size", type=int, default=256)
    parser.add_argument("--hidden", default="256,128,64", help="actor MLP sizes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--policy",
        choices=("random", "scripted"),
        default="random",
        help="random: randomly initialised networks of the learner's sizes (plugs seldom reach "
        "the socket); scripted: the scripted insertion at spread gains (plugs go in, as "
        "specialists' do)",
    )
    parser.add_argument(
        "--full-episodes",
        action="store_true",
        help="every episode to its time limit (default: episodes end at success, as in "
        "srsa transfer-matrix)",
    )
    add_override_option(parser, "--env-set", "env config")
    args = parser.parse_args(argv)

    import jax

    from envs import make_env
    from envs.insertion import default_config as env_default_config
    from srsa_jax.config import apply_overrides
    from srsa_jax.tasks import task_set
    from srsa_jax.transfer import TransferConfig, evaluate_transfer, slot_utilisation

    all_ids = task_set(args.task_set)
    if args.targets > len(all_ids):
        raise SrsaError(
            f"--targets {args.targets}: task set {args.task_set} has {len(all_ids)} tasks; "
            "ask for at most that many"
        )
    target_ids = all_ids[: args.targets]
    env_config = apply_overrides(env_default_config(), args.env_set)
    if args.episode_length is not None:
        env_config.episode_length = args.episode_length
    built = time.perf_counter()
    env = make_env(target_ids, env_config)
    build_s = time.perf_counter() - built
    hidden = tuple(int(h) for h in args.hidden.split(",") if h)
    if args.policy == "scripted":
        sources = scripted_sources(args.sources, target_ids)
        policy = scripted_policy_fns(env_config.action_scale_pos, env_config.action_scale_rot)
    else:
        sources = random_sources(
            args.sources,
            target_ids,
            env.observation_size["state"][0],
            env.action_size,
            args.lstm_size,
            hidden,
            args.seed,
        )
        policy = None  # the learner's network

    class _WarmedUp(Exception):
        pass

    def stop_after_first_chunk(chunk_number, partial):
        raise _WarmedUp

    config = TransferConfig(
        args.episodes,
        args.seed,
        args.chunk,
        write_outputs=False,
        stop_at_success=not args.full_episodes,
    )
    matrix = functools.partial(evaluate_transfer, sources, target_ids, env, config, policy=policy)
    # Warm-up: the first chunk compiles the rollout (cached per env), then the timed run.
    warm_start = time.perf_counter()
    try:
        matrix(on_chunk=stop_after_first_chunk)
    except _WarmedUp:
        pass
    first_chunk_s = time.perf_counter() - warm_start
    progress = []
    result = matrix(progress=progress.append)
    steady = result.episodes_per_s
    layout = result.layout
    utilisation = slot_utilisation(args.sources, args.targets, args.episodes, layout)
    length = int(env_config.episode_length)
    hours = TARGET_EPISODES / steady / 3600.0 if steady > 0 else float("inf")
    device = jax.devices()[0]
    record = {
        "bench": "transfer_matrix",
        "backend": jax.default_backend(),
        "device": getattr(device, "device_kind", str(device)),
        "devices": jax.device_count(),
        "sources": args.sources,
        "policy": args.policy,
        "targets": args.targets,
        "episodes": args.episodes,
        "episode_length": length,
        "chunk": args.chunk,
        "chunks": len(progress),
        "chunk_slots": layout.size,
        "queue_per_source": layout.queue,
        "episodes_end_at_success": not args.full_episodes,
        # Below 1, padded slots ran too: a run of another shape gets another rate.
        "slot_utilisation": round(utilisation, 4),
        "env_build_s": round(build_s, 2),
        "compile_and_first_chunk_s": round(first_chunk_s, 2),
        "wall_s": round(result.wall_s, 2),
        "pair_episodes_per_s": round(steady, 2),
        # Of full-length episodes: where episodes end at success, fewer steps ran.
        "policy_steps_per_s": round(steady * length, 1),
        "projected_hours_100x100x1000": round(hours, 3),
        "meets_one_hour_target": bool(hours <= 1.0),
        "mean_success": float(result.success_sum.sum() / max(result.counts.sum(), 1)),
        "commit": _commit(),
    }
    print(
        f"transfer matrix {args.sources} {args.policy} x {args.targets} pairs x "
        f"{args.episodes} episodes of up to {length} steps"
        f"{' (ending at success)' if not args.full_episodes else ''} on {record['devices']} "
        f"{record['device']}: {steady:,.1f} pair-episodes/s steady, success "
        f"{record['mean_success']:.2f}, {len(progress)} chunks of {layout.size} slots x "
        f"{layout.queue} episodes a row ({utilisation:.0%} of them used), "
        f"compile + first chunk {first_chunk_s:.1f} s, timed run {result.wall_s:.1f} s; "
        f"100 x 100 x 1000 would take {hours:.2f} h"
    )
    print(json.dumps(record))
    return 0


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m srsa_jax.tools.transfer_bench")
