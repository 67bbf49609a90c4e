"""``python -m formation_marl_cli COMMAND [options]``, the same as ``formation-marl``."""

import sys

from formation_marl_cli.main import main

sys.exit(main())
