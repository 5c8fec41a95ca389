"""`srsa library`: list, show, add, remove and build the skill library."""

import argparse
import json
from pathlib import Path

from srsa_jax.config import add_override_option
from srsa_jax.errors import SrsaError

DEFAULT_LIBRARY = "library"
# Own-task evaluation episodes by learner preset when --episodes is not given.
EVAL_EPISODES = {"gpu": 1000, "paper": 128, "cpu-smoke": 8}


def register(subparsers) -> None:
    parser = subparsers.add_parser("library", help="the skill library: one specialist per task")
    commands = parser.add_subparsers(dest="library_command", required=True)

    def with_library(sub):
        sub.add_argument(
            "--library",
            type=Path,
            default=Path(DEFAULT_LIBRARY),
            help=f"library directory (default {DEFAULT_LIBRARY}/)",
        )
        return sub

    listing = with_library(commands.add_parser("list", help="the entries and any bad ones"))
    listing.add_argument("--json", action="store_true", help="print the index as JSON")
    listing.add_argument(
        "--verify", action="store_true", help="also load every checkpoint and check its network"
    )
    listing.set_defaults(func=run_list)

    show = with_library(commands.add_parser("show", help="one entry's skill.json"))
    show.add_argument("task_id")
    show.set_defaults(func=run_show)

    add = with_library(commands.add_parser("add", help="add a trained policy as a task's skill"))
    add.add_argument("--task", required=True, help="the task id the policy was trained on")
    add.add_argument(
        "--checkpoint",
        required=True,
        type=Path,
        help="the learner's run folder (its best checkpoint) or a step folder",
    )
    add.add_argument("--task-set", default=None, help="the task set it belongs to (recorded)")
    add.add_argument(
        "--episodes",
        type=int,
        default=256,
        help="own-task evaluation episodes (0: do not evaluate)",
    )
    add.add_argument("--seed", type=int, default=0, help="evaluation seed")
    add.add_argument("--features", type=Path, default=None, help="a cached features .npz")
    add.add_argument("--force", action="store_true", help="replace an existing entry")
    add_override_option(add, "--env-set", "evaluation env config")
    add.set_defaults(func=run_add)

    remove = with_library(commands.add_parser("remove", help="delete an entry"))
    remove.add_argument("task_id")
    remove.set_defaults(func=run_remove)

    index = with_library(commands.add_parser("index", help="rebuild index.json from the entries"))
    index.set_defaults(func=run_index)

    pack = with_library(
        commands.add_parser(
            "pack",
            help="some skills in one file that travels (float16: half size; int8: a quarter)",
        )
    )
    pack.add_argument("--tasks", default="all", help="comma-separated task ids, or all")
    pack.add_argument("--out", required=True, type=Path, help="the pack file to write (.npz)")
    pack.add_argument(
        "--dtype", default="float16", help="float16 (default), int8 (half of float16) or float32"
    )
    pack.add_argument(
        "--per-file",
        type=int,
        default=None,
        help="at most this many skills a file: OUT-1.npz, OUT-2.npz, ... (files a transfer "
        "limit can take; a skill of the paper network is ~0.85 MB in float16, ~0.44 MB in int8)",
    )
    pack.set_defaults(func=run_pack)

    unpack = with_library(commands.add_parser("unpack", help="add a pack's skills to a library"))
    unpack.add_argument("pack", type=Path, help="a file written by `srsa library pack`")
    unpack.add_argument("--force", action="store_true", help="replace entries already present")
    unpack.set_defaults(func=run_unpack)

    build = with_library(
        commands.add_parser(
            "build", help="train, evaluate and add a specialist for every task of a set not present"
        )
    )
    build.add_argument(
        "--tasks", required=True, help="a task set (procedural, smoke, automate, ...) or ids a,b,c"
    )
    build.add_argument("--preset", default="paper", help="learner preset (paper, gpu, cpu-smoke)")
    build.add_argument(
        "--epochs",
        type=float,
        default=None,
        help="paper epochs (256 x 32 samples) a specialist (default: the preset's total steps)",
    )
    build.add_argument(
        "--members",
        type=int,
        default=None,
        help="tasks trained side by side in one population (default: the whole set)",
    )
    build.add_argument(
        "--one-at-a-time",
        action="store_true",
        help="train each task as its own run instead of populations",
    )
    build.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="own-task evaluation episodes (default 1000 gpu, 8 cpu-smoke)",
    )
    build.add_argument("--seed", type=int, default=None, help="training seed (learner default)")
    build.add_argument("--eval-seed", type=int, default=0)
    add_override_option(build, "--set", "learner config")
    add_override_option(build, "--env-set", "env config")
    build.add_argument("--automate-dir", default=None)
    build.add_argument(
        "--keep-work",
        action="store_true",
        help="keep each task's training run under <library>/.work/",
    )
    build.set_defaults(func=run_build)


def _open(args, create: bool = False):
    """The library at --library; readers need one there, writers (create) may start one."""
    from srsa_jax.library import SkillLibrary

    library = SkillLibrary(args.library)
    return library if create and not library.path.exists() else library.require_existing()


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def run_list(args: argparse.Namespace) -> int:
    from srsa_jax.library import Problem

    library = _open(args)
    entries = library.list()
    problems = list(library.problems)
    if args.verify:
        good = []
        for entry in entries:
            try:
                library.load_policy_params(entry.task_id)
            except SrsaError as err:
                problems.append(Problem(entry.task_id, str(err)))
            else:
                good.append(entry)
        entries = good
    if args.json:
        print(
            json.dumps(
                {
                    "library": str(library.path),
                    "entries": [entry.summary() for entry in entries],
                    "problems": [{"task_id": p.task_id, "reason": p.reason} for p in problems],
                },
                indent=2,
            )
        )
        return 0
    if not entries and not problems:
        print(f"library {library.path} is empty (srsa library build --tasks SET to fill it)")
        return 0
    header = ["task", "set", "success", "95% interval", "episodes", "train steps", "features"]
    rows = []
    for entry in entries:
        info = entry.summary()
        interval = info["success_interval"]
        rows.append(
            [
                entry.task_id,
                str(info["task_set"] or "-"),
                _fmt(info["success"], ".3f"),
                "-" if not interval else f"[{interval[0]:.3f}, {interval[1]:.3f}]",
                _fmt(info["episodes"], "d"),
                _fmt(info["training_steps"], ",d"),
                "yes" if info["has_features"] else "no",
            ]
        )
    widths = [max(len(r[k]) for r in [header, *rows]) for k in range(len(header))]
    for row in [header, *rows]:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip())
    print(f"{len(entries)} skill(s) in {library.path}")
    for problem in problems:
        print(f"bad entry {problem.task_id}: {problem.reason}")
    return 0


def run_show(args: argparse.Namespace) -> int:
    entry = _open(args).get(args.task_id)
    print(json.dumps({"path": str(entry.path), **dict(entry.meta)}, indent=2, sort_keys=True))
    return 0


def run_add(args: argparse.Namespace) -> int:
    from srsa_jax.library_build import transfer_evaluator

    library = _open(args, create=True)
    if args.task in library and not args.force:
        raise SrsaError(
            f"task {args.task!r} is already in {library.path}: pass --force to replace it"
        )
    meta = {"task_set": args.task_set}
    if args.episodes > 0:
        params = library.policy_io.load(library.policy_io.resolve(args.checkpoint))
        own = transfer_evaluator(args.episodes, args.seed, args.env_set)(params, args.task)
        meta["success"] = own.to_json()
        print(
            f"{args.task}: own-task success {own.rate:.3f} "
            f"[{own.interval[0]:.3f}, {own.interval[1]:.3f}] over {own.episodes} episodes"
        )
    summary = _run_summary(args.checkpoint)
    if summary:
        meta["training_steps"] = summary.get("env_steps")
    config = _run_config(args.checkpoint)
    if config:
        meta["config"] = config
    entry = library.add(
        args.task, args.checkpoint, meta, features_path=args.features, overwrite=args.force
    )
    print(f"added {entry.task_id} to {library.path} ({entry.path})")
    return 0


def _run_summary(path: Path) -> dict | None:
    for candidate in (path, *path.parents[:3]):
        summary = candidate / "summary.json"
        if summary.is_file():
            try:
                return json.loads(summary.read_text())
            except ValueError:
                return None
    return None


def _run_config(path: Path) -> dict | None:
    for candidate in (path, *path.parents[:3]):
        config = candidate / "config.json"
        if config.is_file():
            try:
                return json.loads(config.read_text())
            except ValueError:
                return None
    return None


def run_remove(args: argparse.Namespace) -> int:
    library = _open(args)
    library.remove(args.task_id)
    print(f"removed {args.task_id} from {library.path}")
    return 0


def run_index(args: argparse.Namespace) -> int:
    index = _open(args).rebuild_index()
    print(
        f"index of {len(index['entries'])} entries, {len(index['problems'])} problem(s) written "
        f"to {args.library / 'index.json'}"
    )
    return 0


def run_pack(args: argparse.Namespace) -> int:
    from srsa_jax.library_pack import pack_skills

    library = _open(args)
    ids = library.task_ids() if args.tasks == "all" else [t for t in args.tasks.split(",") if t]
    if args.per_file is not None and args.per_file < 1:
        raise SrsaError(f"--per-file must be at least 1, got {args.per_file}")
    per_file = args.per_file or max(1, len(ids))
    groups = [ids[i : i + per_file] for i in range(0, len(ids), per_file)] or [ids]
    for number, group in enumerate(groups, 1):
        out = args.out
        if args.per_file is not None:
            out = args.out.with_name(f"{args.out.stem}-{number}{args.out.suffix or '.npz'}")
        info = pack_skills(library, group, out, args.dtype)
        print(
            f"packed {info['skills']} skills ({info['dtype']}) into {out}: "
            f"{info['bytes'] / 2**20:.1f} MiB, {info['bytes_per_skill'] / 2**20:.2f} MiB a skill"
        )
    return 0


def run_unpack(args: argparse.Namespace) -> int:
    from srsa_jax.library_pack import unpack_skills

    added = unpack_skills(args.pack, _open(args, create=True), overwrite=args.force)
    print(f"added {len(added)} skills from {args.pack} to {args.library}")
    return 0


def run_build(args: argparse.Namespace) -> int:
    from srsa_jax.library_build import build_library, learner_trainer, transfer_evaluator
    from srsa_jax.tasks import task_set

    task_ids = task_set(args.tasks, args.automate_dir)
    episodes = args.episodes if args.episodes is not None else EVAL_EPISODES.get(args.preset, 256)
    library = _open(args, create=True)
    if not args.one_at_a_time:
        return _build_populations(args, library, task_ids, episodes)
    report = build_library(
        library,
        task_ids,
        trainer=learner_trainer(args.preset, args.set, args.env_set, args.seed),
        evaluator=transfer_evaluator(episodes, args.eval_seed, args.env_set),
        task_set=args.tasks,
        keep_work=args.keep_work,
    )
    print(
        f"library {library.path}: {len(report.added)} added, {len(report.already_present)} "
        f"already present, {len(report.skipped)} skipped (bad entries)"
    )
    return 1 if report.skipped else 0


def _build_populations(args, library, task_ids, episodes: int) -> int:
    from srsa_jax.specialists import build_task_set

    report = build_task_set(
        library,
        task_ids,
        preset=args.preset,
        overrides=args.set,
        env_overrides=args.env_set,
        epochs=args.epochs,
        eval_episodes=episodes,
        members=args.members,
        seed=args.seed or 0,
        task_set=args.tasks,
        print_fn=lambda line: print(line, flush=True),
    )
    print(
        f"library {library.path}: {len(report.added)} added, {len(report.already_present)} "
        f"already present, {report.epochs:g} epochs a specialist"
    )
    return 0
