"""icil: generalizable strictly-batch imitation learning (Invariant Causal Imitation Learning)."""

import os
from typing import TYPE_CHECKING, Any

from icil.version import __version__ as __version__

if TYPE_CHECKING:
    from icil.api import collect as collect
    from icil.api import evaluate as evaluate
    from icil.api import predict as predict
    from icil.api import reproduce as reproduce
    from icil.api import train as train

# icil's numpy work is on small matrices (experts acting during rollouts); OpenBLAS threads there
# only fight JAX's threads for the cores and made evaluation 2-10x slower. Set before numpy loads;
# an explicit OPENBLAS_NUM_THREADS wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _register_gymnasium_envs() -> None:
    """``gymnasium.make("icil/CartPole-spurious-v0", ...)`` and the other suites' environments."""
    from icil.suites.registration import register_envs

    register_envs()


_register_gymnasium_envs()

# --------------------------------------------------------------------------- the public API

_API = ("collect", "train", "evaluate", "predict", "reproduce")
"""``icil.collect`` ... ``icil.reproduce``: the functions of ``icil.api``."""


def __getattr__(name: str) -> Any:
    """The API's functions, imported on first use: ``import icil`` alone loads no JAX."""
    if name in _API:
        from icil import api

        return getattr(api, name)
    raise AttributeError(f"module 'icil' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_API})
