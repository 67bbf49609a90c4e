"""The machine's load, recorded beside every benchmark figure (ratios need a quiet machine)."""

from __future__ import annotations

import subprocess

__all__ = ["uptime"]


def uptime() -> str:
    """``uptime``'s line (load averages), or ``""`` where it cannot run."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""
