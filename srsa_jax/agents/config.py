"""The learner's `default_config()`: seed Table 1 (PPO + SIL) plus run settings.

Every value is overridable from the CLI with `--set key=value` (srsa_jax.config.apply_overrides).
Batch sizes are totals over all local devices; each device takes an equal share.
"""

from ml_collections import ConfigDict

# The paper's epoch: AutoMate's rl_games epoch of 256 envs x horizon 32 samples.
PAPER_EPOCH_SAMPLES = 256 * 32


def default_config() -> ConfigDict:
    cfg = ConfigDict()
    cfg.seed = 0
    cfg.num_envs = 4096
    cfg.total_env_steps = 50_000_000
    # Wall-clock budget in seconds from the start of train(), compilation included; when it runs
    # out the run evaluates, checkpoints and stops as if it had reached total_env_steps. 0 = none.
    cfg.time_limit_s = 0.0
    # None: take the episode length from the env (its `episode_length` attribute or config).
    cfg.episode_length = None
    # Auto-reset (agents/wrappers.py): "batch" = a fresh randomised reset of all envs when they
    # all finish together (fixed-length episodes), else the cached first state; "cached" = always
    # the cached first state (brax default); "every_step" = a fresh reset for every episode.
    cfg.reset_mode = "batch"
    cfg.success_key = "success"

    cfg.network = ConfigDict()
    cfg.network.lstm_size = 256
    cfg.network.actor_hidden_sizes = (256, 128, 64)
    cfg.network.critic_hidden_sizes = (256, 128, 64)
    # "float32" or "bfloat16": the dtype of the learner's matmuls and activations (rollout and
    # updates); parameters, LSTM carry, losses and optimiser stay f32, evaluation runs f32
    cfg.network.compute_dtype = "float32"
    # LSTM steps a PPO unroll's scan runs per loop trip (jax.lax.scan unroll): fewer trips of a
    # latency-bound loop; the same numbers
    cfg.network.lstm_unroll = 1

    cfg.ppo = ConfigDict()
    cfg.ppo.horizon = 32
    cfg.ppo.learning_rate = 1e-4
    cfg.ppo.gamma = 0.99
    cfg.ppo.gae_lambda = 0.95
    cfg.ppo.entropy_coef = 0.0
    cfg.ppo.critic_coef = 2.0
    cfg.ppo.clip_eps = 0.2
    cfg.ppo.clip_value = True  # rl_games clips the value update to +-clip_eps around the old one
    cfg.ppo.bounds_loss_coef = 1e-4  # rl_games soft bound on the mean beyond +-1.1
    cfg.ppo.max_grad_norm = 1.0  # global-norm clip over actor and critic; None = no clip
    cfg.ppo.critic_learning_rate = None  # None = ppo.learning_rate
    cfg.ppo.minibatch_size = 8192  # transitions (= sequences x sequence_length)
    # truncated BPTT length: a rollout of `horizon` steps is cut into sequences of this many
    # steps, each starting from the carry the rollout recorded; None = the horizon
    cfg.ppo.sequence_length = None
    cfg.ppo.num_epochs = 8
    cfg.ppo.normalize_advantages = True

    cfg.sil = ConfigDict()
    cfg.sil.enabled = True
    cfg.sil.capacity = 100_000
    cfg.sil.batch_size = 8192
    cfg.sil.alpha = 0.6  # priority exponent
    cfg.sil.value_coef = 0.01  # beta
    cfg.sil.loss_weight = 1.0
    cfg.sil.num_updates = 1
    # one update's batch taken in this many equal slices whose gradients are averaged before
    # the step: the same update, a slice's activations in memory at a time
    cfg.sil.microbatches = 1
    cfg.sil.learning_rate = 1e-4

    cfg.eval = ConfigDict()
    cfg.eval.interval = 50  # iterations; 0 = only at the end
    cfg.eval.episodes = 256

    cfg.checkpoint = ConfigDict()
    cfg.checkpoint.interval = 50  # iterations
    cfg.checkpoint.keep = 3
    cfg.checkpoint.save_env_state = True  # False: resume re-seeds the env reset (see checkpoint.py)
    cfg.checkpoint.save_replay = True

    cfg.log_interval = 1  # iterations between console lines
    return cfg


def presets() -> dict[str, dict]:
    """Named override sets for `srsa train --preset`."""
    return {
        "gpu": {"num_envs": 4096, "ppo.minibatch_size": 8192, "sil.batch_size": 8192},
        # AutoMate's rl_games setting behind the paper's epochs: 256 envs x horizon 32 a member,
        # 16 minibatches of 512 transitions in LSTM sequences of 4, 8 mini-epochs, no global
        # gradient clip, the critic at 1e-3; SIL as the seed's Table 1: one update of 8192 an
        # iteration (its gradient over 16 slices of 512)
        "paper": {
            "ppo.max_grad_norm": None,
            "ppo.critic_learning_rate": 1e-3,
            "num_envs": 256,
            "ppo.minibatch_size": 512,
            "ppo.sequence_length": 4,
            # the whole 4-step sequence in one loop trip: no per-step buffers in the PPO update
            "network.lstm_unroll": 4,
            "sil.batch_size": 8192,
            "sil.num_updates": 1,
            "sil.microbatches": 16,
            "sil.capacity": 32768,
            "eval.episodes": 128,
            # at 256 envs the env states and episode rings are over half a member's state (117
            # members: 23 GB a checkpoint with them, 10.5 GB without); a resume re-seeds them
            "checkpoint.save_env_state": False,
            "checkpoint.keep": 2,
        },
        "cpu-smoke": {
            "num_envs": 8,
            "total_env_steps": 8 * 32 * 4,
            "ppo.minibatch_size": 128,
            "ppo.num_epochs": 2,
            "sil.batch_size": 128,
            "sil.capacity": 4096,
            "eval.interval": 0,
            "eval.episodes": 8,
            "checkpoint.interval": 0,  # only at the end (each checkpoint is evaluated)
        },
    }


def preset_config(name: str, overrides=()) -> ConfigDict:
    """default_config() with the named preset's values, then `key=value` overrides."""
    from srsa_jax.config import apply_overrides
    from srsa_jax.errors import SrsaError

    table = presets()
    if name not in table:
        raise SrsaError(f"unknown preset {name!r}; use one of: {', '.join(sorted(table))}")
    config = apply_overrides(default_config(), [f"{k}={v!r}" for k, v in table[name].items()])
    return apply_overrides(config, list(overrides))
