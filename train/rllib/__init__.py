"""PPO on Ray RLlib, on one machine or a cluster: ``formation-marl train rllib`` (the ``[rllib]`` extra)."""
