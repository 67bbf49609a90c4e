"""PPO (Stable-Baselines3) with one policy shared by every agent: ``formation-marl train ppo``."""
