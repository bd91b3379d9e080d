"""``icil.predict``: the greedy actions of a policy's runs on a batch of observations."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from icil.api.arguments import loaded_policy
from icil.errors import IcilError
from icil.runtime.backend import use_all_cores

if TYPE_CHECKING:
    import numpy as np

    from icil.policy.trained import Policy


def predict(policy: Policy | str | Path, observations: np.ndarray, *, run: int | None = None) -> np.ndarray:
    """The greedy actions (argmax of the logits) of a policy's runs: what it does when evaluated.

    Args:
        policy: A policy (``train``'s) or a policy directory made by ``icil train``.
        observations: A batch ``(n, obs_dim)`` of observations laid out as the training data's
            (frame policies: uint8 stacks ``(n, 4, 84, 84)``).
        run: One run's actions only (0 to ``n_runs - 1``); default: every run's.

    Returns:
        Integer actions ``(n_runs, n)``, or ``(n,)`` for one ``run``.
    """
    use_all_cores()
    import numpy as np

    loaded = loaded_policy(policy)
    if run is not None:
        loaded = loaded.run(run)
    if not loaded.method.spec.is_frames:
        observations = _vector_batch(observations, loaded.method.spec.obs_dim)
    actions = loaded.act(observations)
    return actions[0] if run is not None else np.asarray(actions)


def _vector_batch(observations: Any, obs_dim: int) -> np.ndarray:
    """``observations`` as a finite float32 batch ``(n, obs_dim)``, or an error saying what is wrong."""
    import numpy as np

    try:
        with np.errstate(over="ignore", invalid="ignore"):  # too large for float32: refused below
            batch = np.asarray(observations, dtype=np.float32)
    except (TypeError, ValueError) as error:
        raise IcilError(f"observations must be numbers ({error})") from None
    if batch.ndim != 2 or batch.shape[1] != obs_dim:
        raise IcilError(f"observations of shape {batch.shape}: give a batch (n, {obs_dim})")
    finite = np.isfinite(batch).all(axis=1)
    if not finite.all():
        rows = ", ".join(str(r) for r in np.flatnonzero(~finite)[:10])
        raise IcilError(f"observations have non-finite values (NaN, inf) in row(s) {rows} (numbered from 0)")
    return batch
