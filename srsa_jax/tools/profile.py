"""Where a compiled program's time goes, by Python function, from a jax.profiler trace.

    python -m srsa_jax.tools.profile DIR [--top 25]

DIR holds a trace (`jax.profiler.trace(DIR)`, as `python -m srsa_jax.tools.env_bench --profile
DIR` writes) and the compiled program's text as `program.hlo.txt` (`compiled.as_text()`). Each
timed op of the trace (a GPU kernel, or on the CPU an XLA thunk) is an HLO instruction, and the
compiled text records the Python stack that built each instruction, so an op's time is charged
to every function on its stack: a function's inclusive time is what its code cost, fused kernels
charged to the stack of the op they end in.
"""

import argparse
import collections
import dataclasses
import re
from pathlib import Path

from srsa_jax.errors import SrsaError

HLO_FILE = "program.hlo.txt"
# XLA's name for the op of a command buffer (a CUDA graph of many kernels) in a GPU trace.
COMMAND_BUFFER_PREFIX = "command_buffer"
_TABLES = ("FileNames", "FunctionNames", "FileLocations", "StackFrames")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = ")
_STACK_FRAME = re.compile(r"stack_frame_id=(\d+)")
_CONTROL_FLOW = re.compile(r" (?:while|conditional|call)\(")
_FIELD = re.compile(r"(\w+)=(\d+)")


@dataclasses.dataclass(frozen=True)
class Frame:
    file: str
    function: str
    line: int

    @property
    def label(self) -> str:
        return f"{self.function} ({Path(self.file).name})"


@dataclasses.dataclass(frozen=True)
class FunctionTime:
    label: str
    inclusive_s: float  # ops with this function anywhere on their stack
    self_s: float  # ops built directly in it


def instruction_stacks(hlo_text: str) -> tuple[dict[str, tuple[Frame, ...]], set[str]]:
    """(instruction name -> Python stack, innermost frame first; the control-flow instructions
    (while, conditional, call), whose time is that of the instructions they run)."""
    tables: dict[str, dict[int, str]] = {t: {} for t in _TABLES}
    frame_of: dict[str, int] = {}
    control = set()
    section = None
    for line in hlo_text.splitlines():
        if line in _TABLES:
            section = line
            continue
        if section is not None:
            entry = re.match(r"^(\d+) (.*)$", line)
            if entry:
                tables[section][int(entry.group(1))] = entry.group(2)
                continue
            section = None
        name = _INSTRUCTION.match(line)
        if not name:
            continue
        frame = _STACK_FRAME.search(line)
        if frame:
            frame_of[name.group(1)] = int(frame.group(1))
        if _CONTROL_FLOW.search(line):
            control.add(name.group(1))

    files = {k: v.strip('"') for k, v in tables["FileNames"].items()}
    functions = {k: v.strip('"') for k, v in tables["FunctionNames"].items()}
    locations = {}
    for k, v in tables["FileLocations"].items():
        f = {a: int(b) for a, b in _FIELD.findall(v)}
        locations[k] = Frame(files[f["file_name_id"]], functions[f["function_name_id"]], f["line"])
    # The text prints a frame's parent as its id + 1 (0: no parent).
    parents = {
        k: {a: int(b) for a, b in _FIELD.findall(v)} for k, v in tables["StackFrames"].items()
    }

    def stack(frame_id: int) -> tuple[Frame, ...]:
        out = []
        while frame_id in parents and len(out) < 1000:
            out.append(locations[parents[frame_id]["file_location_id"]])
            frame_id = parents[frame_id]["parent_frame_id"] - 1
        return tuple(out)

    return {name: stack(f) for name, f in frame_of.items()}, control


def _normal(name: str) -> str:
    return name.replace(".", "_").replace("-", "_")


def op_seconds(xplane_file: Path, instructions: set[str], control: set[str]) -> dict[str, float]:
    """Seconds per HLO instruction in the trace: GPU kernels where there is a GPU plane (by their
    `hlo_op` stat, else their kernel name), else the host's XLA thunks (control flow left out:
    its time is in the thunks it runs). Ops of no known instruction go under '(other) NAME'."""
    from jax.profiler import ProfileData

    try:
        data = ProfileData.from_file(str(xplane_file))
    except Exception as err:
        raise SrsaError(f"trace {xplane_file}: not readable ({err})") from err
    by_normal = {_normal(n): n for n in instructions}
    planes = list(data.planes)
    devices = [p for p in planes if p.name.startswith("/device:") and "TPU" not in p.name]
    # A GPU plane's kernels are on its "Stream #..." lines; other lines (where present) are
    # views of the same time (modules, ops, steps) and would count it twice.
    lines = [line for p in devices for line in p.lines]
    streams = [line for line in lines if line.name.startswith("Stream")] or lines
    device_events = [ev for line in streams for ev in line.events]
    seconds: dict[str, float] = collections.defaultdict(float)
    if device_events:
        for ev in device_events:
            stats = dict(ev.stats)
            op = str(stats.get("hlo_op", ev.name))
            name = op if op in instructions else by_normal.get(_normal(op), f"(other) {op}")
            seconds[name] += ev.duration_ns * 1e-9
        return dict(seconds)
    for plane in planes:
        if not plane.name.startswith("/host:"):
            continue
        for line in plane.lines:
            for ev in line.events:
                if ev.name in instructions and ev.name not in control:
                    seconds[ev.name] += ev.duration_ns * 1e-9
    return dict(seconds)


def by_function(
    seconds: dict[str, float], stacks: dict[str, tuple[Frame, ...]]
) -> tuple[list[FunctionTime], float]:
    """(functions by inclusive time, largest first, less those on every op's stack (the
    caller's frames, 100% each); the seconds of ops with no stack)."""
    inclusive: dict[str, float] = collections.defaultdict(float)
    own: dict[str, float] = collections.defaultdict(float)
    everywhere: set[str] | None = None
    unattributed = 0.0
    for name, s in seconds.items():
        stack = stacks.get(name, ())
        if not stack:
            unattributed += s
            continue
        own[stack[0].label] += s
        labels = {f.label for f in stack}
        everywhere = labels if everywhere is None else everywhere & labels
        for label in labels:
            inclusive[label] += s
    rows = [
        FunctionTime(k, v, own.get(k, 0.0))
        for k, v in inclusive.items()
        if k not in (everywhere or set())
    ]
    return sorted(rows, key=lambda r: -r.inclusive_s), unattributed


def newest_trace(directory: Path) -> Path:
    traces = sorted(Path(directory).rglob("*.xplane.pb"), key=lambda p: p.stat().st_mtime)
    if not traces:
        raise SrsaError(f"{directory}: no *.xplane.pb trace under it; write one with jax.profiler")
    return traces[-1]


def summarise(directory: Path, top: int = 25) -> str:
    """Markdown table of the `top` functions by inclusive time of the newest trace in
    `directory` against its `program.hlo.txt`."""
    directory = Path(directory)
    if not directory.is_dir():
        raise SrsaError(f"{directory}: no such directory; pass the one given to --profile")
    hlo = directory / HLO_FILE
    if not hlo.is_file():
        raise SrsaError(f"{hlo}: missing; save the compiled program's as_text() there")
    stacks, control = instruction_stacks(hlo.read_text())
    seconds = op_seconds(newest_trace(directory), set(stacks), control)
    total = sum(seconds.values())
    if total <= 0.0:
        raise SrsaError(f"{directory}: the trace has no op of the program in it")
    rows, unattributed = by_function(seconds, stacks)
    lines = [
        f"{total * 1e3:.2f} ms of ops traced ({unattributed / total:.0%} with no Python stack)",
        "| function (file) | inclusive ms | share | self ms |",
        "|---|---:|---:|---:|",
    ]
    for r in rows[:top]:
        lines.append(
            f"| {r.label} | {r.inclusive_s * 1e3:.2f} | {r.inclusive_s / total:.0%} "
            f"| {r.self_s * 1e3:.2f} |"
        )
    loose = sorted((s, n) for n, s in seconds.items() if not stacks.get(n))[::-1][:5]
    if loose:
        lines.append("no stack: " + ", ".join(f"{n} {s * 1e3:.2f} ms" for s, n in loose))
    hint = command_buffer_hint(seconds)
    return "\n".join([*lines, hint] if hint else lines)


def command_buffer_hint(seconds: dict[str, float]) -> str:
    """A line saying how to trace again when most of the time sits in GPU command buffers."""
    total = sum(seconds.values())
    buffered = sum(s for n, s in seconds.items() if n.startswith(COMMAND_BUFFER_PREFIX))
    if total <= 0.0 or buffered <= 0.5 * total:
        return ""
    return (
        f"{buffered / total:.0%} of the time is inside GPU command buffers, whose kernels keep no "
        "stack: trace again with XLA_FLAGS=--xla_gpu_enable_command_buffer= (as the profile "
        "step of make bench-suite does)"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m srsa_jax.tools.profile", description=__doc__)
    parser.add_argument("directory")
    parser.add_argument("--top", type=int, default=25)
    args = parser.parse_args(argv)
    print(summarise(Path(args.directory), args.top))
    return 0


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m srsa_jax.tools.profile")
