"""Worker processes that icil starts for itself: environment stepping and experiment cells.

A worker is ``python -m MODULE FD PARENT_PID``, talking to its parent over a socket, rather than a
multiprocessing child, so that starting one never re-runs the caller's ``__main__`` (a user's
script without a main guard, say) and never forks a process that holds JAX's threads. Messages
are pickled: both ends are icil's own processes, nothing read from a file or the network.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Mapping
from multiprocessing.connection import Connection
from typing import Any

from icil.errors import IcilError
from icil.runtime.backend import use_all_cores

STOP = ("stop",)
INTERRUPT_GRACE_S = 30.0
"""How long an interrupted worker may take to save its work before it is killed."""


class WorkerProcess:
    """One worker: ``send`` a message, ``recv`` its answer; ``stop`` ends it."""

    def __init__(self, module: str, environment: Mapping[str, str] | None = None) -> None:
        ours, theirs = socket.socketpair()
        self.module = module
        with warnings.catch_warnings():
            # JAX warns on any fork; this one is followed at once by exec, so no thread state is shared.
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
            self.process = subprocess.Popen(
                [sys.executable, "-m", module, str(theirs.fileno()), str(os.getpid())],
                pass_fds=(theirs.fileno(),),
                env={**os.environ, **(environment or {})},
            )
        theirs.close()
        self.connection = Connection(ours.detach())

    def fileno(self) -> int:
        """So that ``multiprocessing.connection.wait`` can wait on several workers."""
        return self.connection.fileno()

    def send(self, message: Any) -> None:
        try:
            self.connection.send(message)
        except OSError as error:
            raise self._died(error) from None

    def recv(self) -> Any:
        try:
            return self.connection.recv()
        except (EOFError, OSError) as error:
            raise self._died(error) from None

    def _died(self, error: BaseException) -> IcilError:
        code = self.process.poll()
        return IcilError(
            f"worker process {self.module} (pid {self.process.pid}) died"
            f"{f' with exit code {code}' if code is not None else ''} ({type(error).__name__})"
        )

    def interrupt(self, grace_s: float = INTERRUPT_GRACE_S) -> None:
        """End a busy worker whose answer is no longer wanted: SIGTERM, so that it keeps what it
        can (a training's last finished chunk), then a kill if it is not gone in ``grace_s``."""
        with contextlib.suppress(OSError):
            self.connection.close()
        with contextlib.suppress(ProcessLookupError):
            self.process.terminate()
        self._wait_or_kill(grace_s)

    def stop(self, timeout: float = 10) -> None:
        """Ask the worker to finish and wait ``timeout`` seconds for it; kill it after that."""
        with contextlib.suppress(OSError):
            self.connection.send(STOP)
        with contextlib.suppress(OSError):
            self.connection.close()
        self._wait_or_kill(timeout)

    def _wait_or_kill(self, timeout: float) -> None:
        try:
            self.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


PARENT_POLL_S = 1.0


def _exit_when_orphaned(parent: int) -> None:
    """End this worker once its parent is gone, even in the middle of a message.

    A parent killed without running its clean-up (SIGKILL, or SIGTERM outside the CLI) cannot
    stop a worker that is busy with a cell; without this it would run for another hour.
    """
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    os._exit(1)


def _raise_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def serve(handle: Callable[[Any], Any]) -> None:
    """A worker's main loop: answer each message with ``handle(message)`` until ``STOP``.

    SIGTERM (``WorkerProcess.interrupt``) and Ctrl-C unwind the work in hand, so that a training
    keeps its last finished chunk (``fit``'s checkpoint), and then end the worker at once. The
    worker uses the compilation cache its parent chose (``ICIL_CACHE_DIR``, which the parent's
    ``icil.runtime.compile_cache`` call set; on by default).
    """
    from icil.runtime.compile_cache import disable_compilation_cache, enable_compilation_cache  # loads no jax

    use_all_cores()
    try:
        enable_compilation_cache()
    except IcilError as error:  # a cache folder it cannot make: the work runs without a cache
        warnings.warn(f"{error}; this worker runs without it", RuntimeWarning, stacklevel=1)
        disable_compilation_cache()
    connection = Connection(int(sys.argv[1]))
    # the parent's pid from the parent itself: it may already be gone by the time this line runs
    threading.Thread(target=_exit_when_orphaned, args=(int(sys.argv[2]),), daemon=True).start()
    signal.signal(signal.SIGTERM, _raise_on_sigterm)
    try:
        while True:
            try:
                message = connection.recv()
            except EOFError:  # the parent is gone
                return
            if message == STOP:
                return
            connection.send(handle(message))
    except KeyboardInterrupt:
        os._exit(128 + signal.SIGINT)
    except SystemExit as stop:  # without waiting for the threads of the abandoned work
        os._exit(stop.code if isinstance(stop.code, int) else 1)
