"""`srsa retrieve`: rank a skill library's skills for a target task by one retrieval method.

Source ids are the library's entries (`<library>/<task_id>/skill.json`, read with
srsa_jax.library.SkillLibrary). Their features come from the entry's features.npz when it was made
by the same encoders, else from the feature cache of `--features`, else they are encoded now from
the task's meshes and disassembly paths (and cached). The target is found the same way.
"""

import argparse
from pathlib import Path

from srsa_jax.errors import SrsaError
from srsa_jax.paths import cache_dir

SCORE_MEANING = {
    "srsa": "predicted transfer success",
    "geometry": "minus L2 distance of geometry features",
    "forward": "minus L2 distance of mean dynamics features",
    "behavior": "fraction of target state-action pairs whose nearest pair is the source's",
    "signature": "fraction of target trajectories whose nearest signature is the source's",
    "l1": "minus L1 distance of concatenated features",
    "l2": "minus L2 distance of concatenated features",
    "cosine": "cosine similarity of concatenated features",
}


def register(subparsers) -> None:
    # The methods' names from SCORE_MEANING (its keys are srsa_jax.retrieval.METHODS, a test says):
    # importing retrieval here would load jax and mjx for every `srsa` command.
    parser = subparsers.add_parser("retrieve", help="rank library skills for a target task")
    parser.add_argument("--method", required=True, help=f"one of {', '.join(SCORE_MEANING)}")
    parser.add_argument("--target", required=True, help="target task id")
    parser.add_argument("--library", required=True, type=Path, help="skill library directory")
    parser.add_argument(
        "--features", type=Path, default=None,
        help="trained encoders (srsa features train); default: the one in $SRSA_CACHE/features",
    )  # fmt: skip
    parser.add_argument(
        "--predictor", type=Path, default=None, help="F for srsa; default: <features>/predictor"
    )
    parser.add_argument("--dataset", type=Path, default=None, help="disassembly paths to encode")
    parser.add_argument("--top", type=int, default=None, help="print only the best N")
    parser.add_argument("--automate-dir", default=None)
    parser.set_defaults(func=run)


def default_features_dir() -> Path:
    root = cache_dir() / "features"
    found = sorted(p for p in root.glob("*") if (p / "description.json").is_file())
    if len(found) == 1:
        return found[0]
    if not found:
        raise SrsaError(f"no trained features in {root}: run srsa features train, or --features")
    names = ", ".join(p.name for p in found)
    raise SrsaError(f"several trained features in {root} ({names}): choose one with --features")


def library_features(library, task_ids: list[str], encoders_id: str) -> dict:
    """Records stored in library entries that these encoders made (the rest are looked up)."""
    from srsa_jax.features import store

    found = {}
    for task_id in task_ids:
        path = library.get(task_id).features_path
        if path is None:
            continue
        try:
            record, meta = store.load_task_features(path)
        except SrsaError:
            continue
        if meta["encoders_id"] == encoders_id:
            found[task_id] = record
    return found


def run(args: argparse.Namespace) -> int:
    import sys

    from srsa_jax import retrieval
    from srsa_jax.features import store
    from srsa_jax.library import SkillLibrary

    if args.method not in retrieval.METHODS:
        methods = ", ".join(retrieval.METHODS)
        raise SrsaError(f"unknown retrieval method {args.method!r}; choose one of {methods}")
    library = SkillLibrary(args.library).require_existing()
    source_ids = [t for t in library.task_ids() if t != args.target]
    for problem in library.problems:
        print(f"note: library entry {problem.task_id} skipped: {problem.reason}", file=sys.stderr)
    if not source_ids:
        raise SrsaError(
            f"the skill library at {args.library} is empty: add skills with srsa library add/build"
        )
    features_dir = args.features or default_features_dir()
    predictor_dir = None
    trained = None
    if args.method == "srsa":
        predictor_dir = args.predictor or features_dir / "predictor"
        trained, _, _, _ = store.load_predictor(predictor_dir)
    _, description = store.load_encoders(features_dir)
    known = library_features(library, source_ids, description["encoders_id"])
    records = store.features_for_tasks(
        features_dir,
        [*source_ids, args.target],
        dataset_dir=args.dataset,
        predictor_dir=predictor_dir,
        known=known,
        automate_dir=args.automate_dir,
    )
    ranking = retrieval.retrieve(
        args.method,
        [records[t] for t in source_ids],
        records[args.target],
        predictor=trained,
        library=str(args.library),
    )
    shown = ranking[: args.top] if args.top else ranking
    print(f"target {args.target}, method {args.method}: score = {SCORE_MEANING[args.method]}")
    width = max(len("source"), *(len(s) for s, _ in shown))
    print(f"{'rank':>4s}  {'source':{width}s}  score")
    for rank, (source, score) in enumerate(shown, start=1):
        print(f"{rank:4d}  {source:{width}s}  {score:.4f}")
    return 0
