"""The control suites as gymnasium environments: ``gymnasium.make("icil/CartPole-spurious-v0", env="test", run_seed=3)``.

Each environment is a suite's task seen through ``SpuriousObservation``: environment ``env``
(``train0``, ``train1`` or ``test``) of ``get_suite(name, n_spurious, include_id, protocol=...)``,
the test environment being the one of the run seeded ``run_seed``. The observation noise is seeded
from ``run_seed`` and each ``reset(seed=...)``.

``import icil`` registers them (``register_envs``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from icil.errors import IcilError

if TYPE_CHECKING:
    import gymnasium as gym

ENV_IDS: dict[str, str] = {
    "cartpole": "icil/CartPole-spurious-v0",
    "acrobot": "icil/Acrobot-spurious-v0",
    "lunarlander": "icil/LunarLander-spurious-v0",
}
"""The gymnasium id of each control suite (``icil.suites.control.TASKS``)."""

_TASK_IDS = {"cartpole": "CartPole-v1", "acrobot": "Acrobot-v1", "lunarlander": "LunarLander-v3"}
"""``TASKS[suite].gym_id``, repeated: registration runs inside ``import icil``, before
``icil.suites.control`` can be imported (a test checks that the two agree)."""


def make_env(
    suite: str, env: str = "train0", run_seed: int = 0, render_mode: str | None = None, **suite_options: Any
) -> gym.Env:
    """Environment ``env`` of the suite, as the run seeded ``run_seed`` meets it (the registered entry point).

    ``suite_options`` are ``get_suite``'s (``n_spurious``, ``include_id``, ``protocol``, ...).
    """
    import inspect

    import gymnasium as gym

    from icil.envs.box2d import require_box2d
    from icil.envs.spurious import SpuriousObservation
    from icil.suites.control import get_suite

    if not isinstance(run_seed, int) or isinstance(run_seed, bool) or run_seed < 0:
        raise IcilError(f"run_seed must be a non-negative integer, got {run_seed!r}")
    known = [option for option in inspect.signature(get_suite).parameters if option != "name"]
    unknown = sorted(set(suite_options) - set(known))
    if unknown:
        raise IcilError(
            f"unknown option {', '.join(unknown)}; the environments take env, run_seed, render_mode "
            f"and get_suite's {', '.join(known)}"
        )
    chosen = get_suite(suite, **suite_options)
    features = chosen.env(env, run_seed)
    # The registered spec puts the task's time limit (and gymnasium's checker) outside the wrapper,
    # so that ``env.spec.make()`` rebuilds the same stack.
    require_box2d(chosen.gym_id)
    raw = gym.make(chosen.gym_id, max_episode_steps=-1, disable_env_checker=True, render_mode=render_mode)
    return SpuriousObservation(raw, features, seed=run_seed)


def register_envs() -> None:
    """Register every suite's environment with gymnasium (those already registered are left alone)."""
    import gymnasium as gym

    for suite, env_id in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(
                env_id,
                entry_point=f"{__name__}:make_env",
                max_episode_steps=gym.spec(_TASK_IDS[suite]).max_episode_steps,
                kwargs={"suite": suite},
            )
