"""JAX's persistent compilation cache for icil: compiled programs kept on disk between processes.

A fit spends more time compiling than training on small data (one CartPole seed: most of
``icil train``'s wall time). With the cache, a second process that runs the same programs loads
them from disk instead of compiling them again. Nothing about the numbers changes: a cached
program is the very executable the first process compiled (``tests/test_compile_cache.py``
checks that a warm run's numbers are bitwise a cold run's).

Where: ``$ICIL_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/icil/jax`` (``~/.cache/icil/jax``), in
a subdirectory per host kind and jaxlib (``host_tag``). ``ICIL_CACHE_DIR=off`` (or ``icil
--no-compile-cache``) turns it off.

What a cached program is keyed on. JAX's own key (``jax._src.cache_key.get``, jax 0.10) hashes
the program (its StableHLO without debug locations, so what jax traced from icil's code and
config), the jaxlib version, the backend's platform and version, ``XLA_FLAGS`` (all of them but
the CPU device count, which does not change a program), the compile options (XLA's debug options
included) and the devices. It does not hash the host's CPU: XLA:CPU compiles for the CPU it runs
on (its vector extensions, and "platform dependent math", which XLA says gives results that are
not consistent across CPUs), so a cache shared by two hosts (a home directory on a network drive,
a copied container) would hand one host's machine code, and its numbers, to the other. The
subdirectory names the CPU model, its flags and the jaxlib version, so each host kind has its own.

The cache is turned on by an explicit call (``enable_compilation_cache``), made by the command
line's main callback and by icil's worker processes (``icil.runtime.workers.serve``), never by importing
icil: a library user decides for their own process.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import os
import platform
import sys
import warnings
from pathlib import Path

from icil.errors import IcilError

CACHE_DIR_VARIABLE = "ICIL_CACHE_DIR"
"""Where the compiled programs are kept; ``off`` turns the cache off."""
OFF = "off"

MIN_COMPILE_TIME_S = 0.0
"""Programs that compiled in at least this long are written to the cache. JAX's default (1 s)
leaves out most of icil's programs: measured on CartPole (2 cores, with a background sweep), a BC
fit compiled 45 programs (the chunk program 3.8 s; parameter init, PRNG keys and data staging
0.02-1 s each, 9.4 s in all), and loading one from the cache takes 10-25 ms. So every program is
cached: 0.3 MB on disk for a BC config, 0.9 MB for ICIL."""
MAX_CACHE_BYTES = 1 << 30
"""The cache's size bound: past it, the least recently used programs are dropped (about a thousand
configs of ICIL at 1 MB each). Eviction, and the file lock that keeps two processes from reading an
entry another is writing, need the ``filelock`` package (a dependency of icil); without it the
cache is left unbounded and unlocked, as JAX leaves it by default."""

_JAX_SETTINGS = {
    "jax_persistent_cache_min_compile_time_secs": MIN_COMPILE_TIME_S,
    "jax_persistent_cache_min_entry_size_bytes": -1,  # no size threshold (and no filesystem override)
    "jax_compilation_cache_max_size": MAX_CACHE_BYTES if importlib.util.find_spec("filelock") else -1,
}


def default_cache_root() -> Path:
    """``$XDG_CACHE_HOME/icil/jax``, or ``~/.cache/icil/jax``."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "icil" / "jax"


def cache_root() -> Path | None:
    """The cache's root as ``ICIL_CACHE_DIR`` sets it (None when it says ``off``), else the default."""
    value = os.environ.get(CACHE_DIR_VARIABLE)
    if value is None or not value.strip():
        return default_cache_root()
    if value.strip().lower() == OFF:
        return None
    return Path(value).expanduser().absolute()


def host_tag() -> str:
    """The cache subdirectory of this host kind and jaxlib: ``jaxlib-0.10.2-x86_64-<hash>``, the hash
    over the CPU model and its flags (what XLA:CPU compiles for)."""
    model, flags = _cpu_model_and_flags()
    digest = hashlib.sha256(f"{platform.machine()}\n{model}\n{flags}".encode()).hexdigest()[:16]
    return f"jaxlib-{_version('jaxlib')}-{platform.machine() or 'unknown'}-{digest}"


def enable_compilation_cache(root: str | os.PathLike[str] | None = None) -> Path | None:
    """Turn JAX's persistent compilation cache on in ``root / host_tag()`` (``root`` defaults to
    ``cache_root()``); returns that directory, or None when ``ICIL_CACHE_DIR`` says ``off``.

    Sets ``ICIL_CACHE_DIR`` to the root (or ``off``) so that icil's worker processes, which call
    this too, make the same choice. Takes effect at once if jax is loaded, else when it loads:
    calling this does not load jax (``icil --help`` stays fast).
    """
    explicit = root is not None or bool(os.environ.get(CACHE_DIR_VARIABLE, "").strip())
    chosen = cache_root() if root is None else Path(root).expanduser().absolute()
    if chosen is None:
        disable_compilation_cache()
        return None
    directory = chosen / host_tag()
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        if not explicit:  # the default place is not writable (a read-only home): run without a cache
            warnings.warn(
                f"icil: no compilation cache ({directory}: {error}); set {CACHE_DIR_VARIABLE} to a "
                f"writable directory, or to {OFF}",
                RuntimeWarning,
                stacklevel=2,
            )
            disable_compilation_cache()
            return None
        raise IcilError(
            f"{CACHE_DIR_VARIABLE}={chosen}: cannot make the compilation cache directory {directory} "
            f"({error}); set {CACHE_DIR_VARIABLE} to a writable directory, or to {OFF}"
        ) from None
    os.environ[CACHE_DIR_VARIABLE] = str(chosen)
    _apply_to_jax(str(directory))
    return directory


def disable_compilation_cache() -> None:
    """Turn the persistent compilation cache off in this process and in the workers it starts."""
    os.environ[CACHE_DIR_VARIABLE] = OFF
    _apply_to_jax(None)


def active_cache_directory() -> Path | None:
    """The directory jax writes compiled programs to now (None when the cache is off)."""
    if "jax" in sys.modules:
        import jax

        value = jax.config.jax_compilation_cache_dir if jax.config.jax_enable_compilation_cache else None
    else:
        value = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    return Path(value) if value else None


def _apply_to_jax(directory: str | None) -> None:
    """Point jax's cache at ``directory`` (None: no cache), through its config if jax is loaded and
    through the environment variables it reads as it loads otherwise."""
    settings = {"jax_compilation_cache_dir": directory, **_JAX_SETTINGS}
    if "jax" not in sys.modules:
        for name, value in settings.items():
            if value is None:
                os.environ.pop(name.upper(), None)
            else:
                os.environ[name.upper()] = str(value)
        return
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    if jax.config.jax_compilation_cache_dir == directory and all(
        getattr(jax.config, name) == value for name, value in _JAX_SETTINGS.items()
    ):
        return
    for name, value in settings.items():
        jax.config.update(name, value)
    # jax opens its cache once, at the first compilation: one opened elsewhere (another directory,
    # another size bound) is closed so that the next compilation opens this one
    compilation_cache.reset_cache()


def _cpu_model_and_flags() -> tuple[str, str]:
    """The CPU's model name and flags from ``/proc/cpuinfo`` (``platform.processor()`` elsewhere)."""
    try:
        first_cpu = Path("/proc/cpuinfo").read_text().split("\n\n")[0]
    except OSError:
        return platform.processor(), ""
    fields = dict(
        (key.strip(), value.strip())
        for key, _, value in (line.partition(":") for line in first_cpu.splitlines())
    )
    # x86 names its extensions "flags", ARM "Features"
    return fields.get("model name", platform.processor()), fields.get("flags", fields.get("Features", ""))


def _version(distribution: str) -> str:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"
