"""A correction to the law searched by evolution strategies: ``formation-marl train es``."""
