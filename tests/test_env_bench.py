"""srsa_jax.tools.env_bench --build-only: the time to load the tasks and build their env, as a
line and a JSON record, without compiling a step."""

import json

from srsa_jax.tasks import SMOKE_TASK_IDS
from srsa_jax.tools import env_bench


def test_build_only_times_the_env_build_and_stops(capsys):
    tasks = ",".join(SMOKE_TASK_IDS[:2])
    assert env_bench.main(["--tasks", tasks, "--build-only"]) == 0
    line, record = capsys.readouterr().out.strip().splitlines()[-2:]
    assert line.startswith("2 tasks loaded in ") and " s, env built in " in line
    record = json.loads(record)
    assert record["bench"] == "env-build" and record["tasks"] == 2
    assert record["tasks_s"] >= 0 and record["env_s"] > 0
