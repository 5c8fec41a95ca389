"""Videos of a policy (scripted or learned) on the insertion env: MJX rollout, mujoco.Renderer.

The rollout runs in MJX (vmapped over episodes, one jitted scan) and records qpos, qvel and the
mocap poses at every policy step; each recorded state is copied into a mujoco.MjData of the
task's MjModel, forwarded, and rendered offscreen from a camera looking at the socket. Frames go
to an mp4 (imageio with its ffmpeg plugin) and, optionally, a PNG strip of a few evenly spaced
frames side by side.

OpenGL backend: MuJoCo fixes its GL context class when it is first imported, from MUJOCO_GL. When
the user has not set MUJOCO_GL, this module probes "egl" then "osmesa" in a subprocess (a failed
context creation can abort the process) and installs the first that works, also when mujoco was
imported before (`_use_gl_backend`). EGL works on GPU machines and, through Mesa's software
driver, on CPU machines; OSMesa needs libosmesa6.
"""

import copy
import dataclasses
import functools
import importlib
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import struct

from srsa_jax.errors import SrsaError

GL_BACKENDS = ("egl", "osmesa")
STRIP_FRAMES = 8

_PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=".1"/></worldbody></mujoco>')
r = mujoco.Renderer(m, 16, 16)
r.update_scene(mujoco.MjData(m))
r.render()
"""


def default_config() -> ml_collections.ConfigDict:
    cfg = ml_collections.ConfigDict()
    cfg.width = 640
    cfg.height = 480
    cfg.camera_distance = 0.3  # m from the look-at point
    cfg.camera_azimuth = 140.0  # deg
    cfg.camera_elevation = -18.0  # deg
    cfg.lookat_height = 0.04  # m above the socket origin
    cfg.strip_frames = STRIP_FRAMES
    cfg.strip_downscale = 2  # strip frames are this many times smaller than the video's
    cfg.quality = 7  # imageio-ffmpeg quality, 0-10
    return cfg


# ----------------------------------------------------------------------------- GL backend


def _probe_backend(name: str) -> str | None:
    """None if a tiny offscreen render works with MUJOCO_GL=name in a fresh process, else why."""
    env = dict(os.environ, MUJOCO_GL=name)
    if name in ("egl", "osmesa"):
        env.setdefault("PYOPENGL_PLATFORM", name)
    try:
        run = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=60
        )
    except subprocess.TimeoutExpired:
        return "timed out"
    if run.returncode == 0:
        return None
    lines = [ln for ln in (run.stderr or "").strip().splitlines() if ln.strip()]
    return lines[-1] if lines else f"exit code {run.returncode}"


def _use_gl_backend(name: str) -> None:
    """Makes mujoco.Renderer use backend `name`, also when mujoco was imported earlier.

    Isolated workaround: MuJoCo chooses `rendering.classic.gl_context.GLContext` once at import;
    the Renderer looks that attribute up at construction, so replacing it switches the backend.
    """
    os.environ["MUJOCO_GL"] = name
    if name in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", name)
    module = importlib.import_module(f"mujoco.{name}")
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:  # older mujoco: the module sits at the top level
        from mujoco import gl_context
    gl_context.GLContext = module.GLContext


@functools.lru_cache(maxsize=1)
def gl_backend() -> str:
    """The GL backend in use (set up once per process); SrsaError when none works."""
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    if requested:
        return requested
    reasons = []
    for name in GL_BACKENDS:
        why = _probe_backend(name)
        if why is None:
            _use_gl_backend(name)
            return name
        reasons.append(f"{name}: {why}")
    raise SrsaError(
        "no OpenGL backend for offscreen rendering works (" + "; ".join(reasons) + "): set "
        "MUJOCO_GL=egl with libEGL and a driver (apt-get install libegl1 libgl1-mesa-dri, or the "
        "NVIDIA driver on a GPU machine), or MUJOCO_GL=osmesa with apt-get install libosmesa6"
    )


def make_renderer(model, height: int, width: int):
    """mujoco.Renderer of a copy of `model` with a brighter headlight and an offscreen buffer of
    at least the frame size."""
    import mujoco

    backend = gl_backend()
    model = copy.copy(model)  # the caller's model keeps its visual settings
    headlight = model.vis.headlight
    headlight.ambient[:] = np.maximum(headlight.ambient, 0.35)
    headlight.diffuse[:] = np.maximum(headlight.diffuse, 0.55)
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
    try:
        return mujoco.Renderer(model, height=int(height), width=int(width))
    except Exception as err:  # mujoco raises several types for a missing GL
        raise SrsaError(
            f"mujoco.Renderer failed with MUJOCO_GL={backend} ({err}); try MUJOCO_GL=egl "
            "(libegl1 libgl1-mesa-dri) or MUJOCO_GL=osmesa (libosmesa6)"
        ) from err


# ----------------------------------------------------------------------------- rollouts


class RenderTrace(struct.PyTreeNode):
    """States of E episodes at T + 1 instants (the reset and after each step)."""

    qpos: jax.Array  # (E, T + 1, nq)
    qvel: jax.Array  # (E, T + 1, nv)
    mocap_pos: jax.Array  # (E, T + 1, nmocap, 3)
    mocap_quat: jax.Array  # (E, T + 1, nmocap, 4)
    success: jax.Array  # (E, T + 1)
    socket_pos: jax.Array  # (E, 3)


@dataclasses.dataclass(frozen=True)
class Policy:
    """A batched policy: carry0 = init(batch); (carry, action) = act(carry, state, t)."""

    name: str
    init: object
    act: object


def scripted_policy(env) -> Policy:
    from envs.scripted import scripted_insertion_action

    return Policy(
        name="scripted",
        init=lambda batch: jnp.zeros((batch,)),
        act=lambda carry, state, t: (carry, scripted_insertion_action(env, state)),
    )


def learned_policy(path) -> Policy:
    """A saved policy (srsa_jax.agents.checkpoint.load_policy), deterministic."""
    from srsa_jax.agents import checkpoint, networks

    infer, meta = checkpoint.load_policy(path)
    lstm_size = int(meta.get("lstm_size", 256))

    def act(carry, state, t):
        obs = state.obs["state"]
        episode_start = jnp.full(obs.shape[:1], t == 0, dtype=jnp.float32)
        return infer(carry, obs, episode_start)

    return Policy(
        name=str(path),
        init=lambda batch: networks.init_policy_carry(batch, lstm_size),
        act=act,
    )


def resolve_policy(env, policy) -> Policy:
    if isinstance(policy, Policy):
        return policy
    if policy in (None, "scripted"):
        return scripted_policy(env)
    if not Path(policy).exists():
        raise SrsaError(
            f"--policy {policy!r}: no such checkpoint; pass 'scripted' or a policy path"
        )
    return learned_policy(policy)


def rollout_trace(env, policy: Policy, task_index: int, episodes: int, seed: int, steps: int):
    """RenderTrace (numpy) of `episodes` episodes of `steps` policy steps, all at once."""
    reset = jax.vmap(env.reset_task)
    step = jax.vmap(env.step)
    mocap = env.index.socket_mocap

    def snapshot(state):
        d = state.pipeline_state
        return (d.qpos, d.qvel, d.mocap_pos, d.mocap_quat, state.metrics["success"])

    @jax.jit
    def run(keys, task_indices):
        state = reset(keys, task_indices)
        carry = policy.init(keys.shape[0])

        def body(loop, t):
            state, carry = loop
            carry, action = policy.act(carry, state, t)
            state = step(state, action)
            return (state, carry), snapshot(state)

        _, trace = jax.lax.scan(body, (state, carry), jnp.arange(steps))
        first = snapshot(state)
        full = jax.tree.map(
            lambda a, b: jnp.concatenate([a[None], b], axis=0).swapaxes(0, 1), first, trace
        )
        return full, state.pipeline_state.mocap_pos[:, mocap]

    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    (qpos, qvel, mpos, mquat, success), socket_pos = run(
        keys, jnp.full((episodes,), task_index, jnp.int32)
    )
    return jax.tree.map(
        np.asarray,
        RenderTrace(
            qpos=qpos, qvel=qvel, mocap_pos=mpos, mocap_quat=mquat, success=success,
            socket_pos=socket_pos,
        ),
    )  # fmt: skip


def render_frames(model, trace: RenderTrace, cfg: ml_collections.ConfigDict) -> np.ndarray:
    """(E, T + 1, H, W, 3) uint8 frames of a trace, camera on each episode's socket."""
    import mujoco

    renderer = make_renderer(model, cfg.height, cfg.width)
    data = mujoco.MjData(model)
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.distance = float(cfg.camera_distance)
    camera.azimuth = float(cfg.camera_azimuth)
    camera.elevation = float(cfg.camera_elevation)
    episodes, instants = trace.qpos.shape[:2]
    frames = np.zeros((episodes, instants, cfg.height, cfg.width, 3), np.uint8)
    try:
        for e in range(episodes):
            camera.lookat[:] = trace.socket_pos[e] + np.array([0.0, 0.0, cfg.lookat_height])
            for t in range(instants):
                data.qpos[:] = trace.qpos[e, t]
                data.qvel[:] = trace.qvel[e, t]
                data.mocap_pos[:] = trace.mocap_pos[e, t]
                data.mocap_quat[:] = trace.mocap_quat[e, t]
                mujoco.mj_forward(model, data)
                renderer.update_scene(data, camera)
                frames[e, t] = renderer.render()
    finally:
        renderer.close()
    return frames


def strip_image(frames: np.ndarray, count: int, downscale: int) -> np.ndarray:
    """`count` evenly spaced frames of (N, H, W, 3) side by side, each `downscale` times smaller:
    (H // downscale, count * (W // downscale), 3)."""
    n, h, w = frames.shape[:3]
    picks = np.linspace(0, n - 1, num=min(count, n)).round().astype(int)
    k = max(1, int(downscale))
    hh, ww = h // k, w // k
    tiles = [
        frames[i, : hh * k, : ww * k].reshape(hh, k, ww, k, 3).mean(axis=(1, 3)) for i in picks
    ]
    return np.concatenate(tiles, axis=1).round().astype(np.uint8)


@dataclasses.dataclass(frozen=True)
class RenderResult:
    video: Path
    strip: Path | None
    frames: int  # per episode
    frame_shape: tuple[int, int]  # (height, width)
    success: tuple[bool, ...]  # latched success of each episode at its end
    backend: str


def render_policy(
    task_id: str,
    policy="scripted",
    out="rollout.mp4",
    episodes: int = 1,
    png=None,
    seed: int = 0,
    steps: int | None = None,
    config: ml_collections.ConfigDict | None = None,
    env_config: ml_collections.ConfigDict | None = None,
    env=None,
) -> RenderResult:
    """Rolls out `policy` ('scripted' or a saved policy path) on `task_id` and writes the video
    (episodes one after another) and, if `png` is given, a strip of frames of the first episode.

    `env` may be passed to reuse a built env (it must hold `task_id`).
    """
    import imageio.v2 as imageio

    cfg = config if config is not None else default_config()
    if episodes < 1:
        raise SrsaError(f"--episodes {episodes}: render at least one episode")
    backend = gl_backend()  # fail before the (long) rollout if no GL works
    if env is None:
        from envs.insertion import make_env

        env = make_env(task_id, env_config)
    if task_id not in env.task_ids:
        raise SrsaError(f"task {task_id!r} is not in the env given to render_policy")
    task_index = env.task_ids.index(task_id)
    steps = int(steps if steps is not None else env.config.episode_length)
    trace = rollout_trace(env, resolve_policy(env, policy), task_index, episodes, seed, steps)
    frames = render_frames(env.mj_models[task_index], trace, cfg)

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fps = max(1, int(round(1.0 / env.dt)))
    tmp = out.with_name(f".{out.stem}.tmp{out.suffix}")
    try:
        with imageio.get_writer(tmp, fps=fps, quality=cfg.quality, macro_block_size=8) as writer:
            for episode in frames:
                for frame in episode:
                    writer.append_data(frame)
        os.replace(tmp, out)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
    strip_path = None
    if png is not None:
        from srsa_jax.io import atomic_write_bytes

        strip = strip_image(frames[0], cfg.strip_frames, cfg.strip_downscale)
        strip_path = Path(png)
        atomic_write_bytes(strip_path, imageio.imwrite("<bytes>", strip, format="png"))
    return RenderResult(
        video=out,
        strip=strip_path,
        frames=int(frames.shape[1]),
        frame_shape=(int(cfg.height), int(cfg.width)),
        success=tuple(bool(s) for s in trace.success[:, -1] > 0.5),
        backend=backend,
    )
