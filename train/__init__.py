"""Training: imitation datasets, behaviour cloning, DAgger, PPO (SB3) and RLlib."""
