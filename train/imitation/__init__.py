"""Behaviour cloning and DAgger: ``formation-marl train bc`` and ``train dagger``."""
