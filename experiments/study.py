"""The SRSA study of a preset in stages, each one command that fits one GPU call (`--minutes`),
resumes from what the stages before it wrote under one work folder, and skips when done:

    library       a specialist per task, trained as populations, into <work>/library
    matrix        every specialist zero-shot on every task -> <work>/transfer/transfer_matrix.npz
                  (in shards of the skills a machine holds when it holds only some), recorded
                  as results/<preset>/transfer_matrix.*
    features      disassembly paths, feature encoders, task records -> <work>/records
    fits          F (and F with source success) for every split x seed -> <work>/fits
    retrieval     results/<preset>/retrieval.*
    adaptation    the adaptation grid (one population a reward)
                  -> results/<preset>/adaptation-dense.* and adaptation-sparse.*
    continual     each batch of new tasks as one population -> results/<preset>/continual.*
    library_size  results/<preset>/library-size.*

    python -m experiments.study --preset procedural --stage STAGE --work DIR [--minutes 9]

A finished stage writes <work>/stages/<stage>.json; exit status 3 says the budget ran out first
(its progress is saved: rerun the same command). `--stage library,matrix` (or `all`) runs
several in order within one budget (`--minutes 0`: none), stopping at the first unfinished.
`--after STAGE` lets a second process share the machine: its stages that read what STAGE writes
(NEEDS, directly or through another stage) wait for STAGE's marker; the others start at once
(features beside library,matrix, then fits and what follows once the matrix is written).
"""

import argparse
import shutil
import time
from pathlib import Path

from experiments import (
    adaptation,
    common,
    continual,
    library_size,
    matrix_report,
    presets,
    retrieval,
)
from srsa_jax import compile_cache
from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_json
from srsa_jax.paths import writable_dir

STAGES = (
    "library",
    "matrix",
    "features",
    "fits",
    "retrieval",
    "adaptation",
    "continual",
    "library_size",
)
# What each stage reads from the stages before it.
NEEDS = {
    "library": (),
    "matrix": ("library",),
    "features": (),
    "fits": ("matrix", "features"),
    "retrieval": ("matrix", "features", "fits"),
    "adaptation": ("matrix", "features", "fits"),
    "continual": ("features",),
    "library_size": ("matrix", "features"),
}
UNFINISHED = 3
# Seconds a budgeted stage keeps for what follows its last unit of work (eval, export, writes).
MARGIN_S = 150


def stage_library(preset: str, work: Path, out: Path, split, print_fn) -> dict:
    from srsa_jax.library import SkillLibrary

    world = common.make_world(preset, work, split=split)
    if world.preset.preset != "procedural":
        library = common.specialist_library(world, print_fn)
        return {"skills": len(library.task_ids())}
    from srsa_jax.specialists import record_stage

    library = SkillLibrary(work / "library")
    missing = [t for t in world.task_ids if t not in set(library.task_ids())]
    if missing:
        started = time.time()
        # on the env the matrix stage after it reuses
        env = world.env(world.task_ids, "dense")
        report = common.train_specialists(world, library, world.task_ids, print_fn, env=env)
        record_stage(
            library,
            report,
            started=started,
            record_path=out / "library.json",
            command=f"python -m experiments.study --preset {preset} --stage library",
            tasks=world.preset.tasks,
            preset=world.preset.learner_preset,
            print_fn=print_fn,
        )
        if report.paused:
            raise common.Unfinished(
                f"library: {len(missing)} specialists still training; rerun to resume"
            )
    return {"skills": len(library.task_ids())}


def stage_matrix(preset: str, work: Path, out: Path, split, print_fn) -> dict:
    """The whole matrix when <work>/library holds every task's skill; else the rows of the
    skills it holds, as a shard under <work>/transfer/shards (a machine that holds only some
    skills, unpacked from packs), merged into the matrix once the shards cover every task.
    A finished matrix (copied in from another machine) is only recorded: results/<preset>/
    transfer_matrix.*; without one, the recorded copy there (from git) is taken as it is."""
    from srsa_jax import transfer
    from srsa_jax.library import SkillLibrary

    world = common.make_world(preset, work, split=split)
    path = work / "transfer" / transfer.MATRIX_FILE
    saved = transfer.load_partial(path)
    recorded = out / matrix_report.MATRIX_COPY
    if saved is None and _finished_matrix(recorded, world.task_ids):
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(recorded, path)
        print_fn(f"matrix: the recorded matrix {recorded} (no library needed)")
        return {"pairs": len(world.task_ids) ** 2, "from": str(recorded)}
    if saved is None or not bool(saved["complete"]):
        library = SkillLibrary(work / "library")
        present = set(library.task_ids()) if library.path.exists() else set()
        shards = work / "transfer" / "shards"
        if set(world.task_ids) <= present and not shards.exists():
            _matrix_rows(world, library, world.task_ids, work / "transfer")
        else:
            _matrix_by_shards(world, library, present, shards, print_fn)
        saved = transfer.load_partial(path)
    report = matrix_report.write(path, out, preset)
    print_fn(f"matrix: record {report}")
    return {"pairs": int(saved["counts"].size), "bytes": path.stat().st_size}


def _finished_matrix(path: Path, task_ids) -> bool:
    from srsa_jax import transfer

    saved = transfer.load_partial(path)
    return (
        saved is not None
        and bool(saved["complete"])
        and sorted(map(str, saved["identity"]["source_ids"])) == sorted(task_ids)
        and sorted(map(str, saved["identity"]["target_ids"])) == sorted(task_ids)
    )


def _matrix_rows(world, library, source_ids, folder: Path) -> None:
    """Rows `source_ids` of the matrix into folder, stopping (saved) inside the budget."""

    def on_chunk(number, partial):
        left = common.seconds_left()
        if left is not None and left < MARGIN_S:
            raise common.Unfinished(
                f"matrix: {int(partial.counts.sum())} episodes saved; rerun to resume"
            )

    common.matrix_rows(world, library, source_ids, folder, on_chunk)


def _matrix_by_shards(world, library, present: set, shards: Path, print_fn) -> None:
    from srsa_jax import cluster, transfer

    done: dict[str, Path] = {}  # source -> its finished shard
    for folder in sorted(p for p in shards.glob("*") if p.is_dir()):
        saved = transfer.load_partial(folder / transfer.MATRIX_FILE)
        if saved is None:
            continue
        sources = [str(s) for s in saved["identity"]["source_ids"]]
        if not bool(saved["complete"]):  # an interrupted shard resumes with its own rows
            missing = [s for s in sources if s not in present]
            if missing:
                raise SrsaError(
                    f"the unfinished matrix shard {folder} needs skills this library lacks "
                    f"({missing[0]}, ...): unpack them, or delete the shard to redo its rows"
                )
            _matrix_rows(world, library, sources, folder)
        done.update(dict.fromkeys(sources, folder))
    todo = [t for t in world.task_ids if t in present and t not in done]
    if todo:
        folder = shards / f"{world.task_ids.index(todo[0]):04d}"
        print_fn(f"matrix: rows of {len(todo)} skills into {folder}")
        _matrix_rows(world, library, todo, folder)
        done.update(dict.fromkeys(todo, folder))
    left = [t for t in world.task_ids if t not in done]
    if left:
        raise common.Unfinished(
            f"matrix: {len(done)} of {len(world.task_ids)} rows in {shards}; unpack the next "
            f"skills ({left[0]}, ...) into {library.path} and rerun"
        )
    cluster.merge_transfer_shards(sorted(set(done.values())), shards.parent)
    print_fn(f"matrix: {len(set(done.values()))} shards merged into {shards.parent}")


def stage_features(preset: str, work: Path, out: Path, split, print_fn) -> dict:
    world = common.make_world(preset, work, split=split)
    records = world.features().records(world.task_ids)
    size = sum(p.stat().st_size for p in (work / "records").rglob("*.npz"))
    return {"records": len(records), "bytes": size}


def stage_fits(preset: str, work: Path, out: Path, split, print_fn) -> dict:
    art = common.artefacts(preset, work, print_fn, split=split)
    count = retrieval.fit_all(art, print_fn)
    size = sum(p.stat().st_size for p in (work / "fits").glob("*.npz"))
    return {"fits": count, "bytes": size}


def _experiment(module):
    def stage(preset: str, work: Path, out: Path, split, print_fn) -> dict:
        path = module.run(preset, out, cache=work, print_fn=print_fn, split=split)
        return {"report": str(path)}

    return stage


RUNNERS = {
    "library": stage_library,
    "matrix": stage_matrix,
    "features": stage_features,
    "fits": stage_fits,
    "retrieval": _experiment(retrieval),
    "adaptation": _experiment(adaptation),
    "continual": _experiment(continual),
    "library_size": _experiment(library_size),
}


def run_stage(
    stage: str,
    preset: str,
    work: Path,
    out: Path,
    minutes: float | None = None,
    split: str | None = None,
    print_fn=print,
) -> dict | None:
    """Runs one stage (skipped when its marker exists); its record, or None when the budget ran
    out first."""
    from srsa_jax.provenance import stamp

    marker = stage_marker(work, stage)
    if marker.is_file():
        print_fn(f"{stage}: already done ({marker})")
        return {"skipped": True}
    common.set_budget(minutes * 60 if minutes else None)
    started = time.time()
    try:
        info = RUNNERS[stage](preset, Path(work), Path(out), split, print_fn)
    except common.Unfinished as err:
        print_fn(str(err))
        return None
    finally:
        common.set_budget(None)
    record = {"stage": stage, "preset": preset, "seconds": round(time.time() - started, 1)}
    if presets.overrides():
        record["set"] = presets.overrides()
    record.update(info, **stamp())
    atomic_write_json(marker, record)
    print_fn(f"{stage}: done in {record['seconds']:.0f} s ({marker})")
    return record


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.study", description=__doc__)
    parser.add_argument("--preset", choices=presets.PRESETS, default="procedural")
    parser.add_argument(
        "--stage",
        required=True,
        help=f"one of {', '.join(STAGES)}; several comma-separated run in order, 'all' every one",
    )
    parser.add_argument("--work", type=Path, required=True, help="the study's work folder")
    parser.add_argument("--out", type=Path, default=None, help="default results/<preset>")
    parser.add_argument("--minutes", type=float, default=9.0, help="budget; 0 = none")
    parser.add_argument("--split", default=None, help="fixed test tasks of split 1 (ids)")
    parser.add_argument(
        "--after",
        choices=STAGES,
        default=None,
        help="this stage runs in another process: the stages that need it wait for its marker",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a scalar size of the preset (experiments/presets.py), e.g. transfer_episodes=50; "
        "stage records list it",
    )
    args = parser.parse_args(argv)
    presets.set_overrides(args.set)
    compile_cache.enable()
    out = args.out or Path("results") / args.preset
    writable_dir(args.work, "--work")
    writable_dir(out, "--out")
    stages = parse_stages(args.stage)
    deadline = time.time() + args.minutes * 60 if args.minutes else None
    for stage in stages:
        if args.after and needs(stage, args.after):
            if not wait_for_stage(args.work, args.after, deadline):
                print(
                    f"{stage}: the budget ran out waiting for {args.after}; rerun the same command"
                )
                return UNFINISHED
        # After any wait: the stage gets what is left of the budget.
        minutes = None if deadline is None else (deadline - time.time()) / 60
        if minutes is not None and minutes <= 0:
            print(f"{stage}: the budget ran out before it started; rerun the same command")
            return UNFINISHED
        if run_stage(stage, args.preset, args.work, out, minutes, args.split) is None:
            return UNFINISHED
    return 0


def wait_for_stage(work: Path, stage: str, deadline: float | None, print_fn=print, poll_s=5.0):
    """Waits until `stage`'s marker exists (True) or the deadline passes (False), with a
    heartbeat every minute."""
    from srsa_jax.progress import Heartbeat

    marker = stage_marker(work, stage)
    if marker.is_file():
        return True
    print_fn(f"waiting for the {stage} stage (another process runs it): {marker}")
    with Heartbeat(f"waiting for {stage}", every_s=60.0):
        while not marker.is_file():
            if deadline is not None and time.time() >= deadline:
                return False
            time.sleep(poll_s)
    return True


def needs(stage: str, other: str) -> bool:
    """Whether `stage` reads what `other` writes, directly or through a stage between them."""
    return any(dep == other or needs(dep, other) for dep in NEEDS[stage])


def stage_marker(work: Path, stage: str) -> Path:
    """The file a finished stage writes: <work>/stages/<stage>.json."""
    return Path(work) / "stages" / f"{stage}.json"


def parse_stages(text: str) -> list[str]:
    """`all`, one stage, or comma-separated stages, in the study's order."""
    names = list(STAGES) if text.strip() == "all" else [t.strip() for t in text.split(",") if t]
    unknown = [name for name in names if name not in STAGES]
    if unknown or not names:
        raise SrsaError(
            f"--stage {text!r}: unknown stage {unknown[0] if unknown else '(none)'}; choose "
            f"from {', '.join(STAGES)}, several comma-separated, or all"
        )
    return sorted(names, key=STAGES.index)


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m experiments.study")
