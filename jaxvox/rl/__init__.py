"""Reinforcement learning on `jaxvox.envs`: the padded policy (`policy`), PPO's pieces
(`ppo_core`: normalisers, GAE, losses), the batched PPO program (`ppo`) and training it in
pieces (`pieces`)."""
