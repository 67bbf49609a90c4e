"""The ``formation-marl`` command line: a thin dispatcher above ``eval`` and the theory tools.

``formation-marl COMMAND [options]`` runs :func:`formation_marl_cli.main.main`; each
command's own module parses its options (``formation-marl COMMAND --help``).
"""
