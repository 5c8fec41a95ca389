"""The insertion env's per-task arrays (envs.task_data): socket lift and start lift."""

import dataclasses

import numpy as np
import pytest

from envs import insertion, task_data
from srsa_jax.tasks import EASY_TASK_ID, get_task


def test_socket_is_raised_when_the_assembled_plug_reaches_below_its_base():
    task = get_task(EASY_TASK_ID)
    config = insertion.default_config()
    assert task_data.task_arrays(task, config)["socket_lift"] == 0.0
    # Lower the plug's pieces until its bottom is 3 mm under the socket frame's base (as on
    # AutoMate 00471): the socket must rise 3 mm so the assembled plug clears the table.
    drop = min(float(p[:, 2].min()) for p in task.plug_pieces) + 0.003
    through = dataclasses.replace(
        task, plug_pieces=tuple(p - np.array([0.0, 0.0, drop]) for p in task.plug_pieces)
    )
    lift = task_data.task_arrays(through, config)["socket_lift"]
    assert lift == pytest.approx(0.003, abs=1e-7)


def test_the_plug_starts_where_the_lateral_noise_cannot_put_it_into_a_taller_socket_part():
    """A post 12 mm taller than the insertion depth stands 4 mm beside the plug (AutoMate 00308's
    side plate beside its post): with 10 mm of lateral start noise the plug must start above the
    post; 15 mm away the post is out of reach and the start lift is the insertion depth."""
    task = get_task(EASY_TASK_ID)
    noise = insertion.default_config().reset.lateral_noise
    assert task_data.start_clear_lift(task, noise) == pytest.approx(task.insertion_depth)
    plug = np.concatenate(task.plug_pieces)
    bottom, right = float(plug[:, 2].min()), float(plug[:, 0].max())
    top = bottom + task.insertion_depth + 0.012

    def post(gap):
        return np.array(
            [[right + gap + dx, dy, z] for dx in (0.0, 0.005) for dy in (-0.005, 0.005)
             for z in (0.0, top)]
        )  # fmt: skip

    near = dataclasses.replace(task, socket_pieces=(*task.socket_pieces, post(0.004)))
    assert task_data.start_clear_lift(near, noise) == pytest.approx(top - bottom)
    assert task_data.task_arrays(near, insertion.default_config())["start_lift"] == (
        pytest.approx(top - bottom)
    )
    far = dataclasses.replace(task, socket_pieces=(*task.socket_pieces, post(0.015)))
    assert task_data.start_clear_lift(far, noise) == pytest.approx(task.insertion_depth)
