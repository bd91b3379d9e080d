"""Shared fixtures: small real demonstrations from the shipped CartPole expert."""

from __future__ import annotations

import os

# The tests compile far more than they compute. XLA's cheap compile settings make the suite about a
# third faster (tests/test_icil.py: 228 s -> 146 s on the AVX2 host of 2026-12-16). Every test compares
# numbers computed under the same settings, and worker processes started by tests inherit them.
# Set before icil (and so jax) is imported; ICIL_TEST_XLA_FULL=1 keeps XLA's defaults.
if not os.environ.get("ICIL_TEST_XLA_FULL"):
    _CHEAP = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_CHEAP}".strip()

# No persistent compilation cache (icil.runtime.compile_cache): the suite writes nothing into the user's
# ~/.cache, and no test's compile work depends on what an earlier test or run left there. The CLI
# the tests run (in-process and in processes of its own) and the workers it starts read this.
# tests/test_compile_cache.py turns the cache on in temporary directories of its own.
os.environ["ICIL_CACHE_DIR"] = "off"

import pytest

from icil.data.transitions import Transitions
from icil.runtime.backend import use_all_cores
from icil.suites.control import get_suite

use_all_cores()  # one XLA CPU device per core, before JAX starts


@pytest.fixture(scope="session")
def cartpole_suite():
    return get_suite("cartpole")


@pytest.fixture(scope="session")
def cartpole_data(cartpole_suite) -> Transitions:
    """Two expert trajectories from each CartPole training environment."""
    return cartpole_suite.demonstrations(n_traj=2, seed=0)
