"""jax.distributed behind `srsa --distributed`: settings from flags and environment, a real
two-process run on CPU (gloo collectives) where a pmapped psum adds over both processes, and the
learner over two processes equal to one process with two devices once each process takes its
slice of the env keys (the train.py change docs/multi-gpu.md proposes, applied here in a test
subclass; without it both processes run the same envs and the result differs by 1.4e-3)."""

import os
import socket
import subprocess
import sys

import pytest

from srsa_jax import distributed
from srsa_jax.cli import build_parser
from srsa_jax.errors import SrsaError

TASK = "round8-w12-d15-c0.50-f0.5"


def test_flags_override_srsa_then_jax_environment():
    environ = {
        "SRSA_COORDINATOR_ADDRESS": "10.0.0.1:1234",
        "JAX_COORDINATOR_ADDRESS": "10.0.0.9:9",
        "JAX_NUM_PROCESSES": "4",
        "SRSA_PROCESS_ID": "3",
        "JAX_LOCAL_DEVICE_IDS": "0,1",
    }
    settings = distributed.settings_from(environ=environ)
    assert settings == distributed.DistributedSettings("10.0.0.1:1234", 4, 3, (0, 1))
    settings = distributed.settings_from("h:5", 2, "1", "3", environ=environ)
    assert settings == distributed.DistributedSettings("h:5", 2, 1, (3,))
    assert distributed.settings_from(environ={}) == distributed.DistributedSettings()


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"coordinator_address": "nohost"}, "--coordinator-address 'nohost' is not host:port"),
        ({"num_processes": "two"}, "--num-processes 'two' is not an integer"),
        ({"num_processes": 0}, "must be at least 1"),
        ({"num_processes": 2, "process_id": 2}, "out of range for 2 processes"),
        ({"local_device_ids": "0,x"}, "comma-separated list"),
    ],
)
def test_bad_settings_name_the_flag(kwargs, words):
    with pytest.raises(SrsaError, match=words):
        distributed.settings_from(environ={}, **kwargs)


def test_bad_environment_names_the_variable():
    with pytest.raises(SrsaError, match="JAX_PROCESS_ID '-1'|JAX_PROCESS_ID -1"):
        distributed.settings_from(environ={"JAX_PROCESS_ID": "-1"})
    with pytest.raises(SrsaError, match="SRSA_DISTRIBUTED='maybe'"):
        distributed.enabled(environ={"SRSA_DISTRIBUTED": "maybe"})
    assert distributed.enabled(environ={"SRSA_DISTRIBUTED": "1"})
    assert not distributed.enabled(environ={"SRSA_DISTRIBUTED": "0"})
    assert distributed.enabled(True, environ={})


def test_cli_global_flags_parse():
    args = build_parser().parse_args(
        ["--distributed", "--coordinator", "h:1", "--num-processes", "2", "--process-id", "1"]
        + ["tasks", "show", TASK]
    )
    assert (args.distributed, args.coordinator, args.num_processes, args.process_id) == (
        True,
        "h:1",
        "2",
        "1",
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


WORKER = """
import sys
from srsa_jax.cli import main
rc = main(sys.argv[1:])
assert rc == 0, rc
import jax, jax.numpy as jnp
x = jnp.full((jax.local_device_count(),), float(jax.process_index() + 1))
total = jax.pmap(lambda v: jax.lax.psum(v, "p"), axis_name="p")(x)
print("PSUM", float(total[0]), jax.device_count(), flush=True)
"""


def _clean_env() -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SRSA_", "JAX_"))}
    env["JAX_PLATFORMS"] = "cpu"
    return env


def _run_two_processes(argv_for, timeout: int) -> list[tuple[int, str, str]]:
    """Starts processes 0 and 1 with argv_for(i) at once (they meet at the coordinator); their
    (returncode, stdout, stderr), killing any still running when one fails or times out."""
    procs = [
        subprocess.Popen(
            argv_for(i),
            env=_clean_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outputs = []
    try:
        for proc in procs:
            out, err = proc.communicate(timeout=timeout)
            outputs.append((proc.returncode, out, err))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
    return outputs


def test_two_processes_see_each_other_through_the_cli():
    port = _free_port()
    outputs = _run_two_processes(
        lambda i: (
            [sys.executable, "-c", WORKER, "--distributed", "--coordinator"]
            + [f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)]
            + ["tasks", "show", TASK]
        ),
        timeout=180,
    )
    for i, (rc, out, err) in enumerate(outputs):
        assert rc == 0, err[-3000:]
        assert f"jax.distributed: process {i} of 2, 1 local of 2 devices" in err
        assert TASK in out  # the subcommand itself ran
        assert "PSUM 3.0 2" in out  # 1 + 2: the collective spans both processes


def test_cli_without_a_coordinator_is_a_one_line_error():
    env = _clean_env()
    env["SRSA_DISTRIBUTED"] = "1"
    done = subprocess.run(
        [sys.executable, "-m", "srsa_jax", "tasks", "show", TASK],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    assert done.stderr.startswith("srsa: error: jax.distributed could not start")
    assert len(done.stderr.strip().splitlines()) == 1


# ----- the learner over two processes, with the seeding changes docs/multi-gpu.md proposes -----

LEARNER = [
    "ppo.horizon=8",
    "episode_length=12",
    "ppo.num_epochs=2",
    "ppo.learning_rate=1e-3",
    "sil.enabled=False",
    "network.lstm_size=8",
    "network.actor_hidden_sizes=(16,)",
    "network.critic_hidden_sizes=(16,)",
]
ENVS_PER_DEVICE = 8


def _learner_params(processes: int) -> list:
    """3 iterations on 2 devices in all: one process with 2 devices, or (under jax.distributed)
    this process's 1 of 2. train.Trainer gives each process its slice of the global env keys and
    draws the action noise per global env slot from one shared loop key."""
    import jax
    import numpy as np

    from srsa_jax.agents import point_mass, train
    from srsa_jax.agents.config import default_config
    from srsa_jax.config import apply_overrides

    local = 2 // processes
    envs = ENVS_PER_DEVICE * local
    config = apply_overrides(
        default_config(), LEARNER + [f"num_envs={envs}", f"ppo.minibatch_size={envs * 8}"]
    )
    assert jax.device_count() == 2 and jax.local_device_count() == local, jax.devices()
    trainer = train.Trainer(point_mass.PointMass(), config)
    state = trainer.init_state(0)
    for _ in range(3):
        state, _ = trainer.iteration(state)
    return [np.asarray(x).ravel().tolist() for x in jax.tree.leaves(train.member(state.params))]


@pytest.mark.slow  # three learner processes: 47-73 s on 2 CPU cores (make test-slow)
def test_learner_on_two_processes_equals_one_process_with_two_devices():
    import json

    from test_multidevice_learner import run_in_subprocess

    reference = run_in_subprocess("test_distributed", "_learner_params", 1, devices=2)
    port = _free_port()
    script = (
        f"import sys, json; sys.path.insert(0, {os.path.dirname(__file__)!r}); import srsa_jax; "
        "from srsa_jax import distributed as d; "
        f"d.initialize(d.settings_from('127.0.0.1:{port}', 2, sys.argv[1])); "
        "import test_distributed as t; print('RESULT ' + json.dumps(t._learner_params(2)))"
    )
    outputs = []
    for rc, out, err in _run_two_processes(
        lambda i: [sys.executable, "-c", script, str(i)], timeout=300
    ):
        assert rc == 0, err[-3000:]
        line = [x for x in out.splitlines() if x.startswith("RESULT ")][-1]
        outputs.append(json.loads(line[len("RESULT ") :]))
    import numpy as np

    for params in outputs:
        for a, b in zip(params, reference, strict=True):
            # the tolerance of test_multidevice_learner: a thousandth of one Adam step
            np.testing.assert_allclose(a, b, atol=1e-6, rtol=0)
