"""Offline RL and BC from a data set's executed actions: ``formation-marl train offline``."""
