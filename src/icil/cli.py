"""The ``icil`` command: experts, collect, train, evaluate, demo."""

from __future__ import annotations

import math
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from icil.errors import MAX_RUNS, IcilError, crash_log_path, traceback_text, user_message, write_log

if TYPE_CHECKING:
    from icil.algorithms.base import Method
    from icil.algorithms.checkpoint import Resumed
    from icil.experiments.grid import Grid

app = typer.Typer(
    help="Invariant Causal Imitation Learning: learn from several environments, act well in a new one.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
experts_app = typer.Typer(help="Train, export and evaluate the expert policies.", no_args_is_help=True)
app.add_typer(experts_app, name="experts")
console = Console()
err_console = Console(stderr=True)

# The registries, spelled out for the help texts: importing them loads JAX (seconds) just to print
# --help. tests/test_packaging.py checks that they name exactly what the registries hold.
METHOD_NAMES = (
    "bc, bc-irm, rcal, rcal-irm, edm, edm-irm, valuedice, valuedice-irm, bc-vrex, bc-groupdro, bc-coral, icil"
)
"""``icil.algorithms.METHODS``."""
CONTROL_SUITES = "cartpole, acrobot or lunarlander"
ATARI_EXPERTS = ("beamrider",)
PIXEL_SUITES = ("beamrider",)
EXPERT_TASKS = "cartpole, acrobot, lunarlander or beamrider"
"""``icil.suites.TASKS``; lunarlander needs the box2d extra."""
GRID_SUITES = "cartpole, acrobot, lunarlander, beamrider, icu-hospitals"
"""``icil.experiments.suites.SUITE_KINDS``: the control suites, the pixel suite and the clinical one."""


def _print_version(value: bool) -> None:
    if value:
        console.print(f"icil {_version()}", highlight=False)
        raise typer.Exit()


def _version() -> str:
    """The installed distribution's version (the package's own when run from a source tree)."""
    import importlib.metadata

    try:
        return importlib.metadata.version("icil")
    except importlib.metadata.PackageNotFoundError:
        from icil import __version__

        return __version__


@app.callback()
def _main_options(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_print_version, is_eager=True, help="print the version and exit"),
    ] = False,
) -> None:
    """Invariant Causal Imitation Learning: learn from several environments, act well in a new one."""


MAX_SEED = 2**32 - 1  # what a JAX PRNG key and numpy's SeedSequence both take


def check_at_least(value: int | None, flag: str, minimum: int = 1) -> None:
    if value is not None and value < minimum:
        raise IcilError(f"{flag} must be at least {minimum}, got {value}")


def check_runs(count: int, flag: str) -> int:
    """A number of runs: they train together, in memory, so at most ``MAX_RUNS``."""
    check_at_least(count, flag)
    if count > MAX_RUNS:
        raise IcilError(f"{flag} must be a count from 1 to {MAX_RUNS} (runs train together), got {count}")
    return count


def check_seed(seed: int, flag: str = "--seed") -> int:
    if not 0 <= seed <= MAX_SEED:
        raise IcilError(f"{flag} must be a whole number from 0 to {MAX_SEED}, got {seed}")
    return seed


def parse_seeds(text: str) -> list[int]:
    """``3`` means seeds 0, 1, 2; ``4,7`` means seeds 4 and 7."""
    try:
        if "," in text:
            parts = [s for s in text.split(",") if s.strip()]
            if len(parts) > MAX_RUNS:
                raise IcilError(f"--seeds lists {len(parts)} seeds; at most {MAX_RUNS} runs train together")
            seeds = [int(s) for s in parts]
        else:
            seeds = list(range(check_runs(int(text), "--seeds")))
    except ValueError:
        raise IcilError(f"--seeds must be a count (3) or a list (0,4,7), got {text!r}") from None
    if not seeds:
        raise IcilError(f"--seeds lists no seed, got {text!r}")
    if len(set(seeds)) != len(seeds):
        raise IcilError(f"--seeds lists a seed twice: {text!r}")
    for seed in seeds:
        check_seed(seed, "--seeds")
    return seeds


def parse_overrides(pairs: list[str]) -> dict[str, str]:
    """``--set key=value`` pairs; a number that is not finite (inf, nan) is refused here."""
    overrides = {}
    for pair in pairs:
        key, _, value = (part.strip() for part in pair.partition("="))
        if not key or "=" not in pair:
            raise IcilError(f"--set expects key=value, got {pair!r}")
        try:
            number = float(value)
        except ValueError:
            number = 0.0
        if not math.isfinite(number):
            raise IcilError(f"--set {key}={value}: the value must be a finite number")
        overrides[key] = value
    return overrides


# --------------------------------------------------------------------------- experts


@experts_app.command("train")
def experts_train(
    task: Annotated[str, typer.Argument(help=EXPERT_TASKS)],
    algo: Annotated[str, typer.Option(help="ppo or dqn (rl-zoo3 hyperparameters; beamrider: ppo)")] = "ppo",
    seed: int = 0,
    timesteps: Annotated[
        int | None, typer.Option(help="override rl-zoo3's n_timesteps (beamrider: agent steps, 10M)")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="directory (default: the shipped expert's)")] = None,
    checkpoint: Annotated[
        Path, typer.Option(help="beamrider: the run's checkpoint and learning curve; resumed if there")
    ] = Path("results/experts/beamrider"),
    minutes: Annotated[
        float | None, typer.Option(help="beamrider: stop after this many minutes (checkpointed, resumable)")
    ] = None,
) -> None:
    """Train an expert (control tasks: the 'experts' extra; beamrider: the 'atari' extra), export it."""
    from icil.io import check_output_directory

    check_seed(seed)
    check_at_least(timesteps, "--timesteps")
    if out is not None:
        check_output_directory(out)
    if task in ATARI_EXPERTS:
        _train_atari_expert(task, algo, seed, timesteps, out, checkpoint, minutes)
        return
    from icil.experts import train_expert

    directory = train_expert(task, algo=algo, seed=seed, out=out, timesteps=timesteps)
    console.print(f"expert written to {directory}")


def _train_atari_expert(
    task: str,
    algo: str,
    seed: int,
    timesteps: int | None,
    out: Path | None,
    checkpoint: Path,
    minutes: float | None,
) -> None:
    from icil.experts.atari import WEIGHTS_ROOT
    from icil.experts.ppo_atari import PPOSettings, train_atari_ppo
    from icil.progress import progress_bar

    if algo != "ppo":
        raise IcilError(f"the {task} expert is trained with ppo only, got --algo {algo}")
    if minutes is not None and minutes <= 0:
        raise IcilError(f"--minutes must be positive, got {minutes}")
    settings = PPOSettings(seed=seed, **({"total_steps": timesteps} if timesteps else {}))
    with progress_bar(f"{task} PPO", total=settings.total_steps) as advance:

        def on_update(row: dict) -> None:
            advance(row["env_steps"], f"score {row['score_mean100']} · {row['steps_per_s']:.0f} steps/s")

        row = train_atari_ppo(
            task,
            checkpoint,
            settings,
            budget_s=None if minutes is None else 60 * minutes,
            export_to=out or WEIGHTS_ROOT / task,
            on_update=on_update,
        )
    console.print(
        f"{task}: {row.get('env_steps', 0):,} of {settings.total_steps:,} steps, mean score of the last 100 games "
        f"{row.get('score_mean100')}; checkpoint in {checkpoint}, expert written to {out or WEIGHTS_ROOT / task}"
    )


@experts_app.command("evaluate")
def experts_evaluate(
    task: Annotated[str, typer.Argument(help=EXPERT_TASKS)],
    episodes: int = 100,
    seed: int = 0,
) -> None:
    """Mean return of the shipped expert on the raw task (beamrider: whole games, upright camera);
    the last line is the mean."""
    check_at_least(episodes, "--episodes")
    check_seed(seed)
    if task in ATARI_EXPERTS:
        from icil.experts.atari import evaluate_atari_expert

        result = evaluate_atari_expert(task, episodes=episodes, seed=seed)
    else:
        from icil.experts import evaluate_expert

        result = evaluate_expert(task, episodes=episodes, seed=seed)
    console.print(
        f"{task}: {episodes} episodes, return {result.returns.mean():.2f} ± {result.returns.std():.2f}"
    )
    print(f"{result.returns.mean():.4f}")


# --------------------------------------------------------------------------- collect


def _collect_pixels(suite: str, n_traj: int, seed: int, out: Path, into: Path | None = None) -> None:
    """Expert games through the suite's turned training cameras, frames stored once (written to
    ``into``, the staging folder of ``out``, where given)."""
    import importlib.metadata

    from icil.collect import package_versions
    from icil.collect_frames import collect_frame_demonstrations
    from icil.experts.atari import load_atari_expert
    from icil.frame_data import save_frame_dataset
    from icil.pixel_suite import PixelSuite

    chosen = PixelSuite(suite)
    expert = load_atari_expert(suite)
    with console.status(f"recording {n_traj} expert games per training camera of {suite}"):
        demos = collect_frame_demonstrations(
            expert.act, expert.settings, chosen.train_cameras, n_traj, seed, chosen.n_actions
        )
    manifest = {
        "suite": chosen.to_json(),
        "seed": seed,
        "n_traj": n_traj,
        "expert": {k: expert.metadata.get(k) for k in ("algo", "env_steps", "training_score_mean100")},
        "versions": {**package_versions(), "ale-py": importlib.metadata.version("ale-py")},
    }
    save_frame_dataset(into or out, demos, manifest)
    counts = ", ".join(f"{n}: {c}" for n, c in zip(demos.env_names, demos.env_counts(), strict=True))
    console.print(f"{len(demos)} transitions ({counts}), {len(demos.frames) - 1} frames, written to {out}")


@app.command()
def collect(
    out: Annotated[Path, typer.Option(help="new dataset directory")],
    suite: Annotated[str | None, typer.Option(help=f"{CONTROL_SUITES}, or beamrider (pixels)")] = None,
    n_traj: Annotated[int | None, typer.Option(help="trajectories from each training environment")] = None,
    seed: int = 0,
    n_spurious: Annotated[int, typer.Option(help="number of spurious variables k")] = 3,
    env_id: Annotated[
        bool, typer.Option("--env-id/--no-env-id", help="append the environment identifier")
    ] = True,
    stride: Annotated[int | None, typer.Option(help="next observation x_{t+stride}")] = None,
    protocol: Annotated[
        str, typer.Option(help="paper, or official (the official code's CartPole set-up)")
    ] = "paper",
    from_table: Annotated[
        Path | None, typer.Option(help="your own long table (CSV or Parquet) instead of a suite")
    ] = None,
    site_column: Annotated[str, typer.Option(help="table: the site (hospital) column")] = "site",
    stay_column: Annotated[str, typer.Option(help="table: the stay (patient episode) column")] = "stay_id",
    hour_column: Annotated[str, typer.Option(help="table: the hour column")] = "hour",
    action_column: Annotated[str, typer.Option(help="table: the action column (integers from 0)")] = "action",
    covariates: Annotated[str | None, typer.Option(help="table: comma-separated covariate columns")] = None,
    covariate_prefix: Annotated[
        str | None, typer.Option(help="table: covariate columns start with this")
    ] = None,
    current_prefix: Annotated[
        str | None,
        typer.Option(help="table: columns used at the current hour only (not stacked over history)"),
    ] = None,
    history: Annotated[int, typer.Option(help="table: hours of covariates per observation")] = 4,
    test_site: Annotated[
        str | None, typer.Option(help="table: the held-out site, written to OUT/test")
    ] = None,
    n_actions: Annotated[
        int | None, typer.Option(help="table: number of actions (default: max action + 1)")
    ] = None,
    from_minari: Annotated[
        str | None,
        typer.Option(help="comma-separated Minari dataset ids instead of a suite, one environment each"),
    ] = None,
    minari_root: Annotated[
        Path | None,
        typer.Option(help="Minari's datasets folder (default: $MINARI_DATASETS_PATH or ~/.minari/datasets)"),
    ] = None,
) -> None:
    """Record expert demonstrations in a suite's training environments, or read your own table or Minari datasets."""
    from icil.collect import collect_to_dir
    from icil.data import load_dataset
    from icil.io import check_output_directory, staged_output
    from icil.suites import get_suite

    check_output_directory(out)
    check_seed(seed)
    if from_table is not None and from_minari is not None:
        raise IcilError("give --from-table or --from-minari, not both")
    if from_minari is not None:
        _collect_minari(_str_list(from_minari) or [], out, minari_root)
        return
    if from_table is not None:
        _collect_table(
            from_table,
            out,
            dict(
                site_column=site_column,
                stay_column=stay_column,
                hour_column=hour_column,
                action_column=action_column,
                covariates=_str_list(covariates),
                covariate_prefix=covariate_prefix,
                current_prefix=current_prefix,
                history=history,
                test_site=test_site,
                n_actions=n_actions,
            ),
        )
        return
    if suite is None or n_traj is None:
        raise IcilError("give --suite and --n-traj (or --from-table FILE for your own data)")
    check_at_least(n_traj, "--n-traj")
    check_new_directory(out)
    # written beside OUT and moved into place once complete: a failed collect leaves OUT as it was
    if suite in PIXEL_SUITES:
        with staged_output(out) as staging:
            _collect_pixels(suite, n_traj, seed, out, into=staging)
        return
    chosen = get_suite(suite, n_spurious=n_spurious, include_id=env_id, stride=stride, protocol=protocol)
    with (
        staged_output(out) as staging,
        console.status(f"collecting {n_traj} trajectories per training environment of {suite}"),
    ):
        collect_to_dir(chosen, n_traj, seed, staging)
    counts = load_dataset(out).manifest["counts"]
    console.print(
        f"dataset written to {out}: " + ", ".join(f"{k} {v} transitions" for k, v in counts.items())
    )


def _collect_table(source: Path, out: Path, options: dict) -> None:
    """Training sites to OUT (or OUT/train with a test site), the held-out site to OUT/test."""
    from icil.collect import package_versions
    from icil.data import save_dataset
    from icil.io import staged_output
    from icil.tabular import transitions_from_table

    if not source.is_file():
        raise IcilError(f"{source}: file not found")
    check_new_directory(out)
    train_data, test_data, summary = transitions_from_table(source, **options)
    manifest = {"source": str(source), "table": summary.to_json(), "versions": package_versions()}
    train_dir = out / "train" if test_data is not None else out
    with staged_output(out) as staging:  # both datasets, or neither
        save_dataset(staging / "train" if test_data is not None else staging, train_data, manifest)
        if test_data is not None:
            save_dataset(staging / "test", test_data, manifest)
    for line in summary.lines():
        console.print(line, highlight=False)
    console.print(
        f"training sites written to {train_dir}" + (f", test site to {out / 'test'}" if test_data else "")
    )


def _collect_minari(ids: list[str], out: Path, root: Path | None) -> None:
    """Minari datasets, one environment each, saved as the icil dataset OUT."""
    from icil.frame_data import load_any_dataset
    from icil.minari_io import import_minari_to_dir

    check_new_directory(out)
    path = import_minari_to_dir(ids, out, root)
    counts = load_any_dataset(path).manifest["counts"]
    console.print(
        f"dataset written to {path}: " + ", ".join(f"{k} {v} transitions" for k, v in counts.items())
    )


@app.command()
def export(
    dataset: Annotated[Path, typer.Argument(help="dataset directory made by 'icil collect'")],
    name: Annotated[str, typer.Argument(help="Minari name: environment ENV becomes NAME-ENV/expert-v0")],
    to: Annotated[str, typer.Option(help="the format to write: minari")],
    minari_root: Annotated[
        Path | None,
        typer.Option(help="Minari's datasets folder (default: $MINARI_DATASETS_PATH or ~/.minari/datasets)"),
    ] = None,
    run_seed: Annotated[
        int, typer.Option(help="the training run (icil train's seed) whose test environment is eval_env_spec")
    ] = 0,
) -> None:
    """Write a dataset in another format: each environment as one Minari dataset, with its gymnasium environments."""
    from icil.minari_io import default_root, export_to_minari

    if to != "minari":
        raise IcilError(f"--to {to!r} is not a format icil writes; choose minari")
    check_seed(run_seed, "--run-seed")
    exported = export_to_minari(dataset, name, minari_root, run_seed)
    console.print(f"Minari datasets written under {minari_root or default_root()}: {', '.join(exported.ids)}")
    console.print(exported.note, highlight=False, soft_wrap=True)  # one line, however wide


def check_new_directory(path: Path, flag: str = "--out") -> None:
    """Refuse, before any work, an output that cannot be made or already holds something."""
    from icil.io import check_output_directory, not_empty

    check_output_directory(path, flag)
    if path.is_dir() and any(path.iterdir()):
        raise not_empty(path, flag)


# --------------------------------------------------------------------------- train


TRAINING_CHECKPOINT = "training"
"""In ``icil train``'s --out while it trains: the checkpoint a stopped training resumes from."""


def check_training_directory(out: Path, tensorboard: Path | None = None) -> None:
    """Refuse an ``icil train --out`` that holds anything but a stopped training's checkpoint (and
    the --tensorboard folder, when it is inside): a policy is not mixed into other files."""
    if not out.is_dir():
        return
    kept = {TRAINING_CHECKPOINT}
    if tensorboard is not None and tensorboard.absolute().is_relative_to(out.absolute()):
        kept |= set(tensorboard.absolute().relative_to(out.absolute()).parts[:1])
    others = sorted(entry.name for entry in out.iterdir() if entry.name not in kept)
    if others:
        shown = ", ".join(others[:3]) + (f" and {len(others) - 3} more" if len(others) > 3 else "")
        raise IcilError(
            f"{out}: directory is not empty ({shown}) and holds no stopped training; "
            "choose a new --out or remove it first"
        )


def _say_resumed(console: Console, learner: Method, out: Path) -> Callable[[Resumed], None]:
    def say(resumed: Resumed) -> None:
        phase = learner.phases()[resumed.phase_index].name
        console.print(
            f"resuming the stopped training in {out / TRAINING_CHECKPOINT}: "
            f"phase '{phase}' from update {resumed.steps_done}"
        )

    return say


@app.command()
def train(
    method: Annotated[str, typer.Option(help=f"imitation method: {METHOD_NAMES}")],
    data: Annotated[Path, typer.Option(help="dataset directory made by 'icil collect'")],
    out: Annotated[Path, typer.Option(help="new policy directory")],
    seeds: Annotated[str, typer.Option(help="a count (3 = seeds 0,1,2) or a list (0,4,7)")] = "1",
    steps: Annotated[int | None, typer.Option(help="updates (default: the method's, 10k)")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="config override key=value")] = None,
    holdout: Annotated[
        float | None,
        typer.Option(help="hold out this fraction of each environment's trajectories; score it per chunk"),
    ] = None,
    tensorboard: Annotated[
        Path | None, typer.Option(help="also log the curves for TensorBoard here (the 'tensorboard' extra)")
    ] = None,
) -> None:
    """Train a method on a dataset, all seeds together, and save the policy and its training
    curves (history.csv: one row per chunk of updates and run). The training is checkpointed in
    OUT/training every 10 minutes: run the same command again to resume a stopped one."""
    from icil.algorithms import build_method, get_method
    from icil.algorithms.base import DataSpec
    from icil.algorithms.checkpoint import TrainingCheckpoint
    from icil.experiments.curves import HISTORY_FILE, CurveRecorder, split_for_training, write_history
    from icil.frame_data import load_any_dataset
    from icil.io import check_output_directory, staged_output
    from icil.policy import CONFIG_FILE, from_fit
    from icil.progress import fit_with_progress

    check_output_directory(out)
    if tensorboard is not None:
        check_output_directory(tensorboard, "--tensorboard")
    if (out / CONFIG_FILE).exists():
        raise IcilError(f"{out}: a policy is already saved there; choose another --out")
    check_training_directory(out, tensorboard)
    run_seeds = parse_seeds(seeds)
    overrides: dict[str, str | int] = dict(parse_overrides(set_ or []))
    if steps is not None:
        overrides["steps"] = steps
    get_method(method).Config.from_dict(overrides)  # a bad method or config fails before loading data
    dataset = load_any_dataset(data)
    transitions, split = split_for_training(dataset.transitions, holdout)
    learner = build_method(method, DataSpec.of(transitions), overrides)
    checkpoint = TrainingCheckpoint(out / TRAINING_CHECKPOINT, on_resume=_say_resumed(console, learner, out))
    with CurveRecorder(learner, run_seeds, split, tensorboard) as recorder:
        result = fit_with_progress(
            learner, [transitions], run_seeds, console, recorder.on_state, recorder.on_history, checkpoint
        )
    info = {
        "data": str(data),
        "suite": dataset.manifest.get("suite"),
        "table": dataset.manifest.get("table"),
        "seconds": result.seconds,
    }
    if split is not None:
        info["holdout"] = {"fraction": holdout, "heldout_transitions_per_env": split[1].env_counts().tolist()}
    policy = from_fit(learner, result.state, tuple(run_seeds), info)
    policy.check_finite(f"{out}: nothing saved")
    # written beside OUT and moved in once complete, policy.json last: OUT never holds half a policy
    with staged_output(out, merge=True, last=CONFIG_FILE) as staging:
        policy.save(staging)
        write_history(staging, result.history, run_seeds)
    checkpoint.remove()
    console.print(
        f"policy of {len(run_seeds)} run(s) written to {out} ({sum(result.seconds.values()):.1f} s); "
        f"training curves in {out / HISTORY_FILE}"
    )


# --------------------------------------------------------------------------- evaluate


@app.command()
def evaluate(
    policy: Annotated[Path, typer.Option(help="policy directory made by 'icil train'")],
    suite: Annotated[
        str | None, typer.Option(help=f"{CONTROL_SUITES} (default: the one the policy was trained on)")
    ] = None,
    episodes: int = 300,
    envs: Annotated[str, typer.Option(help="comma-separated environments")] = "train0,test",
    out: Annotated[Path | None, typer.Option(help="CSV file (default: POLICY/evaluation.csv)")] = None,
    data: Annotated[
        Path | None, typer.Option(help="a dataset: score action matching (ACC, AUC, APR) per site instead")
    ] = None,
) -> None:
    """Roll out a trained policy in suite environments (or match a dataset's actions); prints a table and writes a CSV."""
    from icil.evaluate import evaluate_policy
    from icil.io import check_output_file
    from icil.policy import Policy
    from icil.suites import get_suite, suite_from_json

    if out is None and policy.exists() and not policy.is_dir():  # the default --out is inside POLICY
        raise IcilError(
            f"--policy {policy}: a file, not a policy directory; give the folder 'icil train' wrote"
        )
    target = check_output_file(out or policy / ("action_matching.csv" if data else "evaluation.csv"))
    check_at_least(episodes, "--episodes")
    env_names = _str_list(envs)
    if not env_names:
        raise IcilError(f"--envs names no environment, got {envs!r}")
    loaded = Policy.load(policy)
    if data is not None:
        _evaluate_matching(loaded, data, target)
        return
    if loaded.method.spec.is_frames:
        _evaluate_frames(loaded, suite, env_names, episodes, target)
        return
    stored = loaded.info.get("suite")
    if stored:
        chosen = suite_from_json(stored)
        if suite is not None and suite != chosen.name:
            raise IcilError(f"{policy} was trained on suite {chosen.name}, not {suite}")
    elif suite is not None:
        chosen = get_suite(suite)
    else:
        raise IcilError(f"{policy} records no suite; pass --suite")
    loaded.check_suite(chosen)
    for name in env_names:
        chosen.env(name, seed=0)  # an unknown environment fails before any rollout
    with console.status(f"evaluating {loaded.n_runs} run(s) x {episodes} episodes"):
        rows = evaluate_policy(loaded, chosen, envs=env_names, episodes=episodes)
    _show_returns(rows, f"{loaded.method.name} on {chosen.name}", target)


def _show_returns(rows, title: str, target: Path) -> None:
    """Write evaluation rows to ``target`` and print their returns and action match."""
    from icil.io import write_csv

    write_csv(rows, target)
    print_rows(rows, title, {"return": "{:.1f}", "normalized_return": "{:.3f}", "action_match": "{:.3f}"})
    console.print(f"written to {target}")


def _evaluate_frames(loaded, suite: str | None, env_names: list[str], episodes: int, target: Path) -> None:
    from icil.evaluate_frames import evaluate_frame_policy
    from icil.pixel_suite import PixelSuite

    name = (loaded.info.get("suite") or {}).get("name", suite)
    if name is None or (suite is not None and suite != name):
        raise IcilError(f"{loaded.source} was trained on suite {name}; pass --suite {name} or leave it out")
    chosen = PixelSuite(name)
    with console.status(f"evaluating {loaded.n_runs} run(s) x {episodes} games per camera"):
        rows = evaluate_frame_policy(loaded, chosen, envs=env_names, episodes=episodes)
    _show_returns(rows, f"{loaded.method.name} on {chosen.name}", target)


def print_rows(rows, title: str, formats: dict[str, str]) -> None:
    """A table of run, seed, env and the formatted columns of ``rows``."""
    table = Table(title=title)
    for column in ("run", "seed", "env", *formats):
        table.add_column(column, justify="right")
    for row in rows.to_dict("records"):
        cells = [str(row["run"]), str(row["seed"]), row["env"]]
        table.add_row(*cells, *(fmt.format(row[column]) for column, fmt in formats.items()))
    console.print(table)


def _evaluate_matching(policy, data: Path, target: Path) -> None:
    from icil.data import load_dataset
    from icil.evaluate import action_match_table
    from icil.io import write_csv

    dataset = load_dataset(data)
    policy.check_dataset(dataset)
    rows = action_match_table(policy, dataset.transitions)
    write_csv(rows, target)
    print_rows(
        rows,
        f"{policy.method.name}: action matching on {data}",
        dict.fromkeys(("acc", "auc", "apr"), "{:.3f}"),
    )
    console.print(f"written to {target}")


# --------------------------------------------------------------------------- predict and export


@app.command()
def predict(
    policy: Annotated[Path, typer.Option(help="policy directory made by 'icil train'")],
    out: Annotated[Path, typer.Option(help="predictions file, .csv or .parquet (replaced if it exists)")],
    data: Annotated[Path | None, typer.Option(help="a dataset directory made by 'icil collect'")] = None,
    table: Annotated[
        Path | None, typer.Option(help="a long table (CSV or Parquet) with the policy's covariates")
    ] = None,
    run: Annotated[int | None, typer.Option(help="one run (default: every run)")] = None,
    site_column: Annotated[str, typer.Option(help="table: the site (hospital) column")] = "site",
    stay_column: Annotated[str, typer.Option(help="table: the stay (patient episode) column")] = "stay_id",
    hour_column: Annotated[str, typer.Option(help="table: the hour column")] = "hour",
    action_column: Annotated[
        str, typer.Option(help="table: the logged action column (optional in the table)")
    ] = "action",
) -> None:
    """Action probabilities of each run for every row of a dataset or table, written to a file."""
    from icil.data import load_dataset
    from icil.policy import Policy
    from icil.predict import check_prediction_file, predict_dataset, predict_table, write_predictions

    target = check_prediction_file(out)
    if (data is None) == (table is None):
        raise IcilError("give one of --data DATASET_DIR or --table FILE")
    loaded = Policy.load(policy)
    if run is not None:
        loaded.check_run(run)
    if data is not None:
        rows = predict_dataset(loaded, load_dataset(data), runs=run)
    else:
        columns = dict(
            site_column=site_column,
            stay_column=stay_column,
            hour_column=hour_column,
            action_column=action_column,
        )
        rows = predict_table(loaded, table, runs=run, **columns)
    write_predictions(rows, target)
    runs = loaded.n_runs if run is None else 1
    console.print(f"{len(rows)} predictions ({runs} run(s) x {len(rows) // runs} rows) written to {target}")


@app.command("export-policy")
def export_policy_command(
    policy: Annotated[Path, typer.Option(help="policy directory made by 'icil train'")],
    out: Annotated[Path, typer.Option(help="FILE.jaxexport; FILE.jaxexport.json describes it")],
    run: Annotated[int, typer.Option(help="the run to export")] = 0,
    platforms: Annotated[str, typer.Option(help="comma-separated: cpu, cuda, rocm, tpu")] = "cpu,cuda",
) -> None:
    """Export one run as a serialized JAX function (observations to action probabilities, any batch)."""
    from icil.policy import Policy
    from icil.predict import check_export_file, check_platforms, export_policy, sidecar_path

    target = check_export_file(out)
    chosen = check_platforms(_str_list(platforms) or [])
    loaded = Policy.load(policy)
    loaded.check_run(run)
    export_policy(loaded, target, run=run, platforms=chosen)
    spec = loaded.method.spec
    console.print(
        f"run {run} of {policy} exported to {target} (float32 ({spec.obs_dim},) observations in a batch, "
        f"{spec.n_actions} action probabilities out, {', '.join(chosen)}); described in {sidecar_path(target)}"
    )


# --------------------------------------------------------------------------- experiments


BACKENDS = ("local", "ray")


def _int_list(text: str | None, option: str) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise IcilError(f"{option} must be comma-separated integers, got {text!r}") from None


def _str_list(text: str | None) -> list[str] | None:
    return None if text is None else [v.strip() for v in text.split(",") if v.strip()]


@app.command()
def reproduce(
    experiment: Annotated[
        str,
        typer.Argument(
            help="figure3, figure3-selected, ablations, train-test, noise, table2-calibration, table2 "
            "(on the calibration's chosen variant), table2-paper, table2-25, calibration --suite S (a "
            "control suite's spurious variants) or calibrated --suite S (the benchmark on its chosen variant)"
        ),
    ],
    suite: Annotated[
        str | None, typer.Option(help=f"comma-separated suites: {GRID_SUITES} (default: the grid's)")
    ] = None,
    quick: Annotated[
        bool,
        typer.Option(
            help="the grid's reduced version (control suites: 2 runs, N in {1, 10}, 2000 updates, 50 "
            "episodes; beamrider: BC, EDM, ICIL, 3 runs, N in {1, 5, 20}, 2000 updates, 30 games)"
        ),
    ] = False,
    methods: Annotated[
        str | None, typer.Option(help=f"comma-separated methods: {METHOD_NAMES} (default: the grid's)")
    ] = None,
    n_traj: Annotated[str | None, typer.Option(help="comma-separated N")] = None,
    n_spurious: Annotated[str | None, typer.Option(help="comma-separated k")] = None,
    ablations: Annotated[str | None, typer.Option(help="comma-separated ablations (ICIL)")] = None,
    runs: int | None = None,
    steps: int | None = None,
    episodes: int | None = None,
    eval_envs: Annotated[str | None, typer.Option(help="comma-separated evaluation environments")] = None,
    grid_file: Annotated[Path | None, typer.Option(help="a TOML grid instead of the built-in one")] = None,
    select: Annotated[
        str | None,
        typer.Option(
            help="train-val: select each method's config on held-out training trajectories (the grid's "
            "\\[selection] search spaces, or figure3-selected's); paper: the paper's configs"
        ),
    ] = None,
    n_configs: Annotated[int | None, typer.Option(help="configs searched per method (with --select)")] = None,
    oracle: Annotated[
        bool | None,
        typer.Option("--oracle/--no-oracle", help="also report the test-env oracle (rolls out every config)"),
    ] = None,
    out: Annotated[Path, typer.Option(help="results root: OUT/EXPERIMENT/SUITE/results.csv")] = Path(
        "results"
    ),
    backend: Annotated[str, typer.Option(help="local (in-process) or ray")] = "local",
    address: Annotated[str | None, typer.Option(help="address of an existing Ray cluster")] = None,
    retry_failed: Annotated[bool, typer.Option(help="run failed cells again")] = False,
    jobs: Annotated[
        int | None,
        typer.Option(help="cells in flight at once, each in its own process (default: one per core)"),
    ] = None,
    wait: Annotated[
        bool, typer.Option(help="wait for another sweep writing into OUT instead of refusing")
    ] = False,
    plan: Annotated[
        bool,
        typer.Option(help="list the cells still to run, each with an estimate of its time, and stop"),
    ] = False,
) -> None:
    """Run one of the paper's experiments (resumable), then draw its figures and report."""
    from icil.experiments.calibration import CALIBRATION, CHOICE_FILE, read_choice_line, write_calibration
    from icil.experiments.control_calibration import write_calibration as write_control_calibration
    from icil.experiments.figures import report_directory
    from icil.experiments.grid import CONTROL_CALIBRATIONS, experiment_folder, load_grid
    from icil.experiments.runner import run_grid
    from icil.io import check_output_directory, output_lock, resolve_inside
    from icil.progress import sweep_progress
    from icil.workers import available_cores

    check_output_directory(out)
    if jobs is not None and jobs < 1:
        raise IcilError(f"--jobs must be at least 1, got {jobs}")
    if backend not in BACKENDS:
        raise IcilError(f"unknown --backend '{backend}'; choose {' or '.join(BACKENDS)}")
    check_at_least(n_configs, "--n-configs")
    grid = load_grid(
        experiment,
        quick=quick,
        file=grid_file,
        select=select,
        n_configs=n_configs,
        oracle=oracle,
        results=out,
        suites=_str_list(suite),
        methods=_str_list(methods),
        n_traj=_int_list(n_traj, "--n-traj"),
        n_spurious=_int_list(n_spurious, "--n-spurious"),
        ablations=_str_list(ablations),
        runs=runs,
        steps=steps,
        episodes=episodes,
        eval_envs=_str_list(eval_envs),
    )
    grid.check_known()
    _describe_sweep(grid, out)
    _describe_pending(grid, out, retry_failed, plan)
    if plan:
        return
    with output_lock(out, wait=wait), sweep_progress(grid.experiment, console) as on_cell:
        tables = run_grid(
            grid,
            out,
            backend=backend,
            address=address,
            retry_failed=retry_failed,
            on_cell=on_cell,
            jobs=available_cores() if jobs is None else jobs,
        )
    written = []
    for table in tables:
        written += report_directory(table.parent)
    if grid.experiment == CALIBRATION:  # the pre-registered choice of table 2's variant
        root = resolve_inside(out, *experiment_folder(CALIBRATION))
        written += write_calibration(root)
        console.print(read_choice_line(root / CHOICE_FILE), highlight=False)
    if grid.experiment in CONTROL_CALIBRATIONS:  # the pre-registered choice of a control suite's variant
        root = resolve_inside(out, *experiment_folder(grid.experiment))
        written += write_control_calibration(root)
        console.print(read_choice_line(root / CHOICE_FILE).replace("table 2", root.name), highlight=False)
    console.print("tables: " + ", ".join(str(t) for t in tables))
    console.print("figures and reports: " + ", ".join(str(w) for w in written))


def _describe_sweep(grid: Grid, out: Path) -> None:
    """What a sweep will run, before it starts: its cells, runs, updates and selection protocol."""
    rollouts = "" if grid.experiment.startswith("table2") else f", {grid.episodes} episodes per environment"
    console.print(
        f"{grid.experiment}: {len(grid.cells())} cells x {grid.runs} runs, {grid.steps} updates{rollouts}; "
        f"results under {out}"
    )
    if grid.selection is not None:
        selection = grid.selection
        console.print(
            f"model selection {selection.rule}: {selection.n_configs} configs per method, "
            f"{selection.holdout:.0%} of each training environment's trajectories held out"
            + (", test-env oracle reported (every config rolled out)" if selection.oracle else "")
        )


def _describe_pending(grid: Grid, out: Path, retry_failed: bool, plan: bool) -> None:
    """What is already in the sweep's tables and what the rest may take (each cell, with ``plan``)."""
    from icil.experiments.runner import saved_configs, saved_training, sweep_plan

    pending = sweep_plan(grid, out, retry_failed)
    if plan:
        for cell, seconds in pending:
            about = "no recorded time" if seconds is None else f"about {seconds / 60:.0f} min"
            saved = saved_configs(out, cell) if cell.selection is not None else 0
            if saved:
                about += f"; {saved} of {cell.selection.n_configs} configs kept from a stopped sweep"
            training = saved_training(out, cell)
            if training is not None:
                where, phase, step = training
                where = "" if where == "." else f" of {where}"
                about += f"; the training{where} resumes from update {step} of phase {phase + 1}"
            console.print(f"  to run: {cell.label()} ({about})", highlight=False)
    known = [seconds for _, seconds in pending if seconds is not None]
    line = f"{len(grid.cells()) - len(pending)} of {len(grid.cells())} cells already in the tables, {len(pending)} to run"
    if known:
        line += (
            f"; about {sum(known) / 3600:.1f} h of cell time for {len(known)} of them (per cell, the"
            " median time of its method's cells in its table, on the machines that ran them)"
        )
    console.print(line, highlight=False)


@app.command()
def report(directory: Annotated[Path, typer.Argument(help="a folder holding results.csv files")]) -> None:
    """Redraw the figures and report.md of every results.csv under DIRECTORY."""
    from icil.experiments.figures import report_directory

    if not directory.is_dir():
        raise IcilError(f"{directory}: not a directory (give the folder that holds results.csv files)")

    for path in report_directory(directory):
        console.print(f"wrote {path}")


@app.command()
def diagnose(
    suite: Annotated[
        str | None, typer.Option(help="comma-separated control suites (default: all three)")
    ] = None,
    methods: Annotated[str | None, typer.Option(help="comma-separated: bc, edm, icil, icil-official")] = None,
    n_traj: Annotated[int, typer.Option(help="trajectories per training environment")] = 10,
    runs: int = 10,
    steps: Annotated[int, typer.Option(help="updates per method")] = 10_000,
    episodes: Annotated[int, typer.Option(help="episodes per evaluation environment")] = 100,
    out: Annotated[Path, typer.Option(help="output directory (resumable)")] = Path("results/diagnosis"),
    wait: Annotated[bool, typer.Option(help="wait for another run writing into OUT")] = False,
) -> None:
    """The decomposition report: BC, EDM, ICIL and official-code ICIL with and without the identifier,
    with the paper's and the official test factors; says per suite whether methods can be told apart."""
    from icil.experiments.diagnosis import METHODS, SUITES, DiagnosisSettings, run_diagnosis
    from icil.progress import sweep_progress

    for value, flag in ((n_traj, "--n-traj"), (runs, "--runs"), (steps, "--steps"), (episodes, "--episodes")):
        check_at_least(value, flag)
    check_runs(runs, "--runs")
    settings = DiagnosisSettings(n_traj=n_traj, runs=runs, steps=steps, episodes=episodes)
    with sweep_progress("diagnosis", console) as on_cell:
        run_diagnosis(
            out,
            suites=_str_list(suite) or SUITES,
            methods=_str_list(methods) or tuple(METHODS),
            settings=settings,
            on_cell=on_cell,
            wait=wait,
        )
    for name in ("report.md", "damage.csv", "decomposition.png"):
        console.print(f"wrote {out / name}")


# --------------------------------------------------------------------------- demo


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="output directory")] = Path("runs/demo"),
    n_traj: int = 10,
    seeds: int = 3,
    episodes: int = 300,
    steps: Annotated[int | None, typer.Option(help="updates per method (default 10k)")] = None,
) -> None:
    """BC and ICIL on CartPole: 10 trajectories per training environment, 3 runs."""
    from icil.demo import run_demo

    check_runs(seeds, "--seeds")
    run_demo(out, n_traj=n_traj, seeds=seeds, episodes=episodes, steps=steps, console=console)


def _exit_on_sigterm(signum: int, frame: object) -> None:
    """SIGTERM ends icil as an exception would, so that a sweep's clean-up (its worker processes,
    its lock) runs; the default action would end the process without it."""
    err_console.print("terminated")
    raise SystemExit(128 + signum)


def main() -> None:
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        app()
    except (IcilError, OSError) as error:  # OSError: a file system refusal (permissions, disk full)
        _say_error(user_message(error))
        sys.exit(2)
    except KeyboardInterrupt:
        err_console.print("interrupted")
        sys.exit(130)
    except Exception as error:  # what icil did not foresee: one line too, the traceback in a log
        _say_error(f"{user_message(error)} (unexpected: {_log_traceback(error)})")
        sys.exit(1)


def _say_error(message: str) -> None:
    """The one way an error reaches the user: one line, no traceback (``user_message``)."""
    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)


def _log_traceback(error: Exception) -> str:
    """Where the full traceback of ``error`` was written, said for the error line."""
    path = crash_log_path()
    try:
        write_log(path, " ".join(sys.argv), traceback_text(error))
    except OSError as failure:
        return f"the traceback could not be written to {path} ({failure.strerror})"
    return f"the full traceback is in {path}"


if __name__ == "__main__":
    main()
