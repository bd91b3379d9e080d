"""The gymnasium environments of a Minari export: a control suite's ``env_spec`` and
``eval_env_spec`` with the kwargs that rebuild the run's environments, or why a dataset records
none; and, reading back, the suite, environment and run of an ``env_spec`` of icil's environments."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

from icil.data.frames import FrameTransitions
from icil.data.store import Dataset
from icil.errors import IcilError
from icil.minari_io.store import FILLED, manifest_entry
from icil.suites.clinical import SUITE_NAME as CLINICAL_SUITE
from icil.suites.control import ControlSuite, get_suite, suite_from_json
from icil.suites.registration import ENV_IDS, register_envs


@dataclass(frozen=True)
class GymEnvironments:
    """The gymnasium environments of one export: a control suite's, or why there are none."""

    suite: ControlSuite | None
    run_seed: int
    reason: str | None
    """Why the datasets record no gymnasium environment (None: they do)."""

    @classmethod
    def of(cls, dataset: Dataset, run_seed: int) -> GymEnvironments:
        manifest, transitions = dataset.manifest, dataset.transitions
        stored = manifest.get("suite")
        name = manifest_entry(stored, "name")
        if isinstance(transitions, FrameTransitions):
            return cls(None, run_seed, _NO_ENVIRONMENT["frames"].format(suite=name or "of frames"))
        if isinstance(name, str) and name in ENV_IDS:
            try:
                suite = suite_from_json(dict(stored))
            except IcilError as error:
                raise IcilError(f"{dataset.path}: the manifest's suite: {error}") from None
            if (suite.obs_dim, suite.n_actions) != (transitions.obs_dim, transitions.n_actions):
                raise IcilError(
                    f"{dataset.path}: the manifest's suite {name} sees {suite.obs_dim} observation dimensions "
                    f"and {suite.n_actions} actions, the dataset holds {transitions.obs_dim} and "
                    f"{transitions.n_actions}; the manifest does not describe these arrays"
                )
            unknown = [env for env in transitions.env_names if env not in suite.env_names]
            if unknown:
                reason = (
                    f"environment(s) {', '.join(unknown)} are not suite {name}'s "
                    f"({', '.join(suite.env_names)})"
                )
                return cls(None, run_seed, reason)
            return cls(suite, run_seed, None)
        if name == CLINICAL_SUITE:
            return cls(None, run_seed, _NO_ENVIRONMENT["clinical"])
        if isinstance(manifest.get("table"), dict):
            return cls(None, run_seed, _NO_ENVIRONMENT["table"].format(source=manifest.get("source")))
        if name is not None:
            return cls(None, run_seed, f"suite {name!r} is none of icil's gymnasium environments")
        return cls(None, run_seed, "the dataset's manifest names no suite to build its environments from")

    def kwargs(self, env: str) -> dict[str, Any]:
        """``gymnasium.make(ENV_IDS[suite], **kwargs)`` is environment ``env`` of the run."""
        assert self.suite is not None
        options = {key: value for key, value in self.suite.to_json().items() if key != "name"}
        return {"suite": self.suite.name, **options, "env": env, "run_seed": self.run_seed}

    def specs(self, env: str) -> tuple[Any, Any]:
        """The ``EnvSpec`` of environment ``env`` and of the run's test environment (None, None: none)."""
        if self.suite is None:
            return None, None
        import gymnasium as gym

        register_envs()
        registered = gym.spec(ENV_IDS[self.suite.name])
        return (
            replace(registered, kwargs=self.kwargs(env)),
            replace(registered, kwargs=self.kwargs("test")),
        )

    def metadata(self, env: str) -> dict[str, Any] | None:
        """The environments, under the ``icil`` key's ``gymnasium``."""
        if self.suite is None:
            return None
        from icil.evaluation.control import evaluation_seeds

        return {
            "id": ENV_IDS[self.suite.name],
            "env": env,
            "eval_env": "test",
            "run_seed": self.run_seed,
            "envs": {name: self.kwargs(name) for name in self.suite.env_names},
            "first_evaluation_seed": evaluation_seeds(self.run_seed, 1)[0],
        }

    def note(self, filled: Sequence[str]) -> str:
        """The one console line: the environments recorded, or why none (and what was filled in)."""
        if self.suite is None:
            line = f"no gymnasium environment recorded (env_spec is None): {self.reason}"
        else:
            line = (
                f"each records its environment ({ENV_IDS[self.suite.name]}) and run {self.run_seed}'s "
                "test environment: recover_environment(eval_env=True) after 'import icil'"
            )
        if filled:
            line += f"; {' and '.join(filled)} are not in the source ({'; '.join(FILLED[f] for f in filled)})"
        return line


_NO_ENVIRONMENT = {
    "frames": (
        "suite {suite} (frames through a turned camera) has no gymnasium environment: icil plays it "
        "in its own Atari emulators (icil.envs.rotated); score a policy with 'icil evaluate'"
    ),
    "clinical": (
        f"suite {CLINICAL_SUITE} has no gymnasium environment: its hospitals are icil's simulation of "
        "ICU-Sepsis stays (icil.suites.clinical), with the spurious features of the clinicians' actions"
    ),
    "table": "a table of logged stays ({source}) has no gymnasium environment",
}


def from_env_spec(spec: Any) -> dict[str, Any]:
    """The suite, environment and run of an ``env_spec`` of icil's environments ({} for any other)."""
    if spec is None or spec.id not in ENV_IDS.values() or not isinstance(spec.kwargs, dict):
        return {}
    options = dict(spec.kwargs)
    name, env = options.pop("suite", None), options.pop("env", "train0")
    run_seed = options.pop("run_seed", 0)
    options.pop("render_mode", None)
    try:
        suite = get_suite(name, **options)
        environment = suite.env(env, run_seed).to_json()
    except (IcilError, TypeError, ValueError):
        return {}
    return {
        "env_name": env,
        "gym_id": suite.gym_id,
        "suite": suite.to_json(),
        "environment": environment,
        "run_seed": run_seed,
    }
