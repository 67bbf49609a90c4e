"""The ``formation-marl`` command: ``paper``, ``eval`` and ``analyze`` subcommands."""

from __future__ import annotations

import sys
from typing import Optional, Sequence

USAGE = """usage: formation-marl {paper,eval,analyze} [options]

  paper     simulate the paper's three examples with the expert (figures + final-error table)
  eval      score policies against the expert on the task suite
  analyze   the paper's theory for a formation: eigenvalues, convergence rates, stability

Run `formation-marl COMMAND --help` for a command's options."""


def main(argv: Optional[Sequence[str]] = None) -> int:
    arguments = list(sys.argv[1:] if argv is None else argv)
    if not arguments or arguments[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if arguments else 2
    command, rest = arguments[0], arguments[1:]
    if command == "paper":
        from eval.paper_examples import main as run
    elif command == "analyze":
        from formation_marl.analysis import main as run
    else:
        print(f"formation-marl: unknown command {command!r}\n\n{USAGE}", file=sys.stderr)
        return 2
    return run(rest)


if __name__ == "__main__":
    sys.exit(main())
