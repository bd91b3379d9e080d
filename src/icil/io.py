"""Safe file output: atomic writes that honour the umask, names and paths that stay inside the
directory the user gave, output paths checked before any work, and locks for shared outputs.

An atomic write goes to a temporary file in the same folder and is moved into place, so an
interrupted write never leaves a half-written file where a good one was; a command's output folder
is written as a hidden staging folder beside it and moved into place only when the command succeeds
(``staged_output``), so a failed command leaves the folder as it found it.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path

import pandas as pd

from icil.errors import IcilError

SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
LOCK_FILE = ".icil.lock"
_NAME_MAX, _PATH_MAX = 255, 4096
_HIDDEN_NAME_KEPT = 200
"""Bytes of a target's name kept in the name of its hidden temporary file or staging folder
(``.NAME.`` and 12 hex digits: a name of up to 255 bytes still gives a valid name)."""


def check_name(value: object, what: str) -> str:
    """``value`` if it is safe as one path component (letters, digits, ``._-``; no ``..``)."""
    if not isinstance(value, str) or not SAFE_NAME.fullmatch(value) or ".." in value:
        raise IcilError(
            f"{what} {value!r} is not a safe name: use letters, digits, '.', '_' and '-' "
            "(starting with a letter or digit, no '..')"
        )
    if len(value.encode()) > _NAME_MAX:
        raise IcilError(f"{what} {value[:40]!r}... is longer than {_NAME_MAX} bytes")
    return value


def resolve_inside(root: Path, *parts: str | Path) -> Path:
    """``root / parts`` resolved (symlinks followed); refuses a path that leaves ``root``."""
    base = Path(root).resolve()
    target = base.joinpath(*parts).resolve()
    if not target.is_relative_to(base):
        joined = "/".join(str(p) for p in parts)
        raise IcilError(f"{joined!r} would be written outside {root} (at {target}); refusing")
    return target


def _hidden_prefix(name: str) -> str:
    """``.NAME.`` for a temporary entry beside ``NAME``, the name cut to ``_HIDDEN_NAME_KEPT`` bytes."""
    return f".{os.fsdecode(os.fsencode(name)[:_HIDDEN_NAME_KEPT])}."


def _create_new(directory: Path, prefix: str, make) -> Path:
    """A new entry named ``prefix`` + random suffix made by ``make(path)`` (which must fail if it exists)."""
    for _ in range(100):
        candidate = directory / f"{prefix}{secrets.token_hex(6)}"
        try:
            make(candidate)
        except FileExistsError:
            continue
        return candidate
    raise IcilError(f"{directory}: could not create a temporary file")


def staging_directory(target: Path) -> Path:
    """A new hidden directory beside ``target`` for writing before a move into place.

    Unlike ``tempfile.mkdtemp`` (always 0700) it is made with mode 0777 less the umask, so the
    directory moved into place has the permissions of any other directory the user makes.
    """
    target = Path(target)
    return _create_new(target.parent, _hidden_prefix(target.name), lambda p: os.mkdir(p, 0o777))


def atomic_write(path: Path, content: bytes) -> None:
    """Write ``content`` to ``path`` at once; the file gets mode 0666 less the umask."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handles: list[int] = []

    def make(candidate: Path) -> None:
        # O_EXCL: never follow or reuse an existing entry; mode 0666 is reduced by the umask.
        handles.append(os.open(candidate, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))

    temporary = _create_new(path.parent, _hidden_prefix(path.name), make)
    try:
        with os.fdopen(handles[0], "wb") as stream:
            stream.write(content)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def output_target(path: Path) -> Path:
    """Where an output directory ``path`` really is: a symbolic link to a directory is followed
    (outputs go where it points), any other path made absolute (a dangling link is replaced)."""
    path = Path(path)
    return path.resolve() if path.is_symlink() and path.is_dir() else path.absolute()


@contextlib.contextmanager
def staged_output(
    target: Path, flag: str = "--out", merge: bool = False, last: str | None = None
) -> Iterator[Path]:
    """A new hidden folder beside ``target`` to write a command's outputs into, moved into place
    when the block succeeds. When the block fails, the folder and the parent folders made for it
    are removed: ``target`` is left as it was found.

    ``target`` may be missing or an empty directory (or a symbolic link to one: the outputs go
    where it points); with ``merge``, a directory whose entries the outputs must not name (each
    output is moved in, ``last`` after the others).
    """
    final = output_target(target)
    made = _make_parents(final.parent)
    try:
        staging = staging_directory(final)
    except BaseException:
        _remove_empty(made)
        raise
    try:
        yield staging
        _publish(staging, final, Path(target), flag, merge, last)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        _remove_empty(made)
        raise


def _make_parents(folder: Path) -> list[Path]:
    """Make ``folder`` and its missing parents; the folders made, deepest first."""
    missing = [p for p in (folder, *folder.parents) if not p.exists()]
    folder.mkdir(parents=True, exist_ok=True)
    return missing


def _remove_empty(folders: list[Path]) -> None:
    for folder in folders:
        with contextlib.suppress(OSError):  # no longer empty: something else writes there
            folder.rmdir()


def not_empty(path: Path, flag: str = "--out") -> IcilError:
    """The refusal of an output directory that already holds something."""
    return IcilError(f"{path}: directory is not empty; choose a new {flag} or remove it first")


def _publish(staging: Path, final: Path, shown: Path, flag: str, merge: bool, last: str | None) -> None:
    """Move ``staging`` into place at ``final`` (a new name, an empty directory, or with ``merge``
    a directory its entries are moved into); ``shown`` is the path the user gave."""
    if final.is_dir() and any(final.iterdir()):
        if not merge:
            raise not_empty(shown, flag)
        entries = sorted(staging.iterdir(), key=lambda entry: entry.name == last)
        clash = [e.name for e in entries if os.path.lexists(final / e.name)]
        if clash:
            raise IcilError(
                f"{shown}: {', '.join(clash)} already there; choose a new {flag} or remove it first"
            )
        for entry in entries:
            os.replace(entry, final / entry.name)
        staging.rmdir()
        return
    try:
        os.replace(staging, final)  # a new name, or over an empty directory, at once
    except OSError as error:
        if final.is_dir() and any(final.iterdir()):  # written into by another process meanwhile
            raise not_empty(shown, flag) from None
        raise IcilError(f"{flag} {shown}: cannot move the output into place ({error.strerror})") from None


def write_csv(frame: pd.DataFrame, path: Path) -> None:
    atomic_write(path, frame.to_csv(index=False).encode())


def stacked(before: pd.DataFrame | None, rows: pd.DataFrame) -> pd.DataFrame:
    """``before``'s rows, then ``rows`` (``rows`` alone where there is nothing before)."""
    return rows if before is None or before.empty else pd.concat([before, rows], ignore_index=True)


# --------------------------------------------------------------------------- output paths


def _check_length(path: Path, flag: str) -> None:
    for part in path.parts:
        if len(os.fsencode(part)) > _NAME_MAX:
            raise IcilError(f"{flag} {str(path)[:60]}...: a name in it is longer than {_NAME_MAX} bytes")
    if len(os.fsencode(str(path.absolute()))) >= _PATH_MAX:
        raise IcilError(f"{flag} {str(path)[:60]}...: the path is longer than {_PATH_MAX} bytes")


def _check_ancestors(path: Path, flag: str) -> None:
    """The nearest existing folder above ``path`` must be a writable directory."""
    for parent in path.absolute().parents:
        if parent.is_symlink() and not parent.exists():
            raise IcilError(f"{flag} {path}: {parent} is a symbolic link to a missing target")
        if parent.exists():
            if not parent.is_dir():
                raise IcilError(f"{flag} {path}: {parent} is a file, not a directory")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise IcilError(f"{flag} {path}: {parent} is not writable")
            return


def check_output_directory(path: Path, flag: str = "--out") -> Path:
    """Refuse, before any work, an output directory that could not be made or written."""
    path = Path(path)
    _check_length(path, flag)
    if path.is_symlink() and not path.exists():
        raise IcilError(f"{flag} {path}: a symbolic link to a missing target; remove it or choose another")
    if path.exists():
        if not path.is_dir():
            raise IcilError(f"{flag} {path}: a file is there, not a directory; choose another {flag}")
        if not os.access(path, os.W_OK | os.X_OK):
            raise IcilError(f"{flag} {path}: the directory is not writable")
        return path
    _check_ancestors(path, flag)
    return path


def check_output_file(path: Path, flag: str = "--out") -> Path:
    """Refuse, before any work, an output file that could not be written."""
    path = Path(path)
    _check_length(path, flag)
    if path.is_symlink() and not path.exists():
        raise IcilError(f"{flag} {path}: a symbolic link to a missing target; remove it or choose another")
    if path.is_dir():
        raise IcilError(f"{flag} {path}: a directory is there; give a file name")
    _check_ancestors(path, flag)
    return path


# --------------------------------------------------------------------------- locks

_HELD: dict[Path, int] = {}  # directories this process holds, with how many times (re-entrant)


@contextlib.contextmanager
def output_lock(directory: Path, wait: bool = False) -> Iterator[None]:
    """Hold ``directory`` for one writer: another process refuses (or, with ``wait``, waits).

    The lock is ``flock`` on ``directory/.icil.lock``, released by the kernel if the holder dies;
    the holder's pid is written into the file for the refusal message. Re-entrant in a process.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    key = directory.resolve()
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield
        finally:
            _HELD[key] -= 1
        return
    handle = os.open(directory / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            holder = os.pread(handle, 32, 0).decode(errors="replace").strip() or "unknown"
            raise IcilError(
                f"{directory}: another sweep (pid {holder}) is writing there; wait for it to finish, "
                "pass --wait, or choose another --out"
            ) from None
        os.ftruncate(handle, 0)
        os.pwrite(handle, f"{os.getpid()}\n".encode(), 0)
        _HELD[key] = 1
        try:
            yield
        finally:
            del _HELD[key]
            os.ftruncate(handle, 0)
    finally:
        os.close(handle)  # closing releases the flock


@contextlib.contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """Wait for, then hold, the lock of ``path`` (``.NAME.lock`` beside it) for a read-modify-write."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle = os.open(path.with_name(f".{path.name}.lock"), os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(handle, fcntl.LOCK_EX)
        yield
    finally:
        os.close(handle)
