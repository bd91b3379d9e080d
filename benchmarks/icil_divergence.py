"""Why ICIL diverges under its own search, and what keeps it bounded (issue 41; docs/icil-divergence.md).

Everything here is trained on the training split of figure3-selected's CartPole runs (each run's
demonstrations less the 20% that model selection holds out) and scored on the held-out 20%: no test
environment is built or rolled out. ICIL is trained with the configs the committed figure3-selected
sweep searched (results/figure3-selected/cartpole/configs.json: the search before rep_norm and
dyn_learning_rate joined it) and a variant on top:

    raw      the config as searched (the paper's ICIL)
    layer    rep_norm = "layer": s and eta standardized over their dimensions
    dyn-lr   dyn_learning_rate = 1e-3 (the paper's rate) for g_s, g_eta and psi
    fixed    both (what the search space now holds)
    standardized  dyn_scale = "standardized": L_dyn per dimension in units of its batch variance
    clip     optax.clip_by_global_norm(1.0) before Adam (not an option of ICIL: a subclass here)
    no-mi    use_mi = false: L_mi gives phi and mu no gradient (what grows eta)

Commands:

    # per run: L_dyn per chunk of 1000 updates, held-out log-likelihood and accuracy -> fits.csv
    python benchmarks/icil_divergence.py fits --configs 2,5,7 --variants raw,fixed --runs 10
    # per update, one group of 5 runs: L_dyn, the dynamics networks' update norm, |s|, |eta|,
    # the decoder's saturated units -> trace_<config>_<variant>.npz, and each run's onset
    python benchmarks/icil_divergence.py trace --config 2 --variant raw
    # the onset table of a saved trace again
    python benchmarks/icil_divergence.py onsets --config 2 --variant raw
    # the tables of docs/icil-divergence.md from fits.csv (and the committed curves for "raw")
    python benchmarks/icil_divergence.py report

``fits`` trains as the sweep does (``fit`` on runs 0..R-1 in groups of 5), so its ``raw`` rows are the
committed curves' numbers (results/figure3-selected/cartpole/curves); ``report`` reads ``raw`` from
there when fits.csv has none. Both resume: a (config, variant, N) already in fits.csv is skipped.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pandas as pd

from icil.data.transitions import Transitions
from icil.engine.batching import sample_batch, stack_runs
from icil.engine.training import fit
from icil.experiments.run.holdout import action_scores, split_holdout
from icil.experiments.run.suites import demonstrations
from icil.io import atomic_write
from icil.methods import build_method
from icil.methods.icil import DYNAMICS_NETS, ICIL, apply_per_env, normalize_representation
from icil.methods.method import DataSpec
from icil.policy.trained import Policy
from icil.runtime.backend import use_all_cores
from icil.suites.suite import make_suite

use_all_cores()  # one XLA CPU device per core, before JAX starts

VARIANTS: dict[str, dict[str, Any]] = {
    "raw": {},
    "layer": {"rep_norm": "layer"},
    "dyn-lr": {"dyn_learning_rate": 1e-3},
    "fixed": {"rep_norm": "layer", "dyn_learning_rate": 1e-3},
    "standardized": {"dyn_scale": "standardized"},
    "clip": {},
    "no-mi": {"use_mi": False},
}
CLIP_NORM = 1.0


class GlobalNormClippedICIL(ICIL):
    """ICIL with every gradient clipped to global norm ``CLIP_NORM`` before Adam (variant ``clip``)."""

    def __init__(self, config: Any, spec: DataSpec) -> None:
        super().__init__(config, spec)
        self.optimizer = optax.chain(optax.clip_by_global_norm(CLIP_NORM), self.optimizer)


COMMITTED = Path("results/figure3-selected/cartpole")
COLLAPSED_DYN = 0.1
"""A final L_dyn above this is a failed decoder: a fitted one ends at 0.001-0.02, one predicting a
constant at the variance of the next observation, 0.46 on CartPole's training data."""
GROUP = 5  # fit's runs per program: runs 0-4 train together, as in the sweep


@dataclass(frozen=True)
class SearchedCell:
    """A committed figure3-selected CartPole ICIL cell: what its search trained, and its curves' name."""

    cell_hash: str
    n_traj: int
    n_spurious: int
    holdout: float
    seed: int
    configs: tuple[dict[str, Any], ...]  # each config id's full method config

    @classmethod
    def committed(cls, n_traj: int) -> SearchedCell:
        records = json.loads((COMMITTED / "configs.json").read_text())
        for cell_hash, record in records.items():
            cell, selection = record["cell"], record["selection"]
            if cell["method"] == "icil" and cell["n_traj"] == n_traj:
                ordered = sorted(selection["configs"], key=lambda c: c["config_id"])
                configs = tuple(c["method_config"] for c in ordered)
                return cls(
                    cell_hash, n_traj, cell["n_spurious"], selection["holdout"], selection["seed"], configs
                )
        raise SystemExit(f"{COMMITTED / 'configs.json'}: no ICIL cell with N = {n_traj}")

    def splits(self, runs: int) -> tuple[list[Transitions], list[Transitions]]:
        """Runs 0..runs-1: (training, held-out) as model selection split them (``fit_search``)."""
        suite = make_suite("cartpole", n_spurious=self.n_spurious)
        pairs = [
            split_holdout(demonstrations(suite, self.n_traj, r), self.holdout, (self.seed, r))
            for r in range(runs)
        ]
        return [p[0] for p in pairs], [p[1] for p in pairs]

    def method(
        self, config_id: int, variant: str, train: list[Transitions], steps: int | None = None
    ) -> ICIL:
        overrides = {**self.configs[config_id], **VARIANTS[variant]}
        if steps is not None:
            overrides["steps"] = steps
        method = build_method("icil", DataSpec.of(train[0]), overrides)
        assert isinstance(method, ICIL)
        return GlobalNormClippedICIL(method.config, method.spec) if variant == "clip" else method


# --------------------------------------------------------------------------- fits


def representation_norms(method: ICIL, state: Any, data: list[Transitions]) -> tuple[np.ndarray, np.ndarray]:
    """Per run: mean |phi(x)| and |mu^e(x)| over its training observations, before any rep_norm
    (what the losses can grow)."""
    s_norms, eta_norms = [], []
    for run, d in enumerate(data):
        nets = jax.tree.map(lambda x, run=run: x[run], state.nets.params)
        obs, env_ids = jnp.asarray(d.obs), jnp.asarray(d.env_ids)
        s = method.phi.apply(nets["phi"], obs)
        eta = apply_per_env(method.mu, nets["mu"], obs, env_ids)
        s_norms.append(float(jnp.linalg.norm(s, axis=-1).mean()))
        eta_norms.append(float(jnp.linalg.norm(eta, axis=-1).mean()))
    return np.array(s_norms), np.array(eta_norms)


def fit_rows(config_id: int, variant: str, n_traj: int, runs: int) -> pd.DataFrame:
    """Train one searched config with a variant on runs 0..runs-1; one row per run."""
    cell = SearchedCell.committed(n_traj)
    train, heldout = cell.splits(runs)
    method = cell.method(config_id, variant, train)
    started = time.perf_counter()
    result = fit(method, train, list(range(runs)))
    seconds = time.perf_counter() - started
    policy = Policy(method, method.policy_params(result.state), tuple(range(runs)))
    val_loglik, heldout_accuracy = action_scores(policy, heldout)
    _, train_accuracy = action_scores(policy, train)
    s_norm, eta_norm = representation_norms(method, result.state, train)
    dyn = np.array(
        [entry["loss_dyn"] for entry in result.history if entry["phase"] == "policy"]
    )  # (chunks, runs)
    return pd.DataFrame(
        {
            "config_id": config_id,
            "variant": variant,
            "n_traj": n_traj,
            "run": np.arange(runs),
            "final_dyn": dyn[-1],
            "max_dyn": dyn[1:].max(axis=0),  # after the first chunk, where every run starts high
            "val_loglik": val_loglik,
            "heldout_accuracy": heldout_accuracy,
            "train_accuracy": train_accuracy,
            "s_norm": s_norm,
            "eta_norm": eta_norm,
            "train_s": round(seconds, 1),
        }
    )


def committed_rows(config_ids: list[int], n_traj: int, runs: list[int]) -> pd.DataFrame:
    """The sweep's own ``raw`` numbers for the same configs and runs, from its committed curves."""
    cell = SearchedCell.committed(n_traj)
    curves = pd.read_csv(COMMITTED / "curves" / f"{cell.cell_hash}.csv")
    curves = curves[
        (curves["phase"] == "policy") & curves["config_id"].isin(config_ids) & curves["run"].isin(runs)
    ]
    rows = []
    for (config_id, run), part in curves.groupby(["config_id", "run"]):
        part = part.sort_values("step")
        last = part.iloc[-1]
        rows.append(
            {
                "config_id": config_id,
                "variant": "raw",
                "n_traj": n_traj,
                "run": run,
                "final_dyn": last["loss_dyn"],
                "max_dyn": part["loss_dyn"].iloc[1:].max(),
                "val_loglik": last["val_loglik"],
                "heldout_accuracy": last["heldout_accuracy"],
                "train_accuracy": last["train_accuracy"],
            }
        )
    return pd.DataFrame(rows)


def run_fits(args: argparse.Namespace) -> None:
    target = args.out / "fits.csv"
    done = pd.read_csv(target) if target.exists() else pd.DataFrame()
    for n_traj in args.n_traj:
        for config_id in args.configs:
            for variant in args.variants:
                if (
                    len(done)
                    and (
                        (done["config_id"] == config_id)
                        & (done["variant"] == variant)
                        & (done["n_traj"] == n_traj)
                    ).any()
                ):
                    continue  # resumed
                rows = fit_rows(config_id, variant, n_traj, args.runs)
                done = pd.concat([done, rows], ignore_index=True)
                atomic_write(target, done.to_csv(index=False).encode())
                print(
                    f"config {config_id} {variant} N={n_traj}: final L_dyn "
                    f"{np.array2string(rows['final_dyn'].to_numpy(), precision=4)}, "
                    f"held-out log-lik {rows['val_loglik'].mean():.3f} ({rows['train_s'].iloc[0]:.0f} s)",
                    flush=True,
                )


# --------------------------------------------------------------------------- per-update trace


def tree_norm(tree: Any) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def traced_update(method: ICIL, phase: Any) -> Any:
    """One policy update as ``fit`` makes it (the same key splits and batch), returning besides
    the update's metrics what the divergence is made of."""

    def step(carry: tuple[Any, jax.Array], step: jax.Array, data: Any) -> tuple[tuple[Any, jax.Array], dict]:
        state, key = carry
        key, batch_key, update_key = jax.random.split(key, 3)
        batch = sample_batch(data, batch_key, phase.batch_size, phase.balanced_envs)
        new, metrics = phase.update(state, batch, update_key, step)
        before, after = state.nets.params, new.nets.params
        a = jax.nn.one_hot(batch.actions, method.spec.n_actions)
        s_raw = method.phi.apply(before["phi"], batch.obs)
        eta_raw = apply_per_env(method.mu, before["mu"], batch.obs, batch.env_ids)
        s = normalize_representation(s_raw, method.config.rep_norm)
        eta = normalize_representation(eta_raw, method.config.rep_norm)
        s_next = method.g_s.apply(before["g_s"], jnp.concatenate([s, a], -1))
        eta_next = apply_per_env(method.g_eta, before["g_eta"], jnp.concatenate([eta, a], -1), batch.env_ids)
        first = before["psi"]["params"]["Dense_0"]
        hidden = jnp.concatenate([s_next, eta_next], -1) @ first["kernel"] + first["bias"]
        moved = jax.tree.map(jnp.subtract, after, before)
        trace = {
            "loss_dyn": metrics["loss_dyn"],
            "dyn_update_norm": tree_norm({k: moved[k] for k in DYNAMICS_NETS}),
            "mu_update_norm": tree_norm(moved["mu"]),
            "s_norm": jnp.linalg.norm(s_raw, axis=-1).mean(),
            "eta_norm": jnp.linalg.norm(eta_raw, axis=-1).mean(),
            "dyn_input_norm": jnp.linalg.norm(jnp.concatenate([s_next, eta_next], -1), axis=-1).mean(),
            "decoder_saturated": (hidden < -3.0).mean(),  # ELU units at < 5% of their slope
            "loss_mi": metrics["loss_mi"],
        }
        return (new, key), trace

    return step


def run_trace(args: argparse.Namespace) -> None:
    """Per-update trace of runs 0-4 (one group, as the sweep trains them) and each run's onset."""
    cell = SearchedCell.committed(args.n_traj[0])
    train, _ = cell.splits(GROUP)
    method = cell.method(args.config, args.variant, train, args.steps)
    data = stack_runs(train, method.spec)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(GROUP, dtype=jnp.uint32))
    init_keys, train_keys = jnp.split(jax.vmap(lambda k: jax.random.split(k, 2))(keys), 2, axis=1)
    state, key = jax.vmap(method.init)(init_keys[:, 0]), train_keys[:, 0]
    energy, policy = method.phases()
    state, key = pretrain_energy(method, energy, state, key, data)
    step = traced_update(method, policy)

    def chunk(state: Any, key: jax.Array, data: Any, first: jax.Array) -> Any:
        steps = first + jnp.arange(args.chunk, dtype=jnp.int32)
        return jax.lax.scan(lambda c, t: step(c, t, data), (state, key), steps)

    program = jax.jit(jax.vmap(chunk, in_axes=(0, 0, 0, None)))
    parts = []
    for first in range(0, method.config.steps, args.chunk):
        (state, key), trace = program(state, key, data, jnp.int32(first))
        parts.append(jax.tree.map(np.asarray, trace))
    trace = {name: np.concatenate([p[name] for p in parts], axis=1) for name in parts[0]}
    np.savez_compressed(trace_path(args), **trace)
    print(onset_table(trace).to_string(index=False))


def trace_path(args: argparse.Namespace) -> Path:
    return args.out / f"trace_config{args.config}_{args.variant}_N{args.n_traj[0]}.npz"


def pretrain_energy(method: ICIL, phase: Any, state: Any, key: jax.Array, data: Any) -> tuple[Any, jax.Array]:
    """Algorithm 1 for every run, with the key splits ``fit`` uses."""

    def one(carry: tuple[Any, jax.Array], step: jax.Array, data: Any) -> tuple[tuple[Any, jax.Array], None]:
        state, key = carry
        key, batch_key, update_key = jax.random.split(key, 3)
        batch = sample_batch(data, batch_key, phase.batch_size, phase.balanced_envs)
        return (phase.update(state, batch, update_key, step)[0], key), None

    def run(state: Any, key: jax.Array, data: Any) -> tuple[Any, jax.Array]:
        steps = jnp.arange(phase.steps, dtype=jnp.int32)
        return jax.lax.scan(lambda c, t: one(c, t, data), (state, key), steps)[0]

    return jax.jit(jax.vmap(run))(state, key, data)


def onset_table(trace: dict[str, np.ndarray], window: int = 60) -> pd.DataFrame:
    """Per run, the first update after 1000 whose L_dyn is above 0.1 and 30 times its median over
    the 200 updates before; the dynamics networks' update norm ``window`` updates before it and
    just before it, and the representations' norms then."""
    rows = []
    for run, dyn in enumerate(trace["loss_dyn"]):
        medians = np.array([np.median(dyn[max(0, t - 200) : t]) if t else dyn[0] for t in range(len(dyn))])
        late = np.arange(len(dyn)) > 1000
        onsets = np.flatnonzero(late & (dyn > 0.1) & (dyn > 30 * medians))
        row: dict[str, Any] = {"run": run, "onset": int(onsets[0]) if len(onsets) else None}
        if len(onsets):
            t = int(onsets[0])
            updates = trace["dyn_update_norm"][run]
            row |= {
                "dyn_before": medians[t],
                "dyn_at_onset": dyn[t],
                "update_norm_t-60": np.median(updates[t - window : t - window + 20]),
                "update_norm_t-1": updates[t - 1],
                "s_norm": trace["s_norm"][run, t - 1],
                "eta_norm": trace["eta_norm"][run, t - 1],
                "dyn_input_norm": trace["dyn_input_norm"][run, t - 1],
            }
        row |= {
            "eta_norm_first100": np.median(trace["eta_norm"][run, :100]),
            "eta_norm_end": np.median(trace["eta_norm"][run, -1000:]),
            "s_norm_end": np.median(trace["s_norm"][run, -1000:]),
            "final_dyn": dyn[-1000:].mean(),
            "saturated_end": trace["decoder_saturated"][run, -1000:].mean(),
        }
        rows.append(row)
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------- report


def with_committed_raw(fits: pd.DataFrame) -> pd.DataFrame:
    """``fits`` with the committed sweep's ``raw`` rows for every (config, N) it has no ``raw`` of,
    for the same runs."""
    parts = [fits]
    for (n_traj, config_id), rows in fits.groupby(["n_traj", "config_id"]):
        if not (rows["variant"] == "raw").any():
            parts.append(committed_rows([config_id], n_traj, sorted(set(rows["run"]))))
    return pd.concat(parts, ignore_index=True)


def report(args: argparse.Namespace) -> str:
    fits = pd.read_csv(args.out / "fits.csv") if (args.out / "fits.csv").exists() else pd.DataFrame()
    if len(fits):
        fits = with_committed_raw(fits)
    lines = []
    for n_traj, part in fits.groupby("n_traj"):
        lines += [
            f"N = {n_traj}: per config and variant, over runs 0-{part['run'].max()}: runs whose final L_dyn "
            f"(mean of the last 1000 updates) is above {COLLAPSED_DYN}, the median and largest final L_dyn, "
            "held-out log-likelihood and accuracy (mean), training accuracy (mean).",
            "",
            "| config | variant | failed | final L_dyn median | final L_dyn max | held-out log-lik | held-out acc | train acc |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for (config_id, variant), rows in part.groupby(["config_id", "variant"], sort=True):
            failed = int((rows["final_dyn"] > COLLAPSED_DYN).sum())
            lines.append(
                f"| {config_id} | {variant} | {failed}/{len(rows)} | {rows['final_dyn'].median():.4f} | "
                f"{rows['final_dyn'].max():.4g} | {rows['val_loglik'].mean():.3f} | "
                f"{rows['heldout_accuracy'].mean():.3f} | {rows['train_accuracy'].mean():.3f} |"
            )
        lines.append("")
    text = "\n".join(lines)
    atomic_write(args.out / "report.md", text.encode())
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=("fits", "trace", "onsets", "report"))
    parser.add_argument("--configs", default="2,5,7", help="fits: searched config ids")
    parser.add_argument("--variants", default="raw,fixed", help=f"fits: of {', '.join(VARIANTS)}")
    parser.add_argument("--config", type=int, default=2, help="trace: one config id")
    parser.add_argument("--variant", default="raw", choices=tuple(VARIANTS), help="trace: one variant")
    parser.add_argument("--n-traj", default="10", help="demonstrations per training environment")
    parser.add_argument("--runs", type=int, default=5, help="fits: runs 0..R-1")
    parser.add_argument(
        "--steps", type=int, default=None, help="trace: policy updates (the cell's by default)"
    )
    parser.add_argument("--chunk", type=int, default=1000, help="trace: updates per compiled chunk")
    parser.add_argument("--out", type=Path, default=Path("results/diagnosis/icil-divergence"))
    args = parser.parse_args()
    args.configs = [int(c) for c in args.configs.split(",")]
    args.variants = args.variants.split(",")
    args.n_traj = [int(n) for n in args.n_traj.split(",")]
    unknown = sorted(set(args.variants) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variant(s) {', '.join(unknown)}; choose from {', '.join(VARIANTS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.command == "fits":
        run_fits(args)
    elif args.command == "trace":
        run_trace(args)
    elif args.command == "onsets":
        print(onset_table(dict(np.load(trace_path(args)))).to_string(index=False))
    if args.command in ("fits", "report"):
        print(report(args))


if __name__ == "__main__":
    main()
