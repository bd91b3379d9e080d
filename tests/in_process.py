"""``icil ARGS`` run in the test's own process: a new Python process costs about 10 s of imports
on a slow 2-core host, so tests start one only where the process boundary is what they test."""

from __future__ import annotations

import subprocess
import sys

from icil.cli import main


def run_icil(capsys, *args: str) -> subprocess.CompletedProcess:
    """The command's exit code and what it printed, as ``subprocess.run(..., capture_output=True)``
    reports them (``capsys``: the test's pytest fixture)."""
    capsys.readouterr()  # what the test printed before is not the command's
    saved = sys.argv
    sys.argv = ["icil", *args]
    code = 0
    try:
        main()
    except SystemExit as exit_info:
        code = 0 if exit_info.code is None else exit_info.code
    finally:
        sys.argv = saved
    captured = capsys.readouterr()
    return subprocess.CompletedProcess(["icil", *args], code, captured.out, captured.err)


def run_icil_process(*args: str, cwd: str | None = None) -> subprocess.CompletedProcess:
    """``icil ARGS`` in a process of its own, where the process boundary is what a test checks."""
    return subprocess.run([sys.executable, "-m", "icil.cli", *args], capture_output=True, text=True, cwd=cwd)
