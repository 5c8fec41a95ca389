"""Rendering: the PNG strip by hand, then a short scripted rollout of the easy task to an mp4 and a
strip (skipped, with the reason, where no OpenGL backend works)."""

import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA CPU flag first)
from srsa_jax import render
from srsa_jax.errors import SrsaError
from srsa_jax.tasks import EASY_TASK_ID

# One env compile (reset + step scan): ~650 s on 2 busy cores (load 16), so `-m slow`.
SLOW = pytest.mark.slow
WIDTH, HEIGHT = 160, 120
STEPS = 8


def test_strip_takes_evenly_spaced_frames_and_downscales_them():
    frames = np.zeros((17, 4, 6, 3), np.uint8)
    for t in range(17):
        frames[t] = t * 10
    frames[0, :2, :2] = 40  # one 2 x 2 block of frame 0 averages to 40
    strip = render.strip_image(frames, count=5, downscale=2)
    assert strip.shape == (2, 5 * 3, 3)
    # Frames 0, 4, 8, 12, 16, each a 2 x 3 tile.
    assert [int(strip[1, 3 * k + 2, 0]) for k in range(5)] == [0, 40, 80, 120, 160]
    assert int(strip[0, 0, 0]) == 40


def test_strip_of_fewer_frames_than_asked_uses_them_all():
    frames = np.arange(3, dtype=np.uint8)[:, None, None, None] * np.ones((3, 2, 2, 3), np.uint8)
    strip = render.strip_image(frames, count=8, downscale=1)
    assert strip.shape == (2, 6, 3)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    try:
        render.gl_backend()
    except SrsaError as err:
        pytest.skip(f"no OpenGL backend: {err}")
    out = tmp_path_factory.mktemp("render")
    cfg = render.default_config()
    cfg.width, cfg.height = WIDTH, HEIGHT
    result = render.render_policy(
        EASY_TASK_ID, policy="scripted", out=out / "rollout.mp4", episodes=1,
        png=out / "strip.png", seed=0, steps=STEPS, config=cfg,
    )  # fmt: skip
    return result


@SLOW
def test_render_writes_a_video_of_every_step(rendered):
    import imageio.v2 as imageio

    assert rendered.video.is_file() and rendered.video.stat().st_size > 1000
    with imageio.get_reader(rendered.video) as reader:
        # iter_data: list(reader) would size itself from the reader's length, which is inf.
        frames = np.stack([frame for frame in reader.iter_data()])
    assert frames.shape == (STEPS + 1, HEIGHT, WIDTH, 3)
    # Not a blank image: the scene has texture and the robot.
    assert frames[0].std() > 10.0


@SLOW
def test_render_writes_a_strip_of_eight_frames(rendered):
    import imageio.v2 as imageio

    strip = imageio.imread(rendered.strip)
    k = render.default_config().strip_downscale
    assert strip.shape[:2] == (HEIGHT // k, 8 * (WIDTH // k))
    assert strip.std() > 10.0


def test_unknown_policy_path_is_a_clear_error(tmp_path):
    with pytest.raises(SrsaError, match="no such checkpoint"):
        render.resolve_policy(None, str(tmp_path / "missing"))
