"""PPO for Atari experts on a CPU (Schulman et al. 2017), resumable over many sessions.

The usual Atari settings (rl-zoo3's ``atari`` entry, CleanRL's ``ppo_atari``): 8 games, 128 steps
each per rollout, 4 epochs of 4 minibatches, Adam 2.5e-4 and clip range 0.1 both annealed linearly
to 0, entropy 0.01, value 0.5, gradient norm 0.5, gamma 0.99, GAE lambda 0.95, rewards clipped to
their sign for learning, a lost life ends the value's bootstrap but not the game.

The games are ale-py's ``AtariVectorEnv`` (C++, its own threads) with the preprocessing of
``icil.envs.rotated.AtariSettings``; its frames equal icil's upright camera to within one grey level,
so the expert acts on icil's environments as it was trained.

Everything needed to go on is saved under ``OUT`` every few minutes and when stopped:
``checkpoint.msgpack`` (parameters and Adam moments, Flax msgpack: no pickle), ``progress.json``
(update, steps, wall time, recent game scores, settings) and ``learning_curve.csv`` (one row per
update: steps, steps per second, CPU seconds per wall second, mean game score of the last 100
games, losses). A resumed run restarts its games from fresh seeds, so it is not bit-identical to
one that never stopped; each update's randomness comes from ``(seed, update)`` alone.
"""

from __future__ import annotations

import csv
import json
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from icil.envs.rotated import STACK, require_ale
from icil.errors import IcilError
from icil.experts.atari import ATARI_TASKS, ActorCritic, CNNShape, init_params, save_atari_expert
from icil.io import atomic_write

CHECKPOINT_FILE = "checkpoint.msgpack"
PROGRESS_FILE = "progress.json"
CURVE_FILE = "learning_curve.csv"
CURVE_COLUMNS = (
    "update", "env_steps", "wall_s", "steps_per_s", "cpu_per_wall", "games", "score_mean100",
    "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "learning_rate",
)  # fmt: skip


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


def policy_step(params: dict, shape: CNNShape, frames: jax.Array, key: jax.Array) -> tuple[jax.Array, ...]:
    """Sample actions from pi(.|frames); their log-probabilities and the state values."""
    logits, value = ActorCritic(shape).apply({"params": params}, frames)
    actions = jax.random.categorical(key, logits)
    logp = jnp.take_along_axis(jax.nn.log_softmax(logits), actions[:, None], axis=1)[:, 0]
    return actions, logp, value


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


def ppo_loss(params: dict, shape: CNNShape, batch: dict, clip: jax.Array, settings: PPOSettings):
    """L = -E[min(r A, clip(r, 1-eps, 1+eps) A)] + c_v E[(V - R)^2] - c_e E[H(pi)], r = pi / pi_old."""
    logits, value = ActorCritic(shape).apply({"params": params}, batch["frames"])
    log_probs = jax.nn.log_softmax(logits)
    logp = jnp.take_along_axis(log_probs, batch["actions"][:, None], axis=1)[:, 0]
    log_ratio = logp - batch["logp"]
    ratio = jnp.exp(log_ratio)
    advantages = batch["advantages"]
    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    policy_loss = jnp.maximum(-advantages * ratio, -advantages * jnp.clip(ratio, 1 - clip, 1 + clip)).mean()
    value_loss = jnp.mean((batch["returns"] - value) ** 2)
    entropy = -(jnp.exp(log_probs) * log_probs).sum(axis=1).mean()
    loss = policy_loss + settings.vf_coef * value_loss - settings.ent_coef * entropy
    metrics = {
        "policy_loss": policy_loss,
        "value_loss": value_loss,
        "entropy": entropy,
        "approx_kl": jnp.mean((ratio - 1) - log_ratio),
        "clip_fraction": jnp.mean(jnp.abs(ratio - 1) > clip),
    }
    return loss, metrics


def optimizer(settings: PPOSettings) -> optax.GradientTransformation:
    """Gradient clipping and Adam's scaling; the annealed learning rate is applied in ``update``."""
    return optax.chain(optax.clip_by_global_norm(settings.max_grad_norm), optax.scale_by_adam(eps=1e-5))


def make_update(settings: PPOSettings) -> Callable:
    """One jitted PPO update: ``n_epochs`` passes over the rollout in shuffled minibatches."""
    shape, opt = settings.network, optimizer(settings)
    batch_size = settings.n_envs * settings.n_steps
    minibatch = batch_size // settings.n_minibatches
    grad = jax.grad(ppo_loss, has_aux=True)

    def minibatch_step(carry, indices):
        params, opt_state, batch, lr, clip = carry
        part = jax.tree.map(lambda x: x[indices], batch)
        grads, metrics = grad(params, shape, part, clip, settings)
        updates, opt_state = opt.update(grads, opt_state, params)
        params = optax.apply_updates(params, jax.tree.map(lambda u: -lr * u, updates))
        return (params, opt_state, batch, lr, clip), metrics

    @jax.jit
    def update(params, opt_state, batch, key, lr, clip):
        orders = jax.vmap(lambda k: jax.random.permutation(k, batch_size))(
            jax.random.split(key, settings.n_epochs)
        )
        indices = orders.reshape(settings.n_epochs * settings.n_minibatches, minibatch)
        (params, opt_state, *_), metrics = jax.lax.scan(
            minibatch_step, (params, opt_state, batch, lr, clip), indices
        )
        return params, opt_state, jax.tree.map(jnp.mean, metrics)

    return update


# --------------------------------------------------------------------------- the training run


@dataclass
class _State:
    params: dict
    opt_state: optax.OptState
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
    first, saving a checkpoint either way. When the budget is spent it exports the expert to
    ``export_to`` (``weights.npz`` and ``expert.json``) if given.
    """
    require_ale()
    if task not in ATARI_TASKS:
        raise IcilError(f"unknown Atari task {task!r}; known: {', '.join(ATARI_TASKS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = _settings_for(out, settings or PPOSettings())
    state = _resume(out, settings) or _fresh(settings)
    envs = _make_envs(task, settings)
    update = make_update(settings)
    sample = jax.jit(policy_step, static_argnums=1)
    obs, info = envs.reset(seed=settings.seed * 1_000_003 + state.update)
    frame_numbers = info["episode_frame_number"].copy()
    scores_now = np.zeros(settings.n_envs)
    started, last_saved, row = time.perf_counter(), time.perf_counter(), {}
    try:
        while state.update < settings.n_updates:
            tick, cpu = time.perf_counter(), time.process_time()
            key = jax.random.fold_in(jax.random.key(settings.seed), state.update)
            rollout_key, update_key = jax.random.split(key)
            batch, obs, frame_numbers = _rollout(
                envs, obs, frame_numbers, scores_now, state, sample, settings, rollout_key
            )
            frac = 1.0 - state.update / settings.n_updates
            lr, clip = settings.learning_rate * frac, settings.clip_range * frac
            state.params, state.opt_state, metrics = update(
                state.params, state.opt_state, batch, update_key, jnp.float32(lr), jnp.float32(clip)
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
    if export_to is not None:
        export_expert(out, task, export_to)
    return row


def _rollout(envs, obs, frame_numbers, scores_now, state, sample, settings, key):
    """``n_steps`` steps of every game; the batch, the last frames and episode frame counters."""
    n, steps = settings.n_envs, settings.n_steps
    frames = np.zeros((steps, n, STACK, 84, 84), dtype=np.uint8)
    actions = np.zeros((steps, n), dtype=np.int32)
    logps, values, rewards, dones = (np.zeros((steps, n), dtype=np.float32) for _ in range(4))
    for t in range(steps):
        frames[t] = obs
        action, logp, value = sample(state.params, settings.network, obs, jax.random.fold_in(key, t))
        actions[t], logps[t], values[t] = action, logp, value
        obs, reward, terminated, truncated, info = envs.step(np.asarray(action))
        rewards[t], dones[t] = np.sign(reward), terminated | truncated
        scores_now += reward
        # a new game has started where the episode frame counter went back (game over or frame limit)
        restarted = info["episode_frame_number"] < frame_numbers
        frame_numbers = info["episode_frame_number"].copy()
        for i in np.flatnonzero(restarted):
            state.scores.append(float(scores_now[i]))
            state.games += 1
            scores_now[i] = 0.0
    _, _, last_value = sample(state.params, settings.network, obs, key)
    advantages = generalized_advantages(
        rewards, values, dones, np.asarray(last_value), settings.gamma, settings.gae_lambda
    )
    batch = {
        "frames": frames.reshape(steps * n, STACK, 84, 84),
        "actions": actions.reshape(-1),
        "logp": logps.reshape(-1),
        "advantages": advantages.reshape(-1),
        "returns": (advantages + values).reshape(-1),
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
        num_threads=min(settings.n_envs, os.cpu_count() or 1),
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
    params = init_params(settings.network, jax.random.key(settings.seed))
    return _State(params=params, opt_state=optimizer(settings).init(params))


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
    template = _fresh(settings)
    try:
        restored = serialization.from_bytes(
            {"params": template.params, "opt_state": template.opt_state}, checkpoint_path.read_bytes()
        )
    except (ValueError, KeyError, TypeError) as error:
        raise IcilError(f"{checkpoint_path}: cannot restore the checkpoint ({error})") from None
    return _State(
        params=restored["params"],
        opt_state=restored["opt_state"],
        update=int(progress["update"]),
        env_steps=int(progress["env_steps"]),
        wall_s=float(progress["wall_s"]),
        scores=deque(progress["recent_scores"], maxlen=100),
        games=int(progress["games"]),
    )


def _save(out: Path, state: _State, settings: PPOSettings) -> None:
    """Checkpoint first, then the progress that points at it (both atomic)."""
    atomic_write(
        out / CHECKPOINT_FILE, serialization.to_bytes({"params": state.params, "opt_state": state.opt_state})
    )
    progress = {
        "update": state.update,
        "env_steps": state.env_steps,
        "wall_s": round(state.wall_s, 2),
        "games": state.games,
        "recent_scores": list(state.scores),
        "settings": asdict(settings),
    }
    atomic_write(out / PROGRESS_FILE, (json.dumps(progress, indent=2) + "\n").encode())


def export_expert(out: Path, task: str, directory: Path) -> Path:
    """Write the checkpoint in ``out`` as an expert (``weights.npz``, ``expert.json``) in ``directory``."""
    progress = _read_progress(out / PROGRESS_FILE)
    settings = PPOSettings(**progress["settings"])
    state = _resume(out, settings)
    metadata = {
        "algo": "ppo",
        "hyperparameters": {k: v for k, v in asdict(settings).items() if k != "network"},
        "env_steps": state.env_steps,
        "updates": state.update,
        "training_wall_time_s": state.wall_s,
        "training_score_mean100": float(np.mean(state.scores)) if state.scores else None,
        "training_games": state.games,
    }
    return save_atari_expert(directory, task, settings.network, state.params, metadata)
