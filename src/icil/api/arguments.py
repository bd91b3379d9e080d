"""The arguments the functions of ``icil.api`` share, checked the same way before any work: seeds,
counts, output directories and policies. A bad one is an ``IcilError`` whose message names it (in
the command's spelling, ``--seed``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from icil.errors import MAX_RUNS, IcilError

if TYPE_CHECKING:
    from icil.policy.trained import Policy

MAX_SEED = 2**32 - 1  # what a JAX PRNG key and numpy's SeedSequence both take


def check_seed(seed: int, flag: str = "--seed") -> int:
    """``seed`` if it is a whole number that JAX and numpy both take as a seed (0 to 2**32 - 1)."""
    if isinstance(seed, bool) or not _is_int(seed) or not 0 <= seed <= MAX_SEED:
        raise IcilError(f"{flag} must be a whole number from 0 to {MAX_SEED}, got {seed}")
    return int(seed)


def _is_int(value: Any) -> bool:
    import numpy as np

    return isinstance(value, int | np.integer)


def check_run_seeds(seeds: int | Sequence[int]) -> list[int]:
    """One seed, or distinct seeds for runs trained together (at most ``MAX_RUNS``)."""
    listed = [seeds] if _is_int(seeds) or isinstance(seeds, bool) else list(seeds)
    if not listed:
        raise IcilError("seeds lists no seed")
    if len(listed) > MAX_RUNS:
        raise IcilError(f"seeds lists {len(listed)} seeds; at most {MAX_RUNS} runs train together")
    checked = [check_seed(seed, "seeds") for seed in listed]
    if len(set(checked)) != len(checked):
        raise IcilError(f"seeds lists a seed twice: {checked}")
    return checked


def check_at_least(value: int | None, flag: str, minimum: int = 1) -> None:
    if value is not None and value < minimum:
        raise IcilError(f"{flag} must be at least {minimum}, got {value}")


def check_new_directory(path: Path, flag: str = "--out") -> None:
    """Refuse, before any work, an output that cannot be made or already holds something."""
    from icil.io import check_output_directory, not_empty

    check_output_directory(path, flag)
    if path.is_dir() and any(path.iterdir()):
        raise not_empty(path, flag)


def loaded_policy(policy: Policy | str | Path) -> Policy:
    from icil.policy.trained import Policy

    return policy if isinstance(policy, Policy) else Policy.load(Path(policy))
