"""Evaluation: the task suite, scores against the expert, plots, and the CLI."""
