"""Box2D, which gymnasium's LunarLander needs, comes with the ``box2d`` extra: without it, making a
Box2D task is one error naming the extra, before any environment (or worker process) is started."""

from __future__ import annotations

import importlib

import gymnasium as gym

from icil.errors import IcilError

BOX2D_INSTALL = "pip install 'icil[box2d]'"


def needs_box2d(gym_id: str) -> bool:
    """Whether the gymnasium task ``gym_id`` is one of gymnasium's Box2D environments."""
    entry_point = gym.spec(gym_id).entry_point
    return isinstance(entry_point, str) and entry_point.startswith("gymnasium.envs.box2d")


def require_box2d(gym_id: str) -> None:
    """Refuse a Box2D task when Box2D is not installed; other tasks pass."""
    if not needs_box2d(gym_id):
        return
    try:
        importlib.import_module("Box2D")
    except ImportError:
        raise IcilError(
            f"{gym_id} needs Box2D, which is not installed: install icil's box2d extra ({BOX2D_INSTALL})"
        ) from None
