"""The ``icil`` command: typer options over ``icil.api``, nothing else.

The app is assembled here, its commands in help order, from one module per command group:
``experts`` (``experts.py``), ``collect`` and ``export`` (``datasets.py``), ``train``, ``evaluate``,
``predict`` and ``export-policy`` (``policies.py``), ``reproduce``, ``report`` and ``diagnose``
(``experiments.py``), ``results migrate`` (``results.py``), ``demo`` (``demo.py``). ``main`` is
the console script: an error is one line.
"""

from __future__ import annotations

import signal
import sys
from typing import Annotated

import typer
from rich.markup import escape

from icil.cli import datasets, demo, experiments, experts, policies, results
from icil.cli.console import console, err_console
from icil.errors import IcilError, crash_log_path, traceback_text, user_message, write_log

app = typer.Typer(
    help="Invariant Causal Imitation Learning: learn from several environments, act well in a new one.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
experts_app = typer.Typer(help="Train, export and evaluate the expert policies.", no_args_is_help=True)
app.add_typer(experts_app, name="experts")
results_app = typer.Typer(help="Keep results folders readable by this icil.", no_args_is_help=True)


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
    compile_cache: Annotated[
        bool,
        typer.Option(help="keep compiled programs for the next run in ICIL_CACHE_DIR (~/.cache/icil/jax)"),
    ] = True,
) -> None:
    """Invariant Causal Imitation Learning: learn from several environments, act well in a new one."""
    from icil.runtime.backend import use_all_cores
    from icil.runtime.compile_cache import disable_compilation_cache, enable_compilation_cache

    use_all_cores()

    if compile_cache:
        enable_compilation_cache()
    else:
        disable_compilation_cache()


experts_app.command("train")(experts.experts_train)
experts_app.command("evaluate")(experts.experts_evaluate)
app.command()(datasets.collect)
app.command()(datasets.export)
app.command()(policies.train)
app.command()(policies.evaluate)
app.command()(policies.predict)
app.command("export-policy")(policies.export_policy_command)
app.command()(experiments.reproduce)
app.command()(experiments.report)
app.command()(experiments.diagnose)
app.add_typer(results_app, name="results")
results_app.command("migrate")(results.migrate)
app.command()(demo.demo)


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
