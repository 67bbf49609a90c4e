"""``formation-marl train apg``: a correction to the law trained by the analytic policy gradient."""
