"""`srsa cluster`: write job lists, run them over Ray, merge transfer-matrix shards."""

import argparse
import json
import sys
from pathlib import Path

from srsa_jax.errors import SrsaError


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "cluster", help="fan independent jobs out over a Ray cluster (docs/multi-gpu.md)"
    )
    commands = parser.add_subparsers(dest="cluster_command", required=True)

    run = commands.add_parser("run", help="run a jobs file, one Ray task per job")
    run.add_argument("--jobs", type=Path, required=True, help="JSON list of jobs")
    run.add_argument(
        "--address", default=None, help="Ray cluster (auto, host:6379, ray://...); default local"
    )
    run.add_argument("--num-cpus", type=int, default=None, help="CPUs of a local Ray")
    run.add_argument("--num-gpus", type=int, default=None, help="GPUs of a local Ray")
    run.add_argument("--logs", type=Path, default=None, help="per-job logs + results.json here")
    run.add_argument("--retries", type=int, default=0, help="reruns of a job whose worker died")
    run.set_defaults(func=run_run)

    jobs = commands.add_parser("jobs", help="write a jobs file for a common fan-out")
    kinds = jobs.add_subparsers(dest="jobs_kind", required=True)

    specialists = kinds.add_parser("specialists", help="one `srsa train` per task")
    specialists.add_argument("--tasks", required=True, help="task set or ids a,b,c")
    specialists.add_argument("--runs", type=Path, default=Path("runs"), help="runs/<task>")
    specialists.add_argument("--preset", default="gpu")
    specialists.add_argument("--seed", type=int, default=None)
    specialists.add_argument("--automate-dir", default=None)
    _output(specialists)
    specialists.set_defaults(func=run_specialists)

    transfer = kinds.add_parser("transfer", help="the transfer matrix split by source rows")
    transfer.add_argument("--library", type=Path, default=Path("library"))
    transfer.add_argument("--targets", required=True, help="target task set or ids a,b,c")
    transfer.add_argument("--sources", default=None, help="source ids (default: the library's)")
    transfer.add_argument("--shards", type=int, required=True)
    transfer.add_argument("--shard-root", type=Path, required=True, help="shard-k/ go here")
    transfer.add_argument("--episodes", type=int, default=1000)
    transfer.add_argument("--seed", type=int, default=0)
    transfer.add_argument("--chunk", type=int, default=None)
    transfer.add_argument("--automate-dir", default=None)
    _output(transfer)
    transfer.set_defaults(func=run_transfer)

    seeds = kinds.add_parser(
        "seeds", help="one command per seed: srsa cluster jobs seeds --seeds 0,1 -- CMD {seed}"
    )
    seeds.add_argument("--name", required=True)
    seeds.add_argument("--seeds", required=True, help="comma-separated seeds")
    seeds.add_argument("--num-gpus", type=float, default=0.0)
    _output(seeds)
    seeds.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command")
    seeds.set_defaults(func=run_seeds)

    merge = commands.add_parser("merge-transfer", help="join transfer-matrix shards into one")
    merge.add_argument("shards", nargs="+", type=Path, help="shard directories, in row order")
    merge.add_argument("--out", type=Path, required=True)
    merge.set_defaults(func=run_merge)


def _output(parser) -> None:
    parser.add_argument("--out", type=Path, default=None, help="jobs file (default: stdout)")


def _write_jobs(jobs, out: Path | None) -> int:
    from srsa_jax.cluster import job_to_dict
    from srsa_jax.io import atomic_write_text

    text = json.dumps([job_to_dict(job) for job in jobs], indent=2) + "\n"
    if out is None:
        sys.stdout.write(text)
    else:
        atomic_write_text(out, text)
        print(f"{len(jobs)} jobs: {out}", file=sys.stderr)
    return 0


def run_run(args: argparse.Namespace) -> int:
    from srsa_jax import cluster

    jobs = cluster.load_jobs(args.jobs)
    print(f"{len(jobs)} jobs from {args.jobs}", flush=True)
    results = cluster.run_jobs(
        jobs,
        address=args.address,
        num_cpus=args.num_cpus,
        num_gpus=args.num_gpus,
        log_dir=args.logs,
        max_retries=args.retries,
        on_result=lambda r: print(cluster.describe(r), flush=True),
    )
    failed = [r.name for r in results if not r.ok]
    print(
        f"{len(results) - len(failed)} ok, {len(failed)} failed" + (f": {failed}" if failed else "")
    )
    if args.logs is not None:
        print(f"logs: {args.logs}")
    return 1 if failed else 0


def run_specialists(args: argparse.Namespace) -> int:
    from srsa_jax.cluster import specialist_jobs
    from srsa_jax.tasks import task_set

    ids = task_set(args.tasks, args.automate_dir)
    return _write_jobs(specialist_jobs(ids, args.runs, args.preset, args.seed), args.out)


def run_transfer(args: argparse.Namespace) -> int:
    from srsa_jax.cluster import transfer_shard_jobs

    if args.sources:
        sources = [s.strip() for s in args.sources.split(",") if s.strip()]
    else:
        from srsa_jax.library import SkillLibrary

        try:
            sources = SkillLibrary(args.library).require_existing().task_ids()
        except SrsaError as err:
            raise SrsaError(f"{err}; or name the sources with --sources A,B,...") from None
    if not sources:
        raise SrsaError(
            f"the library {args.library} has no skills to shard; name them with --sources A,B,..."
        )
    # The order one `srsa transfer-matrix` run uses, so the merged shards resume as that run.
    from srsa_jax.tasks import task_set
    from srsa_jax.transfer import order_sources

    sources = order_sources(sources, task_set(args.targets, args.automate_dir))
    jobs = transfer_shard_jobs(
        args.library,
        args.targets,
        sources,
        args.shards,
        args.shard_root,
        args.episodes,
        args.seed,
        args.chunk,
    )
    return _write_jobs(jobs, args.out)


def run_seeds(args: argparse.Namespace) -> int:
    from srsa_jax.cluster import seed_jobs

    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        raise SrsaError("no command: put it after --, e.g. -- srsa train --task T --seed {seed}")
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        raise SrsaError(f"--seeds {args.seeds!r} is not a comma-separated list of ints") from None
    return _write_jobs(seed_jobs(args.name, command, seeds, args.num_gpus), args.out)


def run_merge(args: argparse.Namespace) -> int:
    from srsa_jax.cluster import merge_transfer_shards

    result = merge_transfer_shards(args.shards, args.out)
    print(
        f"{len(result.source_ids)} sources x {len(result.target_ids)} targets from "
        f"{len(args.shards)} shards"
        + ("" if result.complete else " (incomplete: some pairs have fewer episodes)")
    )
    for kind, path in result.paths.items():
        print(f"{kind}: {path}")
    return 0
