"""``icil.train``: a method trained on demonstrations, every seed's run in one compiled program,
checkpointed so that a stopped training resumes."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from icil.api.arguments import check_run_seeds
from icil.api.console import quiet
from icil.errors import IcilError
from icil.runtime.backend import use_all_cores

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping, Sequence

    from rich.console import Console

    from icil.data.frames import FrameTransitions
    from icil.data.store import Dataset
    from icil.data.transitions import Transitions
    from icil.engine.checkpoint import Resumed
    from icil.engine.training import FitResult
    from icil.methods.method import Method
    from icil.policy.trained import Policy

TRAINING_CHECKPOINT = "training"
"""In ``train``'s ``out`` while it trains: the checkpoint a stopped training resumes from."""


def train(
    data: Dataset | Transitions | FrameTransitions | str | Path,
    method: str,
    seeds: int | Sequence[int] = 0,
    config: Mapping[str, Any] | None = None,
    *,
    out: str | Path | None = None,
    holdout: float | None = None,
    tensorboard: str | Path | None = None,
    console: Console | None = None,
) -> Policy:
    """Train a method on demonstrations, every seed's run in one compiled program.

    Args:
        data: A dataset (``collect``'s, or ``icil.data.store.load_dataset``'s), plain transitions, or
            the path of a dataset directory made by ``icil collect``.
        method: A method of ``icil.methods.METHODS`` (``"bc"``, ``"icil"``, ``"edm"``, ...).
        seeds: One seed, or the seeds of runs trained together on the same data.
        config: Changes to the method's default config (``{"steps": 2000, "learning_rate": 3e-4}``).
        out: A new policy directory: the policy (``policy.json``, ``params.msgpack``) and its
            training curves (``history.csv``) are saved there as ``icil train --out`` saves them,
            and the training is checkpointed in ``out/training`` every 10 minutes, so the same
            call after a stop resumes it.
        holdout: Hold out this fraction of each environment's trajectories (the same ones for every
            run) and score the policy on them after every chunk of updates.
        tensorboard: Also log the curves for TensorBoard in this folder (the ``tensorboard`` extra).
        console: Where the progress of each phase shows (default: nothing shown).

    Returns:
        The policy of every run, with its provenance in ``info`` (data, suite, seconds, holdout).
    """
    use_all_cores()
    from icil.experiments.report.curves import split_for_training
    from icil.methods import build_method, get_method
    from icil.methods.method import DataSpec
    from icil.policy.trained import from_fit

    out = None if out is None else Path(out)
    tensorboard = None if tensorboard is None else Path(tensorboard)
    _check_train_outputs(out, tensorboard)
    run_seeds = check_run_seeds(seeds)
    overrides = dict(config or {})
    get_method(method).Config.from_dict(overrides)  # a bad method or config fails before loading data
    dataset = _training_data(data)
    transitions, split = split_for_training(dataset.transitions, holdout)
    learner = build_method(method, DataSpec.of(transitions), overrides)
    result = _fit(learner, transitions, run_seeds, split, out, tensorboard, console)
    info: dict[str, Any] = {
        "data": str(dataset.path),
        "suite": dataset.manifest.get("suite"),
        "table": dataset.manifest.get("table"),
        "seconds": result.seconds,
    }
    if split is not None:
        info["holdout"] = {"fraction": holdout, "heldout_transitions_per_env": split[1].env_counts().tolist()}
    policy = from_fit(learner, result.state, tuple(run_seeds), info)
    policy.check_finite(f"{out}: nothing saved" if out is not None else "the trained policy")
    if out is not None:
        _save_training(policy, result.history, out)
    return policy


def check_training_output(out: Path, tensorboard: Path | None = None) -> None:
    """Refuse, before any work, a ``train`` output that cannot be written or holds anything but a
    stopped training's checkpoint (and the ``tensorboard`` folder, when it is inside): a policy
    is not mixed into other files."""
    from icil.io import check_output_directory
    from icil.policy.trained import CONFIG_FILE

    check_output_directory(out)
    if tensorboard is not None:
        check_output_directory(tensorboard, "--tensorboard")
    if (out / CONFIG_FILE).exists():
        raise IcilError(f"{out}: a policy is already saved there; choose another --out")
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


def _check_train_outputs(out: Path | None, tensorboard: Path | None) -> None:
    if out is not None:
        check_training_output(out, tensorboard)
    elif tensorboard is not None:
        from icil.io import check_output_directory

        check_output_directory(tensorboard, "--tensorboard")


def _fit(
    learner: Method,
    transitions: Transitions | FrameTransitions,
    seeds: list[int],
    split: tuple[Any, Any] | None,
    out: Path | None,
    tensorboard: Path | None,
    console: Console | None,
) -> FitResult:
    """Every run on ``transitions``, its curves scored on ``split`` and logged to ``tensorboard``
    where given, checkpointed in ``out/training`` where ``out`` is given."""
    from icil.engine.checkpoint import TrainingCheckpoint
    from icil.engine.progress import fit_with_progress
    from icil.experiments.report.curves import CurveRecorder

    console = quiet() if console is None else console
    checkpoint = None
    if out is not None:
        checkpoint = TrainingCheckpoint(
            out / TRAINING_CHECKPOINT, on_resume=_say_resumed(console, learner, out)
        )
    with CurveRecorder(learner, seeds, split, tensorboard) as recorder:
        return fit_with_progress(
            learner, [transitions], seeds, console, recorder.on_state, recorder.on_history, checkpoint
        )


def _training_data(data: Dataset | Transitions | FrameTransitions | str | Path) -> Dataset:
    """``data`` as a dataset: a directory loaded (either kind); transitions with an empty manifest,
    their source as path."""
    from icil.data.frames import FrameTransitions, load_any_dataset
    from icil.data.store import Dataset
    from icil.data.transitions import Transitions

    if isinstance(data, str | Path):
        return load_any_dataset(Path(data))
    if isinstance(data, Dataset):
        return data
    if isinstance(data, Transitions | FrameTransitions):
        return Dataset(data, {}, Path(data.source))
    raise IcilError(f"data must be a dataset, transitions or a dataset directory, got {type(data).__name__}")


def _save_training(policy: Policy, history: list[dict[str, Any]], out: Path) -> None:
    """The policy and its curves, written beside ``out`` and moved in once complete, policy.json
    last: ``out`` never holds half a policy; then the training's checkpoint is removed."""
    from icil.engine.checkpoint import TrainingCheckpoint
    from icil.experiments.report.curves import write_history
    from icil.io import staged_output
    from icil.policy.trained import CONFIG_FILE

    with staged_output(out, merge=True, last=CONFIG_FILE) as staging:
        policy.save(staging)
        write_history(staging, history, policy.seeds)
    TrainingCheckpoint(out / TRAINING_CHECKPOINT).remove()  # the training it resumed is done


def _say_resumed(console: Console, learner: Method, out: Path) -> Callable[[Resumed], None]:
    def say(resumed: Resumed) -> None:
        phase = learner.phases()[resumed.phase_index].name
        console.print(
            f"resuming the stopped training in {out / TRAINING_CHECKPOINT}: "
            f"phase '{phase}' from update {resumed.steps_done}"
        )

    return say
