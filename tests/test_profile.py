"""srsa_jax.tools.profile: device time by Python function from a trace and the program's text."""

import jax
import jax.numpy as jnp
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax)
from srsa_jax.errors import SrsaError
from srsa_jax.tools import profile
from srsa_jax.tools.profile import Frame


def _inner(x):
    return jnp.sin(x) * 3.0


def _middle(x):
    return _inner(x) + 1.0


def _heavy(x):
    def body(_, y):
        return jnp.tanh(y @ y) / 64.0

    return jax.lax.fori_loop(0, 20, body, x)


def _light(x):
    return x.sum()


def _program(x):
    return _light(x) + _heavy(x).sum()


def test_stacks_follow_the_python_calls_innermost_first():
    text = jax.jit(_middle).lower(jnp.ones(8)).compile().as_text()
    stacks, _ = profile.instruction_stacks(text)
    inner = [s for s in stacks.values() if s and s[0].function == "_inner"]
    assert inner, stacks
    assert [f.function for f in inner[0][:2]] == ["_inner", "_middle"]
    assert inner[0][0].file.endswith("test_profile.py") and inner[0][0].line > 0


def test_by_function_charges_each_op_to_every_function_on_its_stack():
    main, a, b = (Frame("m.py", n, 1) for n in ("main", "a", "b"))
    stacks = {"op1": (b, a, main), "op2": (a, main), "op3": (main,), "op4": ()}
    rows, unattributed = profile.by_function(
        {"op1": 2.0, "op2": 3.0, "op3": 5.0, "op4": 7.0}, stacks
    )
    got = {r.label: (r.inclusive_s, r.self_s) for r in rows}
    # main is on every op's stack (the caller), so it is left out; op4 has no stack.
    assert got == {"a (m.py)": (5.0, 3.0), "b (m.py)": (2.0, 2.0)}
    assert [r.label for r in rows] == ["a (m.py)", "b (m.py)"]
    assert unattributed == 7.0


def test_a_cpu_trace_puts_the_loop_heavy_function_first(tmp_path):
    x = jnp.ones((256, 256)) / 256.0
    compiled = jax.jit(_program).lower(x).compile()
    jax.block_until_ready(compiled(x))
    with jax.profiler.trace(str(tmp_path)):
        jax.block_until_ready(compiled(x))
    (tmp_path / profile.HLO_FILE).write_text(compiled.as_text())
    stacks, control = profile.instruction_stacks(compiled.as_text())
    assert any(name.startswith("while") for name in control)
    seconds = profile.op_seconds(profile.newest_trace(tmp_path), set(stacks), control)
    assert not any(name in control for name in seconds)  # loops count through their bodies
    rows, _ = profile.by_function(seconds, stacks)
    times = {r.label.split(" ")[0]: r.inclusive_s for r in rows}
    assert "_heavy" in times and times["_heavy"] > 5 * times.get("_light", 0.0), times
    table = profile.summarise(tmp_path)
    assert "| _heavy (test_profile.py) |" in table


def test_missing_inputs_are_named(tmp_path):
    with pytest.raises(SrsaError, match="program.hlo.txt: missing"):
        profile.summarise(tmp_path)
    (tmp_path / profile.HLO_FILE).write_text("HloModule m\n")
    with pytest.raises(SrsaError, match="no \\*.xplane.pb trace"):
        profile.summarise(tmp_path)


def test_a_trace_mostly_in_command_buffers_says_how_to_trace_again():
    # A GPU trace at batch 8192 (H200): 92% of the time in command buffers, without stacks.
    seconds = {"command_buffer_560": 0.90, "command_buffer_574": 0.16, "fusion.12": 0.10}
    hint = profile.command_buffer_hint(seconds)
    assert hint.startswith("91% of the time is inside GPU command buffers")
    assert "XLA_FLAGS=--xla_gpu_enable_command_buffer=" in hint
    assert profile.command_buffer_hint({"command_buffer_1": 0.4, "fusion.1": 0.6}) == ""
    assert profile.command_buffer_hint({}) == ""
