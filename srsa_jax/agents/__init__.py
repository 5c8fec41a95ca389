"""The learner: recurrent PPO + self-imitation learning on any brax Env with dict observations.

Modules: networks (actor LSTM + MLP, critic MLP, policy_step), losses (GAE, PPO), sil and replay
(self-imitation learning), train (one jitted iteration, the host loop), checkpoint (orbax),
evaluate (deterministic success rate), point_mass (a tiny test env), bench (`make bench-train`).
This package imports neither envs/ nor srsa_jax.tasks.
"""
