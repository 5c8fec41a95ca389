"""Several hosts: `jax.distributed` initialisation behind a flag.

One learner over several hosts runs one process per host (or per GPU); every process calls
`initialize` before any JAX computation, and then `jax.devices()` lists the devices of every
process while `jax.local_devices()` lists this one's. Switched on by `srsa --distributed` or by
`SRSA_DISTRIBUTED=1`; the three numbers come from flags, else from the environment:

    coordinator address   --coordinator       SRSA_COORDINATOR_ADDRESS, JAX_COORDINATOR_ADDRESS
    number of processes   --num-processes     SRSA_NUM_PROCESSES, JAX_NUM_PROCESSES
    this process's index  --process-id        SRSA_PROCESS_ID, JAX_PROCESS_ID
    visible local GPUs    --local-device-ids  SRSA_LOCAL_DEVICE_IDS, JAX_LOCAL_DEVICE_IDS

Any left unset is auto-detected by jax on SLURM and Open MPI (`srun`, `mpirun`); elsewhere all
three are needed. docs/multi-gpu.md says what runs across hosts and what does not.
"""

import dataclasses
import os
from collections.abc import Mapping

from srsa_jax.errors import SrsaError

FLAG_ENV = "SRSA_DISTRIBUTED"
_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"", "0", "false", "no", "off"}

# (field, environment variables in the order they are read)
_ENV_NAMES = {
    "coordinator_address": ("SRSA_COORDINATOR_ADDRESS", "JAX_COORDINATOR_ADDRESS"),
    "num_processes": ("SRSA_NUM_PROCESSES", "JAX_NUM_PROCESSES"),
    "process_id": ("SRSA_PROCESS_ID", "JAX_PROCESS_ID"),
    "local_device_ids": ("SRSA_LOCAL_DEVICE_IDS", "JAX_LOCAL_DEVICE_IDS"),
}


@dataclasses.dataclass(frozen=True)
class DistributedSettings:
    """What `jax.distributed.initialize` gets; None = let jax detect it (SLURM, Open MPI)."""

    coordinator_address: str | None = None  # "host:port" of process 0
    num_processes: int | None = None
    process_id: int | None = None
    local_device_ids: tuple[int, ...] | None = None


@dataclasses.dataclass(frozen=True)
class DistributedInfo:
    """Where this process stands once initialised."""

    process_index: int
    process_count: int
    local_device_count: int
    device_count: int

    def describe(self) -> str:
        return (
            f"jax.distributed: process {self.process_index} of {self.process_count}, "
            f"{self.local_device_count} local of {self.device_count} devices"
        )


def enabled(flag: bool = False, environ: Mapping[str, str] | None = None) -> bool:
    """Whether to initialise: the --distributed flag or SRSA_DISTRIBUTED=1."""
    environ = os.environ if environ is None else environ
    value = environ.get(FLAG_ENV, "").strip().lower()
    if value not in _TRUE | _FALSE:
        raise SrsaError(f"{FLAG_ENV}={environ[FLAG_ENV]!r} is not a switch; use 1 or 0")
    return flag or value in _TRUE


def _integer(name: str, text: str | int | None, minimum: int) -> int | None:
    if text is None or text == "":
        return None
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise SrsaError(f"{name} {text!r} is not an integer") from None
    if value < minimum:
        raise SrsaError(f"{name} {value} must be at least {minimum}")
    return value


def _device_ids(name: str, value) -> tuple[int, ...] | None:
    if value is None or value == "":
        return None
    parts = value.split(",") if isinstance(value, str) else list(value)
    try:
        ids = tuple(int(p) for p in parts)
    except (TypeError, ValueError):
        raise SrsaError(f"{name} {value!r} is not a comma-separated list of GPU indices") from None
    if not ids or min(ids) < 0:
        raise SrsaError(f"{name} {value!r} must list GPU indices 0, 1, ...")
    return ids


def settings_from(
    coordinator_address: str | None = None,
    num_processes: int | str | None = None,
    process_id: int | str | None = None,
    local_device_ids: str | None = None,
    environ: Mapping[str, str] | None = None,
) -> DistributedSettings:
    """Flags first, then the environment (_ENV_NAMES); checked, so bad input fails here with a
    message naming the flag, not inside jax."""
    environ = os.environ if environ is None else environ
    given = {
        "coordinator_address": coordinator_address,
        "num_processes": num_processes,
        "process_id": process_id,
        "local_device_ids": local_device_ids,
    }
    source = {}
    for field, value in given.items():
        source[field] = f"--{field.replace('_', '-')}"
        if value is None or value == "":
            for name in _ENV_NAMES[field]:
                if environ.get(name, "") != "":
                    value, source[field] = environ[name], name
                    break
        given[field] = value
    address = given["coordinator_address"]
    if address is not None:
        host, _, port = str(address).rpartition(":")
        if not host or not port.isdigit():
            raise SrsaError(
                f"{source['coordinator_address']} {address!r} is not host:port "
                "(process 0's address and a free port, e.g. 10.0.0.1:12355)"
            )
    count = _integer(source["num_processes"], given["num_processes"], 1)
    index = _integer(source["process_id"], given["process_id"], 0)
    if count is not None and index is not None and index >= count:
        raise SrsaError(
            f"{source['process_id']} {index} is out of range for {count} processes (0..{count - 1})"
        )
    return DistributedSettings(
        coordinator_address=address,
        num_processes=count,
        process_id=index,
        local_device_ids=_device_ids(source["local_device_ids"], given["local_device_ids"]),
    )


def info() -> DistributedInfo:
    import jax

    return DistributedInfo(
        process_index=jax.process_index(),
        process_count=jax.process_count(),
        local_device_count=jax.local_device_count(),
        device_count=jax.device_count(),
    )


def is_initialized() -> bool:
    try:  # jax 0.10 has no public query; a moved private API reads as "not yet"
        from jax._src import distributed as jax_distributed

        return getattr(jax_distributed.global_state, "client", None) is not None
    except (ImportError, AttributeError):
        return False


def initialize(settings: DistributedSettings | None = None) -> DistributedInfo:
    """Calls `jax.distributed.initialize` once (a second call is a no-op) and says where this
    process stands. Must run before any JAX computation in the process."""
    import jax

    settings = settings or settings_from()
    if not is_initialized():
        ids = list(settings.local_device_ids) if settings.local_device_ids else None
        try:
            jax.distributed.initialize(
                coordinator_address=settings.coordinator_address,
                num_processes=settings.num_processes,
                process_id=settings.process_id,
                local_device_ids=ids,
            )
        except (ValueError, TypeError) as err:  # jax's own checks, e.g. nothing to auto-detect
            raise SrsaError(
                f"jax.distributed could not start ({err}); give --coordinator, --num-processes "
                "and --process-id (or SRSA_COORDINATOR_ADDRESS, SRSA_NUM_PROCESSES, "
                "SRSA_PROCESS_ID) unless running under SLURM or Open MPI"
            ) from None
        except RuntimeError as err:
            raise SrsaError(
                f"jax.distributed could not start: {err}. It must run before any JAX "
                "computation, and every process must reach the coordinator"
            ) from None
    return info()


def is_primary() -> bool:
    """Process 0 (or the only process): the one that writes shared outputs."""
    import jax

    return jax.process_index() == 0
