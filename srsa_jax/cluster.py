"""Fan-out of independent jobs over a Ray cluster: one specialist per task, transfer-matrix
shards, seeds.

A `Job` is either a command (argv, usually `srsa ...`, run as a subprocess on a Ray worker) or a
Python callable (`function`, or `call="package.module:function"` from a jobs file). `run_jobs`
submits every job as one Ray task with its own CPU/GPU request, gathers the results as they
finish, and reports each failure (non-zero exit, exception, timeout, lost worker) on its own
`JobResult` without stopping the others. Ray gives a task with `num_gpus=1` one GPU and sets
CUDA_VISIBLE_DEVICES in its worker; a command job inherits that, so `srsa train` sees just its GPU.

Without an address, `run_jobs` starts a local Ray (this machine's CPUs and GPUs); with
`address="auto"` (or "host:6379", "ray://host:10001") it joins a running cluster
(`ray start --head` on one node, `ray start --address HEAD:6379` on the others).

Transfer-matrix shards merge exactly: every episode's seed depends on (seed, episode) only
(srsa_jax.transfer), so rows computed by different shards are the rows of one run.
"""

import dataclasses
import importlib
import json
import os
import shlex
import socket
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_json, atomic_write_text

LOG_LIMIT = 200_000  # characters of stdout / stderr a result keeps (the tail)
JOB_FIELDS = ("name", "command", "call", "args", "kwargs", "num_cpus", "num_gpus", "env", "cwd")


@dataclasses.dataclass(frozen=True)
class Job:
    """One independent unit of work. Exactly one of `command`, `function`, `call`."""

    name: str
    command: tuple[str, ...] | None = None  # argv; "srsa" runs this Python's srsa
    function: Callable | None = None  # a picklable callable, called as function(*args, **kwargs)
    call: str | None = None  # "package.module:function", imported on the worker
    args: tuple = ()
    kwargs: dict = dataclasses.field(default_factory=dict)
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    env: dict = dataclasses.field(default_factory=dict)  # extra environment for a command
    cwd: str | None = None  # a command's; relative: to where run_jobs is called (default there)
    timeout_s: float | None = None  # a command still running then is killed and fails

    def __post_init__(self):
        kinds = [self.command is not None, self.function is not None, self.call is not None]
        if sum(kinds) != 1:
            raise SrsaError(f"job {self.name!r} needs exactly one of command, function or call")
        if not self.name or "/" in self.name or self.name.startswith("."):
            raise SrsaError(f"job name {self.name!r} must be a plain file name (it names its log)")
        if self.call is not None and ":" not in self.call:
            raise SrsaError(f"job {self.name!r}: call {self.call!r} is not 'module:function'")
        if self.num_cpus < 0 or self.num_gpus < 0:
            raise SrsaError(f"job {self.name!r}: num_cpus and num_gpus must be >= 0")
        if self.function is not None and self.timeout_s is not None:
            raise SrsaError(f"job {self.name!r}: timeout_s applies to commands only")


@dataclasses.dataclass(frozen=True)
class JobResult:
    name: str
    ok: bool
    returncode: int | None  # commands; None for callables
    value: Any  # a callable's return value; None for commands
    error: str | None  # one line: why it failed
    stdout: str
    stderr: str  # a callable's traceback goes here
    wall_s: float
    host: str

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        try:
            json.dumps(out["value"])
        except (TypeError, ValueError):
            out["value"] = repr(out["value"])
        return out


# ----- jobs files -----


def job_from_dict(item: dict, where: str = "jobs") -> Job:
    if not isinstance(item, dict):
        raise SrsaError(f"{where}: each job must be an object with a name and a command")
    unknown = sorted(set(item) - set(JOB_FIELDS) - {"timeout_s"})
    if unknown:
        raise SrsaError(f"{where}: unknown job field(s) {unknown}; known: {list(JOB_FIELDS)}")
    item = dict(item)
    if "name" not in item:
        raise SrsaError(f"{where}: a job has no name")
    command = item.pop("command", None)
    if isinstance(command, str):
        command = shlex.split(command)
    if command is not None:
        if not command or not all(isinstance(c, str) for c in command):
            raise SrsaError(f"{where}: job {item['name']!r} command must be a non-empty argv")
        command = tuple(command)
    return Job(
        command=command,
        args=tuple(item.pop("args", ())),
        kwargs=dict(item.pop("kwargs", {})),
        env={str(k): str(v) for k, v in item.pop("env", {}).items()},
        **item,
    )


def load_jobs(path: str | os.PathLike) -> list[Job]:
    """A JSON list of jobs: {"name", "command": [...] or "string", or "call": "mod:fn" with
    "args"/"kwargs"; optional num_cpus, num_gpus, env, cwd, timeout_s}."""
    path = Path(path)
    try:
        items = json.loads(path.read_text())
    except FileNotFoundError:
        raise SrsaError(f"no jobs file {path}") from None
    except json.JSONDecodeError as err:
        raise SrsaError(f"{path} is not JSON: {err}") from None
    if not isinstance(items, list) or not items:
        raise SrsaError(f"{path} must hold a non-empty JSON list of jobs")
    jobs = [job_from_dict(item, f"{path} job {i}") for i, item in enumerate(items)]
    check_unique(jobs)
    return jobs


def job_to_dict(job: Job) -> dict:
    if job.function is not None:
        raise SrsaError(f"job {job.name!r} has a Python function, which a jobs file cannot hold")
    out = {"name": job.name, "num_cpus": job.num_cpus, "num_gpus": job.num_gpus}
    if job.command is not None:
        out["command"] = list(job.command)
    else:
        out.update(call=job.call, args=list(job.args), kwargs=dict(job.kwargs))
    for key in ("env", "cwd", "timeout_s"):
        if getattr(job, key):
            out[key] = getattr(job, key)
    return out


def check_unique(jobs: Sequence[Job]) -> None:
    seen = set()
    for job in jobs:
        if job.name in seen:
            raise SrsaError(f"two jobs are named {job.name!r}: job names must be unique")
        seen.add(job.name)


# ----- job lists for the project's fan-outs -----


def specialist_jobs(
    task_ids: Iterable[str],
    runs_dir: str | os.PathLike,
    preset: str = "gpu",
    seed: int | None = None,
    extra: Sequence[str] = (),
    num_gpus: float = 1.0,
) -> list[Job]:
    """One `srsa train` per task into runs_dir/<task>; `--resume` makes a rerun continue.
    Add them to a library afterwards from one process (`srsa library add`), since the library's
    crash cleanup is per host."""
    jobs = []
    for task in task_ids:
        command = ["srsa", "train", "--task", task, "--preset", preset]
        # absolute: a Ray worker runs in its own folder, not where the jobs were made
        command += ["--out", str(Path(runs_dir).absolute() / task), "--resume"]
        if seed is not None:
            command += ["--seed", str(seed)]
        jobs.append(Job(f"train-{task}", tuple(command + list(extra)), num_gpus=num_gpus))
    return jobs


def seed_jobs(
    name: str, command: Sequence[str], seeds: Iterable[int], num_gpus: float = 0.0
) -> list[Job]:
    """The same command once per seed; every "{seed}" in an argument becomes the seed."""
    return [
        Job(
            f"{name}-seed{seed}",
            tuple(arg.replace("{seed}", str(seed)) for arg in command),
            num_gpus=num_gpus,
        )
        for seed in seeds
    ]


def split_evenly(items: Sequence[str], shards: int) -> list[list[str]]:
    """`shards` contiguous groups whose sizes differ by at most one (no empty group)."""
    if shards < 1:
        raise SrsaError(f"shards {shards} must be at least 1")
    shards = min(shards, len(items))
    size, extra = divmod(len(items), shards)
    groups, start = [], 0
    for k in range(shards):
        stop = start + size + (k < extra)
        groups.append(list(items[start:stop]))
        start = stop
    return groups


def transfer_shard_jobs(
    library: str | os.PathLike,
    targets: str,
    source_ids: Sequence[str],
    shards: int,
    out_dir: str | os.PathLike,
    episodes: int,
    seed: int = 0,
    chunk: int | None = None,
    extra: Sequence[str] = (),
    num_gpus: float = 1.0,
) -> list[Job]:
    """The transfer matrix split by source rows: shard k runs its sources on every target into
    out_dir/shard-k (resumable); `merge_transfer_shards` joins them."""
    jobs = []
    for k, group in enumerate(split_evenly(list(source_ids), shards)):
        library_dir = str(Path(library).absolute())
        command = ["srsa", "transfer-matrix", "--library", library_dir, "--targets", targets]
        command += ["--sources", ",".join(group), "--episodes", str(episodes)]
        command += ["--seed", str(seed), "--out", str(shard_dir(Path(out_dir).absolute(), k))]
        if chunk is not None:
            command += ["--chunk", str(chunk)]
        jobs.append(Job(f"transfer-shard-{k}", tuple(command + list(extra)), num_gpus=num_gpus))
    return jobs


def shard_dir(out_dir: str | os.PathLike, k: int) -> Path:
    return Path(out_dir) / f"shard-{k}"


def merge_transfer_shards(shard_dirs: Sequence[str | os.PathLike], out_dir: str | os.PathLike):
    """Stacks the shards' rows into one TransferResult and writes its .npz, .csv and .png to
    out_dir. The shards must share targets, seed, episode length and env config."""
    from srsa_jax import transfer

    parts = []
    for directory in shard_dirs:
        saved = transfer.load_partial(Path(directory) / transfer.MATRIX_FILE)
        if saved is None:
            raise SrsaError(f"shard {directory} has no {transfer.MATRIX_FILE}: run its job first")
        parts.append((Path(directory), saved))
    if not parts:
        raise SrsaError("no transfer-matrix shards to merge")
    first_dir, first = parts[0]
    shared = ("target_ids", "seed", "episode_length", "env_config", "target_indices")
    for directory, saved in parts[1:]:
        for key in shared:
            if saved["identity"].get(key) != first["identity"].get(key):
                raise SrsaError(
                    f"shard {directory} differs from {first_dir} in {key}: shards of one matrix "
                    "must share targets, seed and env"
                )
    episodes = {int(saved["episodes"]) for _, saved in parts}
    if len(episodes) != 1:
        raise SrsaError(f"shards ran different episode counts {sorted(episodes)}")
    identity = dict(first["identity"])
    identity["source_ids"] = [s for _, saved in parts for s in saved["identity"]["source_ids"]]
    identity["source_uids"] = [s for _, saved in parts for s in saved["identity"]["source_uids"]]
    if len(set(identity["source_ids"])) != len(identity["source_ids"]):
        raise SrsaError("a source appears in two shards: each source must be in one shard")

    def stack(key):
        return np.concatenate([saved[key] for _, saved in parts], axis=0)

    result = transfer.TransferResult(
        source_ids=identity["source_ids"],
        target_ids=list(identity["target_ids"]),
        success_sum=stack("success_sum"),
        counts=stack("counts"),
        return_sum=stack("return_sum"),
        seed=int(identity["seed"]),
        episodes=episodes.pop(),
    )
    out = Path(out_dir)
    layout = transfer.ChunkLayout(*(int(x) for x in first["layout"]))
    npz = out / transfer.MATRIX_FILE
    transfer.save_partial(  # the matrix file format, so `srsa transfer-matrix --out` can resume it
        npz,
        identity,
        result.episodes,
        result.success_sum,
        result.counts,
        result.return_sum,
        layout,
    )
    paths = {
        "npz": npz,
        "csv": transfer.write_csv(result, out / transfer.CSV_FILE),
        "png": transfer.write_heatmap(result, out / transfer.HEATMAP_FILE),
    }
    return dataclasses.replace(result, paths=paths)


# ----- running -----


def _tail(text: str) -> str:
    return text if len(text) <= LOG_LIMIT else "[... cut ...]\n" + text[-LOG_LIMIT:]


def _resolve_command(command: Sequence[str]) -> list[str]:
    # "srsa" means this interpreter's srsa, so a worker without the venv on PATH still finds it.
    if command and command[0] == "srsa":
        return [sys.executable, "-m", "srsa_jax", *command[1:]]
    return list(command)


def execute(job: Job) -> JobResult:
    """Runs one job here (what each Ray task does); never raises for the job's own failure."""
    start = time.time()
    host = socket.gethostname()
    if job.command is not None:
        env = {**os.environ, **job.env}
        try:
            done = subprocess.run(
                _resolve_command(job.command),
                capture_output=True,
                text=True,
                env=env,
                cwd=job.cwd,
                timeout=job.timeout_s,
                stdin=subprocess.DEVNULL,
            )
        except subprocess.TimeoutExpired as err:
            return JobResult(
                job.name,
                False,
                None,
                None,
                f"timed out after {job.timeout_s:g} s",
                _tail(_text(err.stdout)),
                _tail(_text(err.stderr)),
                time.time() - start,
                host,
            )
        except OSError as err:
            return JobResult(
                job.name, False, None, None, f"could not start: {err}", "", "", 0.0, host
            )
        error = None
        if done.returncode != 0:
            last = [line for line in done.stderr.strip().splitlines() if line.strip()]
            error = f"exit {done.returncode}" + (f": {last[-1].strip()}" if last else "")
        return JobResult(
            job.name,
            done.returncode == 0,
            done.returncode,
            None,
            error,
            _tail(done.stdout),
            _tail(done.stderr),
            time.time() - start,
            host,
        )
    try:
        function = job.function or _import_call(job.call)
        value = function(*job.args, **job.kwargs)
    except Exception as err:  # the job's failure, reported on its result
        return JobResult(
            job.name,
            False,
            None,
            None,
            f"{type(err).__name__}: {err}".splitlines()[0],
            "",
            _tail(traceback.format_exc()),
            time.time() - start,
            host,
        )
    return JobResult(job.name, True, None, value, None, "", "", time.time() - start, host)


def _text(data) -> str:
    if data is None:
        return ""
    return data.decode(errors="replace") if isinstance(data, bytes) else data


def _import_call(call: str) -> Callable:
    module_name, _, attr = call.partition(":")
    try:
        target = importlib.import_module(module_name)
        for part in attr.split("."):
            target = getattr(target, part)
    except (ImportError, AttributeError) as err:
        raise SrsaError(f"cannot import {call!r}: {err}") from None
    return target


def init_ray(address: str | None = None, num_cpus: int | None = None, num_gpus: int | None = None):
    """Joins `address` ("auto", "host:port", "ray://...") or starts a local Ray; reuses a Ray
    already initialised in this process. Returns the ray module."""
    try:
        import ray
    except ImportError:
        raise SrsaError(
            "the cluster commands need Ray, which is optional: pip install -e '.[cluster]' "
            "(or .venv/bin/pip install 'ray>=2.9')"
        ) from None
    if ray.is_initialized():
        return ray
    kwargs = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if address:
        if num_cpus is not None or num_gpus is not None:
            raise SrsaError("--num-cpus / --num-gpus are for a local Ray; a cluster has its own")
        ray.init(address=address, **kwargs)
    else:
        ray.init(num_cpus=num_cpus, num_gpus=num_gpus, **kwargs)
    return ray


def run_jobs(
    jobs: Sequence[Job],
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    num_gpus: int | None = None,
    log_dir: str | os.PathLike | None = None,
    max_retries: int = 0,
    on_result: Callable[[JobResult], None] | None = None,
) -> list[JobResult]:
    """Runs every job as a Ray task; results in the order of `jobs`.

    log_dir: each job's output goes to <log_dir>/<name>.log as it finishes, and results.json
    (every JobResult without its output) after the last one.
    max_retries: Ray reruns a task whose worker died (node lost), not a job that failed.
    on_result: called with each result as it arrives (progress lines).
    """
    jobs = list(jobs)
    if not jobs:
        raise SrsaError("no jobs to run")
    check_unique(jobs)
    # A command's relative paths mean what they meant where `srsa cluster run` was started:
    # a Ray worker runs in a temporary folder of Ray's.
    here = Path.cwd()
    jobs = [
        dataclasses.replace(job, cwd=str(here / (job.cwd or ""))) if job.command else job
        for job in jobs
    ]
    ray = init_ray(address, num_cpus, num_gpus)
    remote = ray.remote(execute)
    pending = {}
    for index, job in enumerate(jobs):
        ref = remote.options(
            num_cpus=job.num_cpus,
            num_gpus=job.num_gpus,
            max_retries=max_retries,
            name=job.name,
        ).remote(job)
        pending[ref] = index
    results: list[JobResult | None] = [None] * len(jobs)
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            index = pending.pop(ref)
            job = jobs[index]
            try:
                result = ray.get(ref)
            except Exception as err:  # worker or node lost, or the job could not be unpickled
                lines = [line.strip() for line in str(err).splitlines() if line.strip()]
                message = f"{type(err).__name__}: {lines[-1] if lines else ''}"
                result = JobResult(job.name, False, None, None, f"ray: {message}", "", "", 0, "")
            results[index] = result
            if log_dir is not None:
                write_log(Path(log_dir) / f"{job.name}.log", job, result)
            if on_result is not None:
                on_result(result)
    if log_dir is not None:
        summary = []
        for result in results:
            record = result.to_json()
            record.pop("stdout")
            record.pop("stderr")
            summary.append(record)
        atomic_write_json(Path(log_dir) / "results.json", summary)
    return results


def write_log(path: Path, job: Job, result: JobResult) -> None:
    what = " ".join(job.command) if job.command is not None else (job.call or repr(job.function))
    status = "ok" if result.ok else f"FAILED ({result.error})"
    header = f"# {job.name}: {what}\n# {status} on {result.host} in {result.wall_s:.1f} s\n"
    body = f"## stdout\n{result.stdout}\n## stderr\n{result.stderr}"
    atomic_write_text(path, header + body)


def describe(result: JobResult) -> str:
    """One line per result: name, ok/FAILED, seconds, host, and why it failed."""
    status = "ok" if result.ok else "FAILED"
    line = f"{result.name}: {status} in {result.wall_s:.1f} s on {result.host or '?'}"
    return line if result.ok else f"{line}: {result.error}"
