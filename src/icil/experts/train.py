"""Train expert agents with stable-baselines3 and rl-zoo3's tuned hyperparameters.

The hyperparameters are read from the yaml files shipped inside the installed ``rl_zoo3``
package and converted to sb3 constructor arguments the way rl-zoo3's ExperimentManager does
(``lin_X`` schedules, ``policy_kwargs`` strings, ``normalize`` -> VecNormalize, ``n_envs``,
``n_timesteps``). torch, stable-baselines3 and rl-zoo3 (the ``experts`` extra) are imported
only when training.
"""

from __future__ import annotations

import ast
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from icil.errors import IcilError
from icil.experts.export import export_model, record_returns
from icil.experts.policy import WEIGHTS_ROOT, evaluate_expert, task_gym_id

ALGOS = ("ppo", "dqn")
EVALUATION_EPISODES = 100

_FALLBACK_ENTRIES = {"LunarLander-v3": "LunarLander-v2"}
"""Older yaml entries used when rl-zoo3 has none for the gym id itself."""

_SCHEDULED = ("learning_rate", "clip_range", "clip_range_vf")
_UNSUPPORTED = (
    "frame_stack",
    "env_wrapper",
    "vec_env_wrapper",
    "callback",
    "env_kwargs",
    "monitor_kwargs",
    "replay_buffer_class",
    "replay_buffer_kwargs",
)


@dataclass(frozen=True)
class Hyperparameters:
    """One rl-zoo3 yaml entry, as read and as converted to sb3 arguments."""

    source: str
    entry: str
    raw: dict[str, Any]
    n_envs: int
    n_timesteps: int
    normalize_kwargs: dict[str, Any] | None
    model_kwargs: dict[str, Any]


def load_hyperparameters(algo: str, gym_id: str) -> Hyperparameters:
    """Read and convert rl-zoo3's tuned hyperparameters for ``algo`` on ``gym_id``."""
    if algo not in ALGOS:
        raise IcilError(f"unknown algorithm {algo!r}; expected one of {', '.join(ALGOS)}")
    try:
        import yaml

        path = resources.files("rl_zoo3") / "hyperparams" / f"{algo}.yml"
    except ImportError:
        raise IcilError(_MISSING_EXTRA) from None
    table = yaml.safe_load(path.read_text(encoding="utf-8"))
    entry = gym_id if gym_id in table else _FALLBACK_ENTRIES.get(gym_id, gym_id)
    if entry not in table:
        raise IcilError(f"{path}: no hyperparameters for {gym_id!r}")
    raw = dict(table[entry])
    return Hyperparameters(
        source=f"rl_zoo3/hyperparams/{algo}.yml",
        entry=entry,
        raw=raw,
        **_convert(raw, f"{path} [{entry}]"),
    )


def _convert(raw: dict[str, Any], where: str) -> dict[str, Any]:
    from rl_zoo3.utils import linear_schedule

    params = dict(raw)
    unsupported = [key for key in _UNSUPPORTED if key in params]
    if unsupported:
        raise IcilError(f"{where}: unsupported hyperparameter(s) {', '.join(unsupported)}")
    if params.get("policy") != "MlpPolicy":
        raise IcilError(f"{where}: policy is {params.get('policy')!r}, only MlpPolicy is supported")
    n_envs = int(params.pop("n_envs", 1))
    n_timesteps = int(params.pop("n_timesteps"))
    for key in _SCHEDULED:
        value = params.get(key)
        if isinstance(value, str):
            kind, _, initial = value.partition("_")
            try:
                if kind != "lin":
                    raise ValueError(kind)
                params[key] = linear_schedule(float(initial))
            except ValueError:
                raise IcilError(f"{where}: {key} schedule {value!r} is not of the form lin_X") from None
    if isinstance(params.get("train_freq"), list):
        params["train_freq"] = tuple(params["train_freq"])
    if isinstance(params.get("policy_kwargs"), str):
        params["policy_kwargs"] = parse_python_literal(params["policy_kwargs"], where)
    normalize = params.pop("normalize", False)
    if isinstance(normalize, str):
        normalize = parse_python_literal(normalize, where)
    normalize_kwargs = None
    if normalize:
        normalize_kwargs = dict(normalize) if isinstance(normalize, dict) else {}
        if "gamma" in params:
            # rl-zoo3 discounts normalized rewards with the algorithm's gamma.
            normalize_kwargs["gamma"] = params["gamma"]
    return {
        "n_envs": n_envs,
        "n_timesteps": n_timesteps,
        "normalize_kwargs": normalize_kwargs,
        "model_kwargs": params,
    }


def parse_python_literal(text: str, where: str = "hyperparameters") -> Any:
    """Safely evaluate the python expressions rl-zoo3 writes in yaml strings.

    Supports literals, ``dict(key=value, ...)`` and ``nn.<Module>`` (torch.nn classes); anything
    else is rejected instead of being evaluated.
    """
    from torch import nn

    def value(node: ast.AST) -> Any:
        if isinstance(node, ast.Constant):
            return node.value
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
            operand = value(node.operand)
            if isinstance(operand, int | float) and not isinstance(operand, bool):
                return -operand if isinstance(node.op, ast.USub) else operand
        if isinstance(node, ast.List | ast.Tuple):
            items = [value(item) for item in node.elts]
            return items if isinstance(node, ast.List) else tuple(items)
        if isinstance(node, ast.Dict) and None not in node.keys:
            return {value(k): value(v) for k, v in zip(node.keys, node.values, strict=True)}
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id == "dict"
            and not node.args
            and all(keyword.arg is not None for keyword in node.keywords)
        ):
            return {keyword.arg: value(keyword.value) for keyword in node.keywords}
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id == "nn"
            and isinstance(getattr(nn, node.attr, None), type)
        ):
            return getattr(nn, node.attr)
        raise IcilError(f"{where}: cannot interpret {ast.unparse(node)!r} in {text!r}")

    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise IcilError(f"{where}: {text!r} is not a python expression ({exc.msg})") from None
    return value(tree.body)


def train_expert(
    task: str,
    algo: str = "ppo",
    seed: int = 0,
    out: Path | None = None,
    timesteps: int | None = None,
    progress: bool = True,
) -> Path:
    """Train an expert, export it, record its return over 100 episodes; return its directory.

    ``out`` defaults to the shipped expert's directory; ``timesteps`` overrides rl-zoo3's
    ``n_timesteps``.
    """
    from icil.envs.box2d import require_box2d

    gym_id = task_gym_id(task)
    try:
        import torch
        from stable_baselines3 import DQN, PPO
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import VecNormalize
    except ImportError:
        raise IcilError(_MISSING_EXTRA) from None

    hyper = load_hyperparameters(algo, gym_id)
    n_timesteps = int(timesteps) if timesteps is not None else hyper.n_timesteps
    # Small MLPs train fastest on one thread; more threads only add contention.
    torch.set_num_threads(1)
    require_box2d(gym_id)
    env = make_vec_env(gym_id, n_envs=hyper.n_envs, seed=seed)
    vec_normalize = None
    if hyper.normalize_kwargs is not None:
        env = vec_normalize = VecNormalize(env, **hyper.normalize_kwargs)
    model_cls = {"ppo": PPO, "dqn": DQN}[algo]
    model = model_cls(env=env, seed=seed, device="cpu", verbose=0, **hyper.model_kwargs)
    start = time.perf_counter()
    model.learn(total_timesteps=n_timesteps, progress_bar=progress)
    wall_time = time.perf_counter() - start
    env.close()

    directory = Path(out) if out is not None else WEIGHTS_ROOT / task
    extra = {
        "hyperparameters": hyper.raw,
        "hyperparameters_source": {
            "file": hyper.source,
            "entry": hyper.entry,
            "fallback_from": gym_id if hyper.entry != gym_id else None,
        },
        "n_timesteps": n_timesteps,
        "seed": seed,
        "training_wall_time_s": round(wall_time, 1),
    }
    export_model(model, task, directory, vec_normalize=vec_normalize, extra=extra)
    result = evaluate_expert(task, episodes=EVALUATION_EPISODES, seed=0, directory=directory)
    record_returns(directory, result.returns, seed=0)
    return directory


_MISSING_EXTRA = (
    "training experts needs the 'experts' extra (stable-baselines3, rl-zoo3, torch): "
    "pip install 'icil[experts]'"
)
