"""PPO for Atari experts on a CPU (Schulman et al. 2017), resumable over many sessions.

The usual Atari settings (rl-zoo3's ``atari`` entry, CleanRL's ``ppo_atari``): 8 games, 128 steps
each per rollout, 4 epochs of 4 minibatches, Adam 2.5e-4 and clip range 0.1 both annealed linearly
to 0, entropy 0.01, value 0.5, gradient norm 0.5, gamma 0.99, GAE lambda 0.95, rewards clipped to
their sign for learning, a lost life ends the value's bootstrap but not the game.

The network is ``icil.experts.atari.ActorCritic`` in PyTorch (the ``experts`` extra): on this CPU
PyTorch's convolutions train it 2.2x faster than XLA's (110 against 243 ms per minibatch of 256),
and the expert is exported to the JAX network's arrays, so acting needs no PyTorch.

The games are ale-py's ``AtariVectorEnv`` (C++, its own threads) with the preprocessing of
``icil.envs.rotated.AtariSettings``; its frames equal icil's upright camera to within one grey level,
so the expert acts on icil's environments as it was trained.

Everything needed to go on is saved under ``OUT`` every few minutes and when stopped:
``checkpoint.npz`` (the network's and Adam's tensors, read with ``allow_pickle=False``),
``progress.json`` (update, steps, wall time, recent game scores, settings) and
``learning_curve.csv`` (one row per update: steps, steps per second, CPU seconds per wall second,
mean game score of the last 100 games, losses). A resumed run restarts its games from fresh seeds,
so it is not bit-identical to one that never stopped; each update's randomness comes from
``(seed, update)`` alone.
"""

from __future__ import annotations

import csv
import io
import json
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from icil.envs.rotated import STACK, require_ale
from icil.errors import IcilError
from icil.experts.atari import ATARI_TASKS, CNNShape, save_atari_expert
from icil.io import atomic_write
from icil.runtime.backend import available_cores

CHECKPOINT_FILE = "checkpoint.npz"
PROGRESS_FILE = "progress.json"
CURVE_FILE = "learning_curve.csv"
CURVE_COLUMNS = (
    "update", "env_steps", "wall_s", "steps_per_s", "cpu_per_wall", "games", "score_mean100",
    "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "learning_rate",
)  # fmt: skip
TORCH_MISSING = "training the beamrider expert needs PyTorch (the experts extra): make install-experts"


@dataclass(frozen=True)
class PPOSettings:
    """PPO's hyperparameters; ``total_steps`` counts agent steps (4 frames each)."""

    total_steps: int = 10_000_000
    n_envs: int = 8
    n_steps: int = 128
    n_epochs: int = 4
    n_minibatches: int = 4
    learning_rate: float = 2.5e-4
    clip_range: float = 0.1
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    gamma: float = 0.99
    gae_lambda: float = 0.95
    max_grad_norm: float = 0.5
    seed: int = 0
    network: CNNShape = field(default_factory=CNNShape)

    def __post_init__(self) -> None:
        if isinstance(self.network, dict):
            object.__setattr__(self, "network", CNNShape(**self.network))
        if (self.n_envs * self.n_steps) % self.n_minibatches:
            raise IcilError(
                f"n_envs x n_steps ({self.n_envs * self.n_steps}) must divide into {self.n_minibatches} minibatches"
            )
        if self.total_steps < self.n_envs * self.n_steps:
            raise IcilError(
                f"total_steps must be at least one rollout ({self.n_envs * self.n_steps}), got {self.total_steps}"
            )

    @property
    def n_updates(self) -> int:
        return self.total_steps // (self.n_envs * self.n_steps)


# --------------------------------------------------------------------------- the algorithm


def _torch() -> Any:
    try:
        import torch
    except ImportError:
        raise IcilError(TORCH_MISSING) from None
    return torch


def actor_critic(shape: CNNShape) -> Any:
    """``icil.experts.atari.ActorCritic`` as a torch module: the same layers, PPO's orthogonal init."""
    torch = _torch()
    nn = torch.nn

    class ActorCritic(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            f1, f2, f3 = shape.filters
            self.convs = nn.ModuleList(
                [nn.Conv2d(STACK, f1, 8, 4), nn.Conv2d(f1, f2, 4, 2), nn.Conv2d(f2, f3, 3, 1)]
            )
            self.hidden = nn.Linear(f3 * 7 * 7, shape.hidden)
            self.policy = nn.Linear(shape.hidden, shape.n_actions)
            self.value = nn.Linear(shape.hidden, 1)
            for layer, gain in [
                *((c, 2**0.5) for c in self.convs),
                (self.hidden, 2**0.5),
                (self.policy, 0.01),
                (self.value, 1.0),
            ]:
                nn.init.orthogonal_(layer.weight, gain)
                nn.init.zeros_(layer.bias)

        def forward(self, frames):
            x = frames.float() / 255.0
            for conv in self.convs:
                x = torch.relu(conv(x))
            x = torch.relu(self.hidden(x.flatten(1)))
            return self.policy(x), self.value(x)[:, 0]

    return ActorCritic()


def ppo_loss(net: Any, batch: dict, clip: float, settings: PPOSettings) -> tuple[Any, dict]:
    """L = -E[min(r A, clip(r, 1-eps, 1+eps) A)] + c_v E[(V - R)^2] - c_e E[H(pi)], r = pi / pi_old."""
    torch = _torch()
    logits, value = net(batch["frames"])
    log_probs = torch.log_softmax(logits, dim=1)
    logp = log_probs.gather(1, batch["actions"][:, None])[:, 0]
    log_ratio = logp - batch["logp"]
    ratio = log_ratio.exp()
    advantages = batch["advantages"]
    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    policy_loss = torch.max(-advantages * ratio, -advantages * ratio.clamp(1 - clip, 1 + clip)).mean()
    value_loss = ((batch["returns"] - value) ** 2).mean()
    entropy = -(log_probs.exp() * log_probs).sum(dim=1).mean()
    loss = policy_loss + settings.vf_coef * value_loss - settings.ent_coef * entropy
    with torch.no_grad():
        metrics = {
            "policy_loss": policy_loss.item(),
            "value_loss": value_loss.item(),
            "entropy": entropy.item(),
            "approx_kl": ((ratio - 1) - log_ratio).mean().item(),
            "clip_fraction": ((ratio - 1).abs() > clip).float().mean().item(),
        }
    return loss, metrics


def ppo_update(
    net: Any, optimizer: Any, batch: dict, lr: float, clip: float, settings: PPOSettings, rng
) -> dict:
    """``n_epochs`` passes over the rollout in shuffled minibatches; the mean of their metrics."""
    torch = _torch()
    for group in optimizer.param_groups:
        group["lr"] = lr
    size = len(batch["actions"])
    minibatch = size // settings.n_minibatches
    tensors = {k: torch.from_numpy(v) for k, v in batch.items()}
    sums: dict[str, float] = {}
    for _ in range(settings.n_epochs):
        order = torch.from_numpy(rng.permutation(size))
        for start in range(0, size, minibatch):
            part = {k: v[order[start : start + minibatch]] for k, v in tensors.items()}
            loss, metrics = ppo_loss(net, part, clip, settings)
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), settings.max_grad_norm)
            optimizer.step()
            for key, value in metrics.items():
                sums[key] = sums.get(key, 0.0) + value
    return {key: value / (settings.n_epochs * settings.n_minibatches) for key, value in sums.items()}


def policy_step(net: Any, frames: np.ndarray, generator: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Actions sampled from pi(.|frames), their log-probabilities and the state values."""
    torch = _torch()
    with torch.no_grad():
        logits, value = net(torch.from_numpy(frames))
        log_probs = torch.log_softmax(logits, dim=1)
        actions = torch.multinomial(log_probs.exp(), 1, generator=generator)[:, 0]
        logp = log_probs.gather(1, actions[:, None])[:, 0]
    return actions.numpy(), logp.numpy(), value.numpy()


def generalized_advantages(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    last_value: np.ndarray,
    gamma: float,
    lam: float,
) -> np.ndarray:
    """GAE: A_t = sum_l (gamma lambda)^l delta_{t+l}, delta_t = r_t + gamma V(s_{t+1}) (1 - d_t) - V(s_t)."""
    advantages = np.zeros_like(rewards)
    running = np.zeros_like(last_value)
    for t in reversed(range(len(rewards))):
        next_value = last_value if t == len(rewards) - 1 else values[t + 1]
        nonterminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_value * nonterminal - values[t]
        running = delta + gamma * lam * nonterminal * running
        advantages[t] = running
    return advantages


# --------------------------------------------------------------------------- the training run


@dataclass
class _State:
    net: Any
    optimizer: Any
    update: int = 0
    env_steps: int = 0
    wall_s: float = 0.0
    scores: deque = field(default_factory=lambda: deque(maxlen=100))
    games: int = 0


def train_atari_ppo(
    task: str,
    out: Path,
    settings: PPOSettings | None = None,
    budget_s: float | None = None,
    checkpoint_every_s: float = 300.0,
    export_to: Path | None = None,
    on_update: Callable[[dict], None] | None = None,
) -> dict:
    """Train (or go on training) a PPO expert for ``task`` in ``out``; returns the last curve row.

    Stops after ``settings.total_steps`` or after ``budget_s`` seconds of this call, whichever is
    first, saving a checkpoint either way, and exports the expert to ``export_to`` if given.
    """
    require_ale()
    torch = _torch()
    if task not in ATARI_TASKS:
        raise IcilError(f"unknown Atari task {task!r}; known: {', '.join(ATARI_TASKS)}")
    torch.set_num_threads(available_cores())
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = _settings_for(out, settings or PPOSettings())
    state = _resume(out, settings) or _fresh(settings)
    _trim_curve(out, state.update)
    envs = _make_envs(task, settings)
    obs, info = envs.reset(seed=settings.seed * 1_000_003 + state.update)
    frame_numbers = info["episode_frame_number"].copy()
    scores_now = np.zeros(settings.n_envs)
    started, last_saved, row = time.perf_counter(), time.perf_counter(), {}
    try:
        while state.update < settings.n_updates:
            tick, cpu = time.perf_counter(), time.process_time()
            seeds = np.random.SeedSequence([settings.seed, state.update]).generate_state(2)
            generator = torch.Generator().manual_seed(int(seeds[0]))
            batch, obs, frame_numbers = _rollout(
                envs, obs, frame_numbers, scores_now, state, settings, generator
            )
            frac = 1.0 - state.update / settings.n_updates
            lr, clip = settings.learning_rate * frac, settings.clip_range * frac
            metrics = ppo_update(
                state.net, state.optimizer, batch, lr, clip, settings, np.random.default_rng(seeds[1])
            )
            elapsed = time.perf_counter() - tick
            state.update += 1
            state.env_steps += settings.n_envs * settings.n_steps
            state.wall_s += elapsed
            row = _curve_row(state, settings, metrics, elapsed, time.process_time() - cpu, lr)
            _append_curve(out, row)
            if on_update is not None:
                on_update(row)
            if time.perf_counter() - last_saved > checkpoint_every_s:
                _save(out, state, settings)
                last_saved = time.perf_counter()
            if budget_s is not None and time.perf_counter() - started > budget_s:
                break
    finally:
        envs.close()
        _save(out, state, settings)
        plot_learning_curve(out)
    if export_to is not None:
        export_expert(out, task, export_to)
    return row


def _rollout(envs, obs, frame_numbers, scores_now, state, settings, generator):
    """``n_steps`` steps of every game; the batch, the last frames and episode frame counters."""
    n, steps = settings.n_envs, settings.n_steps
    frames = np.zeros((steps, n, STACK, 84, 84), dtype=np.uint8)
    actions = np.zeros((steps, n), dtype=np.int64)
    logps, values, rewards, dones = (np.zeros((steps, n), dtype=np.float32) for _ in range(4))
    for t in range(steps):
        frames[t] = obs
        actions[t], logps[t], values[t] = policy_step(state.net, obs, generator)
        obs, reward, terminated, truncated, info = envs.step(actions[t])
        rewards[t], dones[t] = np.sign(reward), terminated | truncated
        scores_now += reward
        # a new game has started where the episode frame counter went back (game over or frame limit)
        restarted = info["episode_frame_number"] < frame_numbers
        frame_numbers = info["episode_frame_number"].copy()
        for i in np.flatnonzero(restarted):
            state.scores.append(float(scores_now[i]))
            state.games += 1
            scores_now[i] = 0.0
    _, _, last_value = policy_step(state.net, obs, generator)
    advantages = generalized_advantages(
        rewards, values, dones, last_value, settings.gamma, settings.gae_lambda
    )
    batch = {
        "frames": frames.reshape(steps * n, STACK, 84, 84),
        "actions": actions.reshape(-1),
        "logp": logps.reshape(-1),
        "advantages": advantages.reshape(-1).astype(np.float32),
        "returns": (advantages + values).reshape(-1).astype(np.float32),
    }
    return batch, obs, frame_numbers


def _make_envs(task: str, settings: PPOSettings):
    from ale_py.vector_env import AtariVectorEnv
    from gymnasium.vector import AutoresetMode

    game = ATARI_TASKS[task]
    return AtariVectorEnv(
        game.game,
        settings.n_envs,
        frameskip=game.frame_skip,
        noop_max=game.noop_max,
        use_fire_reset=game.fire_reset,
        max_num_frames_per_episode=game.max_frames,
        repeat_action_probability=game.repeat_action_probability,
        stack_num=STACK,
        maxpool=True,
        grayscale=True,
        episodic_life=False,
        life_loss_info=True,
        reward_clipping=False,
        autoreset_mode=AutoresetMode.SAME_STEP,
        num_threads=min(settings.n_envs, available_cores()),
    )


def _curve_row(
    state: _State, settings: PPOSettings, metrics: dict, wall: float, cpu: float, lr: float
) -> dict:
    scores = list(state.scores)
    return {
        "update": state.update,
        "env_steps": state.env_steps,
        "wall_s": round(state.wall_s, 2),
        "steps_per_s": round(settings.n_envs * settings.n_steps / wall, 1),
        "cpu_per_wall": round(cpu / wall, 2),
        "games": state.games,
        "score_mean100": round(float(np.mean(scores)), 1) if scores else float("nan"),
        **{key: round(float(value), 6) for key, value in metrics.items()},
        "learning_rate": lr,
    }


def _trim_curve(out: Path, update: int) -> None:
    """Drop curve rows past the checkpoint (a run killed between checkpoints logged them, and
    resumes from the checkpoint's update)."""
    path = out / CURVE_FILE
    if not path.exists():
        return
    with path.open(newline="") as stream:
        rows = list(csv.DictReader(stream))
    kept = [row for row in rows if int(row["update"]) <= update]
    if len(kept) < len(rows):
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=CURVE_COLUMNS)
        writer.writeheader()
        writer.writerows(kept)
        atomic_write(path, text.getvalue().encode())


def _append_curve(out: Path, row: dict) -> None:
    path = out / CURVE_FILE
    new = not path.exists()
    with path.open("a", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=CURVE_COLUMNS)
        if new:
            writer.writeheader()
        writer.writerow(row)


# --------------------------------------------------------------------------- checkpoints


def _fresh(settings: PPOSettings) -> _State:
    torch = _torch()
    torch.manual_seed(settings.seed)
    net = actor_critic(settings.network)
    return _State(net=net, optimizer=torch.optim.Adam(net.parameters(), lr=settings.learning_rate, eps=1e-5))


def _settings_for(out: Path, settings: PPOSettings) -> PPOSettings:
    """The settings of the run saved in ``out`` (a new run takes ``settings``); only
    ``total_steps`` may differ, and then the annealing follows the new total from here on."""
    path = out / PROGRESS_FILE
    if not path.exists():
        return settings
    saved = PPOSettings(**_read_progress(path)["settings"])
    differing = [name for name, value in asdict(settings).items() if asdict(saved)[name] != value]
    if set(differing) - {"total_steps"}:
        raise IcilError(
            f"{path}: the run saved here has other settings ({', '.join(sorted(set(differing) - {'total_steps'}))}); "
            "resume it with the same settings or train into a new --out"
        )
    return replace(saved, total_steps=settings.total_steps)


def _read_progress(path: Path) -> dict:
    try:
        progress = json.loads(path.read_text(encoding="utf-8"))
        progress["settings"]["network"] = CNNShape(**progress["settings"]["network"])
        return progress
    except (json.JSONDecodeError, KeyError, TypeError) as error:
        raise IcilError(f"{path}: not a PPO progress file ({error}); move it away to start afresh") from None


def _resume(out: Path, settings: PPOSettings) -> _State | None:
    progress_path, checkpoint_path = out / PROGRESS_FILE, out / CHECKPOINT_FILE
    if not progress_path.exists():
        return None
    if not checkpoint_path.exists():
        raise IcilError(f"{out}: {PROGRESS_FILE} without {CHECKPOINT_FILE}; move both away to start afresh")
    progress = _read_progress(progress_path)
    state = _fresh(settings)
    torch = _torch()
    try:
        with np.load(checkpoint_path, allow_pickle=False) as stored:
            arrays = {key: stored[key] for key in stored.files}
        state.net.load_state_dict(
            {k[4:]: torch.from_numpy(v) for k, v in arrays.items() if k.startswith("net/")}
        )
        adam = state.optimizer.state_dict()
        adam["state"] = {
            i: {
                name: torch.from_numpy(arrays[f"adam/{i}/{name}"])
                for name in ("step", "exp_avg", "exp_avg_sq")
            }
            for i in range(len(list(state.net.parameters())))
            if f"adam/{i}/step" in arrays
        }
        state.optimizer.load_state_dict(adam)
    except (OSError, ValueError, KeyError, RuntimeError) as error:
        raise IcilError(
            f"{checkpoint_path}: cannot restore the checkpoint ({str(error).splitlines()[0]})"
        ) from None
    state.update, state.env_steps = int(progress["update"]), int(progress["env_steps"])
    state.wall_s, state.games = float(progress["wall_s"]), int(progress["games"])
    state.scores = deque(progress["recent_scores"], maxlen=100)
    return state


def _save(out: Path, state: _State, settings: PPOSettings) -> None:
    """Checkpoint first, then the progress that points at it (both atomic)."""
    arrays = {f"net/{k}": v.detach().numpy() for k, v in state.net.state_dict().items()}
    for i, moments in state.optimizer.state_dict()["state"].items():
        for name in ("step", "exp_avg", "exp_avg_sq"):
            arrays[f"adam/{i}/{name}"] = np.asarray(moments[name])
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write(out / CHECKPOINT_FILE, buffer.getvalue())
    progress = {
        "update": state.update,
        "env_steps": state.env_steps,
        "wall_s": round(state.wall_s, 2),
        "games": state.games,
        "recent_scores": list(state.scores),
        "settings": asdict(settings),
    }
    atomic_write(out / PROGRESS_FILE, (json.dumps(progress, indent=2) + "\n").encode())


def jax_params(net: Any) -> dict:
    """The torch network's weights as ``icil.experts.atari.ActorCritic``'s Flax parameters.

    Convolutions go from (out, in, h, w) to (h, w, in, out), dense layers from (out, in) to
    (in, out); the first dense layer's inputs are reordered from torch's (C, H, W) flattening to
    Flax's (H, W, C).
    """
    weights = {k: v.detach().numpy().astype(np.float32) for k, v in net.state_dict().items()}
    params: dict[str, dict[str, np.ndarray]] = {}
    for i in range(3):
        params[f"Conv_{i}"] = {
            "kernel": weights[f"convs.{i}.weight"].transpose(2, 3, 1, 0),
            "bias": weights[f"convs.{i}.bias"],
        }
    hidden = weights["hidden.weight"]
    channels = hidden.shape[1] // 49
    hidden = hidden.reshape(-1, channels, 7, 7).transpose(0, 2, 3, 1).reshape(len(hidden), -1)
    params["Dense_0"] = {"kernel": hidden.T.copy(), "bias": weights["hidden.bias"]}
    params["Dense_1"] = {"kernel": weights["policy.weight"].T.copy(), "bias": weights["policy.bias"]}
    params["Dense_2"] = {"kernel": weights["value.weight"].T.copy(), "bias": weights["value.bias"]}
    return params


def export_expert(out: Path, task: str, directory: Path) -> Path:
    """Write the checkpoint in ``out`` as an expert (``weights.npz``, ``expert.json``) in ``directory``."""
    progress = _read_progress(out / PROGRESS_FILE)
    settings = PPOSettings(**progress["settings"])
    state = _resume(out, settings)
    torch = _torch()
    metadata = {
        "algo": "ppo",
        "trained_with": f"torch {torch.__version__}",
        "hyperparameters": {k: v for k, v in asdict(settings).items() if k != "network"},
        "env_steps": state.env_steps,
        "updates": state.update,
        "training_wall_time_s": state.wall_s,
        "training_score_mean100": float(np.mean(state.scores)) if state.scores else None,
        "training_games": state.games,
    }
    return save_atari_expert(directory, task, settings.network, jax_params(state.net), metadata)


def plot_learning_curve(out: Path) -> Path | None:
    """``learning_curve.png`` beside the CSV: the mean score of the last 100 games against steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    path = out / CURVE_FILE
    if not path.exists():
        return None
    curve = pd.read_csv(path).dropna(subset=["score_mean100"])
    figure, axis = plt.subplots(figsize=(6, 3.5))
    axis.plot(curve["env_steps"] / 1e6, curve["score_mean100"], color="tab:blue")
    axis.set_xlabel("agent steps (millions; 4 frames each)")
    axis.set_ylabel("game score, mean of last 100 games")
    axis.set_title(f"PPO expert: {len(curve)} updates")
    axis.grid(alpha=0.3)
    figure.tight_layout()
    target = out / "learning_curve.png"
    figure.savefig(target, dpi=120)
    plt.close(figure)
    return target
