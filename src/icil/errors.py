"""User-facing errors: the one exception type that the command line turns into a single clear line,
the bounds stated in its messages, and the one formatter of any error shown to a user.

``user_message`` is what a user ever sees of an error (the command line's ``error:`` line, a failed
sweep cell's ``error`` column): one line, no traceback, no absolute path of a source file (those
become paths relative to their package root); ``write_traceback`` keeps the full traceback in a log
file for debugging.
"""

from __future__ import annotations

import datetime
import os
import re
import sys
import sysconfig
import traceback
from pathlib import Path

MAX_RUNS = 1000
"""The most runs (seeds) one training or grid cell takes: they are trained together, in memory."""
MAX_MESSAGE = 500
"""Characters of an error message shown in a table cell."""
LOG_DIR_VARIABLE = "ICIL_LOG_DIR"
"""Where the command line writes the traceback of an unexpected error (default: ~/.cache/icil/logs)."""


class IcilError(Exception):
    """A user-facing error: what was wrong (file, field, row) and how to fix it."""


def check_count(value: int, flag: str, minimum: int = 1, maximum: int = MAX_RUNS) -> int:
    """``value`` if it is a whole number from ``minimum`` to ``maximum``; the bound is in the error."""
    if isinstance(value, bool) or not isinstance(value, int) or not minimum <= value <= maximum:
        raise IcilError(f"{flag} must be a whole number from {minimum} to {maximum}, got {value!r}")
    return value


def _source_roots() -> list[str]:
    """Folders whose files are source code, longest first: icil's own, the environment's packages,
    the standard library."""
    roots = {str(Path(__file__).resolve().parent.parent), sys.prefix, sys.base_prefix, sys.exec_prefix}
    roots |= {p for p in sysconfig.get_paths().values() if p}  # site-packages among them
    return sorted((os.path.normpath(r) for r in roots if r and r != os.sep), key=len, reverse=True)


_SOURCE_PATH = re.compile(r"/[^\s'\"(),:;]*\.(?:py|pyc|pyi|pyx|so)\b")
_PACKAGE_FOLDERS = re.compile(r"^(?:lib(?:64)?/python[\d.]+/)?(?:site-packages/|dist-packages/)?")


def scrub_paths(text: str) -> str:
    """``text`` with every absolute path of a source file made relative to its package root
    (``/venv/lib/python3.11/site-packages/jax/_src/x.py`` becomes ``jax/_src/x.py``; a source file
    outside the known roots is named by its file name)."""
    roots = _source_roots()

    def relative(match: re.Match[str]) -> str:
        path = os.path.normpath(match.group(0))
        for root in roots:
            if path.startswith(root + os.sep):
                return _PACKAGE_FOLDERS.sub("", path[len(root) + 1 :])
        return os.path.basename(path)

    return _SOURCE_PATH.sub(relative, text)


def one_line(text: object) -> str:
    """``text`` with every run of whitespace (newlines included) as one space."""
    return re.sub(r"\s+", " ", str(text)).strip()


def user_message(error: BaseException, limit: int | None = None) -> str:
    """What a user sees of ``error``: its message on one line (prefixed by its type unless it is an
    ``IcilError``), never a traceback nor an absolute path of a source file; ``limit`` characters
    at most."""
    if isinstance(error, IcilError):
        text = str(error)
    elif isinstance(error, MemoryError):
        text = "out of memory (MemoryError)" + (f": {error}" if str(error) else "")
    elif isinstance(error, OSError) and error.strerror:
        where = f": {error.filename}" if error.filename is not None else ""
        text = f"{error.strerror}{where}"
    else:
        text = f"{type(error).__name__}: {error}" if str(error) else type(error).__name__
    text = one_line(scrub_paths(text))
    if limit is not None and len(text) > limit:
        text = text[: limit - 3] + "..."
    return text


def traceback_text(error: BaseException) -> str:
    return "".join(traceback.format_exception(type(error), error, error.__traceback__))


def write_log(path: Path, heading: str, text: str) -> Path:
    """Append ``heading``, the time and ``text`` (a traceback) to the log file ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stamp = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    with path.open("a", encoding="utf-8") as log:
        log.write(f"=== {stamp} {heading}\n{text.rstrip()}\n\n")
    return path


def crash_log_path() -> Path:
    """A new log file for an unexpected error of the command line: in ``$ICIL_LOG_DIR``, or
    ``~/.cache/icil/logs``."""
    folder = os.environ.get(LOG_DIR_VARIABLE) or Path.home() / ".cache" / "icil" / "logs"
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%S")
    return Path(folder) / f"icil-error-{stamp}-{os.getpid()}.log"
