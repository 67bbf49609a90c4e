"""Gains of the paper's law fitted on training formations: ``formation-marl train gains``."""
