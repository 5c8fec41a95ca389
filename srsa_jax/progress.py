"""How long jobs print durations and time left (H:MM:SS, "?" where it is not known yet), and a
heartbeat that says what is going on during a long silent step."""

import math
import sys
import time


def format_duration(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "?"
    seconds = max(0, int(seconds))
    return f"{seconds // 3600:d}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


class Heartbeat:
    """Breaks long silences: while open, a daemon thread prints `  ... <what>: M:SS so far` to
    stderr whenever nothing was said for `every_s` seconds (a first compile can take minutes).
    `say(line)` prints a line and restarts the silence; `what` names what is going on now."""

    def __init__(self, what: str, every_s: float = 30.0, stream=None):
        import threading

        self.what = what
        self.every_s = every_s
        self.stream = stream
        self._last = self._since = time.monotonic()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> "Heartbeat":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)

    def _out(self):
        return self.stream or sys.stderr

    def set(self, what: str) -> None:
        """A new activity: its `so far` counts from now."""
        with self._lock:
            self.what, self._since = what, time.monotonic()

    def say(self, *parts, **kwargs) -> None:
        """print(*parts) to stdout (a `print_fn`), and restart the silence."""
        with self._lock:
            print(*parts, **kwargs, flush=True)
            self._last = time.monotonic()

    def _run(self) -> None:
        while not self._stop.wait(min(1.0, self.every_s)):
            with self._lock:
                now = time.monotonic()
                if now - self._last < self.every_s:
                    continue
                line = f"  ... {self.what}: {format_duration(now - self._since)} so far"
                print(line, file=self._out(), flush=True)
                self._last = now


class ChunkProgress:
    """A `progress(name, chunk, num_chunks, loss)` callback for chunked training loops: a line
    every 5% of a loop's chunks with its loss, time so far and time left, said through `say`
    (a Heartbeat's, so the silence restarts)."""

    def __init__(self, prefix: str, say=print, parts: int = 20):
        self.prefix, self.say, self.parts = prefix, say, parts
        self._name, self._start = None, 0.0

    def __call__(self, name: str, chunk: int, num_chunks: int, loss) -> None:
        if name != self._name:
            self._name, self._start = name, time.monotonic()
        every = max(1, num_chunks // self.parts)
        if (chunk + 1) % every and chunk != num_chunks - 1:
            return
        spent = time.monotonic() - self._start
        left = spent / (chunk + 1) * (num_chunks - chunk - 1)
        value = float(getattr(loss, "mean", lambda: loss)())
        self.say(
            f"{self.prefix}{name} {chunk + 1}/{num_chunks} chunks, loss {value:.4g}, "
            f"{format_duration(spent)} so far, ~{format_duration(left)} left of it"
        )
