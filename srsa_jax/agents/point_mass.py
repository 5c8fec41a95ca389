"""A tiny, fast brax Env for testing the learner: a 2-D point mass that must reach a goal.

Same interface as the insertion env: dict obs with "state" (actor) and "privileged_state"
(critic, here with the velocity and distance the actor does not see), fixed-length episodes (the
time limit comes from the training wrapper), a latched `success` metric, dense or sparse reward.
"""

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from flax import struct
from ml_collections import ConfigDict

# Learner overrides sized for this env: small networks and batches with which the learner takes
# it past 0.8 success on a CPU (the learning tests and the experiments' test world).
SMALL_LEARNER = (
    "num_envs=64",
    "ppo.horizon=16",
    "ppo.minibatch_size=256",
    "ppo.num_epochs=4",
    "ppo.learning_rate=1e-3",
    "sil.learning_rate=1e-3",
    "sil.batch_size=256",
    "sil.capacity=4096",
    "network.lstm_size=32",
    "network.actor_hidden_sizes=(64, 64)",
    "network.critic_hidden_sizes=(64, 64)",
)


def default_config() -> ConfigDict:
    cfg = ConfigDict()
    cfg.episode_length = 32
    cfg.dt = 0.1
    cfg.max_speed = 1.0  # action (in [-1, 1]^2) times max_speed = velocity command
    cfg.velocity_smoothing = 0.5  # velocity = s * old + (1 - s) * command
    cfg.goal_radius = 0.1  # success when the distance first drops below this
    cfg.arena = 1.0  # start and goal uniform in [-arena, arena]^2
    cfg.reward_mode = "dense"  # dense: progress toward the goal + bonus; sparse: bonus only
    cfg.progress_scale = 1.0
    cfg.success_bonus = 1.0
    cfg.terminate_on_success = False
    # reset_task(rng, t): task t moves at max_speed / (1 + t * task_slowdown), so tasks differ
    cfg.num_tasks = 1
    cfg.task_slowdown = 0.5
    return cfg


@struct.dataclass
class PointMassState:
    position: jax.Array  # [2]
    velocity: jax.Array  # [2]
    goal: jax.Array  # [2]
    success: jax.Array  # scalar float, latched
    task: jax.Array  # int32 scalar, the task index
    # [0]: empty, like mjx.Data.act of a model without actuator states, so that the learner's
    # checkpoints are tested against zero-size arrays (orbax cannot save them as they are).
    actuator_state: jax.Array


class PointMass(Env):
    def __init__(self, config: ConfigDict | None = None):
        self.config = config or default_config()
        self.episode_length = int(self.config.episode_length)

    @property
    def num_tasks(self) -> int:
        return int(self.config.num_tasks)

    def reset(self, rng: jax.Array) -> State:
        """A fresh episode of task 0 (the only one unless config.num_tasks > 1)."""
        return self.reset_task(rng, jnp.zeros((), jnp.int32))

    def reset_task(self, rng: jax.Array, task_index: jax.Array) -> State:
        key_start, key_goal = jax.random.split(rng)
        arena = self.config.arena
        sim = PointMassState(
            position=jax.random.uniform(key_start, (2,), minval=-arena, maxval=arena),
            velocity=jnp.zeros(2),
            goal=jax.random.uniform(key_goal, (2,), minval=-arena, maxval=arena),
            success=jnp.zeros(()),
            task=jnp.asarray(task_index, jnp.int32),
            actuator_state=jnp.zeros((0,)),
        )
        zero = jnp.zeros(())
        metrics = {"success": zero, "distance": self._distance(sim)}
        return State(sim, self._obs(sim), zero, zero, metrics)

    def step(self, state: State, action: jax.Array) -> State:
        cfg = self.config
        sim: PointMassState = state.pipeline_state
        speed = cfg.max_speed / (1.0 + sim.task * cfg.task_slowdown)
        command = jnp.clip(action, -1.0, 1.0) * speed
        s = cfg.velocity_smoothing
        velocity = s * sim.velocity + (1.0 - s) * command
        position = sim.position + cfg.dt * velocity
        moved = sim.replace(position=position, velocity=velocity)
        distance = self._distance(moved)
        reached = (distance < cfg.goal_radius).astype(jnp.float32)
        newly = reached * (1.0 - sim.success)
        moved = moved.replace(success=jnp.maximum(sim.success, reached))
        progress = self._distance(sim) - distance
        if cfg.reward_mode == "dense":
            reward = cfg.progress_scale * progress + cfg.success_bonus * newly
        else:
            reward = cfg.success_bonus * newly
        done = moved.success if cfg.terminate_on_success else jnp.zeros(())
        metrics = {"success": moved.success, "distance": distance}
        return state.replace(
            pipeline_state=moved, obs=self._obs(moved), reward=reward, done=done, metrics=metrics
        )

    @staticmethod
    def _distance(sim: PointMassState) -> jax.Array:
        return jnp.linalg.norm(sim.goal - sim.position)

    def _obs(self, sim: PointMassState) -> dict:
        to_goal = sim.goal - sim.position
        actor = jnp.concatenate([sim.position, sim.goal, to_goal])
        critic = jnp.concatenate(
            [
                sim.position,
                sim.velocity,
                sim.goal,
                to_goal,
                self._distance(sim)[None],
                sim.success[None],
            ]
        )
        return {"state": actor, "privileged_state": critic}

    @property
    def observation_size(self):
        return {"state": (6,), "privileged_state": (10,)}

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "jax"
