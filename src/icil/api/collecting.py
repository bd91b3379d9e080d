"""``icil.collect``: the shipped expert's demonstrations in a suite's training environments."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from icil.api.arguments import check_at_least, check_new_directory, check_seed
from icil.api.console import status
from icil.errors import IcilError
from icil.runtime.backend import use_all_cores

if TYPE_CHECKING:
    from collections.abc import Mapping

    from rich.console import Console

    from icil.data.frames import FrameTransitions
    from icil.data.store import Dataset
    from icil.suites.pixels import PixelSuite
    from icil.suites.suite import Suite

IN_MEMORY = Path("<memory>")
"""``Dataset.path`` of demonstrations collected without ``out`` (as ``Transitions.source``)."""


def collect(
    suite: str | Suite,
    n_traj: int,
    seed: int = 0,
    *,
    out: str | Path | None = None,
    console: Console | None = None,
    **suite_options: Any,
) -> Dataset:
    """Record the shipped expert's demonstrations in every training environment of a suite.

    Args:
        suite: A suite name (``"cartpole"``, ``"acrobot"``, ``"lunarlander"``; ``"beamrider"``
            for pixels, with the ``atari`` extra) or a suite object (``icil.suites.control.get_suite``,
            ``icil.suites.pixels.PixelSuite``).
        n_traj: Trajectories (games) per training environment.
        seed: The seed of the episodes and the observation noise; the same seed gives the same data.
        out: A new (or empty) directory to save the dataset in, as ``icil collect --out`` does.
        console: Where a status line shows while the expert plays (default: nothing shown).
        **suite_options: With a control suite's name, the options of ``icil.suites.control.get_suite``
            (``n_spurious``, ``include_id``, ``stride``, ``protocol``, ...).

    Returns:
        The dataset: its transitions (``Transitions``, or ``FrameTransitions`` for a pixel suite),
        its manifest (the suite, expert, seed and versions; with ``out``, the saved
        ``manifest.json``) and its path (``out``, or ``<memory>``).
    """
    use_all_cores()
    from icil.data.frames import save_frame_dataset
    from icil.data.json_files import read_json_object
    from icil.data.manifest import MANIFEST
    from icil.data.store import Dataset, save_dataset
    from icil.io import staged_output
    from icil.suites.collect import collect_dataset

    if out is not None:
        out = Path(out)
        check_new_directory(out)
    check_seed(seed)
    check_at_least(n_traj, "--n-traj")
    chosen = _collection_suite(suite, suite_options)
    if chosen.family == "pixels":
        transitions, manifest = _record_games(chosen, n_traj, seed, console)
        save = save_frame_dataset
    else:
        text = f"collecting {n_traj} trajectories per training environment of {chosen.name}"
        with status(console, text):
            transitions, manifest = collect_dataset(chosen, n_traj, seed)
        save = save_dataset
    if out is None:
        return Dataset(transitions, manifest, IN_MEMORY)
    # written beside OUT and moved into place once complete: a failed collect leaves OUT as it was
    with staged_output(out) as staging:
        save(staging, transitions, manifest)
    saved = read_json_object(out / MANIFEST, f"is {out} a dataset made by 'icil collect'?")
    return Dataset(transitions, saved, out)


def _collection_suite(suite: str | Suite, options: Mapping[str, Any]) -> Suite:
    """The suite object of ``suite``; options only go with a suite's name."""
    from icil.suites.suite import make_suite, suite_family

    if not isinstance(suite, str) and options:
        raise IcilError(f"suite options ({', '.join(options)}) go with a suite name, not a suite object")
    name = suite if isinstance(suite, str) else suite.name
    if suite_family(name) == "clinical":
        raise IcilError(
            f"suite {name} has no expert to record: its cohorts come from "
            f"icil.suites.suite.make_suite('{name}').cohorts(seed), and its grids from icil reproduce table2"
        )
    return make_suite(suite, **options) if isinstance(suite, str) else suite


def _record_games(
    suite: PixelSuite, n_traj: int, seed: int, console: Console | None
) -> tuple[FrameTransitions, dict[str, Any]]:
    """Expert games through the suite's turned training cameras, cut at the suite's ``max_steps``
    as a grid's games are, with their manifest."""
    import importlib.metadata

    from icil.experts.atari import load_atari_expert
    from icil.suites.collect import package_versions
    from icil.suites.collect_frames import collect_frame_demonstrations

    expert = load_atari_expert(suite.name)
    with status(console, f"recording {n_traj} expert games per training camera of {suite.name}"):
        demos = collect_frame_demonstrations(
            expert.act,
            suite.game_settings(expert.settings),
            suite.train_cameras,
            n_traj,
            seed,
            suite.n_actions,
        )
    manifest = {
        "suite": suite.to_json(),
        "seed": seed,
        "n_traj": n_traj,
        "expert": {k: expert.metadata.get(k) for k in ("algo", "env_steps", "training_score_mean100")},
        "versions": {**package_versions(), "ale-py": importlib.metadata.version("ale-py")},
    }
    return demos, manifest
