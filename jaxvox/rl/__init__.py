"""Reinforcement learning on `jaxvox.envs`: the padded policy (`policy`), PPO's parts
(`ppo_core`: normalisers, GAE, losses), the batched PPO program (`ppo`) and training it a few
updates per call (`stepwise`)."""
