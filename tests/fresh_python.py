"""Run a snippet in a fresh interpreter: for checks of what a job imports (import costs)."""

from __future__ import annotations

import subprocess
import sys


def stdout_words(code: str) -> list[str]:
    """The whitespace-separated words ``code`` prints in a new ``python -c``; it must exit 0."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()
