"""The CPU backend: one XLA CPU device per core, and a worker's share of the CPUs.

XLA runs icil's small matmuls on one thread, so with one device one core works and the others
wait; with one device per core the engine trains a group of runs on every core at once. The
numbers icil computes do not depend on the device count (tests/test_parallel.py), so this only
decides how fast a fit runs.

Nothing is set at import. ``use_all_cores`` is called by the command line (its main callback), by
the API's functions, by icil's worker processes as they start and by the test suite, before JAX
initialises its backend; a Python program that drives the engine directly calls it first too.
"""

from __future__ import annotations

import os
import re

from icil.errors import IcilError

DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"


def available_cores() -> int:
    """The cores this process may use: ``ICIL_CORES`` if set, else the CPUs it is allowed to run on."""
    value = os.environ.get("ICIL_CORES")
    if value is None:
        return len(os.sched_getaffinity(0))
    if not value.isdigit() or int(value) < 1:
        raise IcilError(f"ICIL_CORES must be a positive integer, got {value!r}")
    return int(value)


def cpu_shares(jobs: int) -> list[list[int]]:
    """The CPUs each of ``jobs`` workers is pinned to: this process's CPUs dealt out in equal,
    disjoint blocks (when there are fewer CPUs than jobs, the workers share them in turn).

    Pinned, two cells on two cores train faster than when the scheduler moves their threads
    between the cores, with the same numbers (10-run CartPole cells on this project's 2-core
    machine: EDM 19% faster, ICIL 9%).
    """
    cpus = sorted(os.sched_getaffinity(0))
    share = max(1, len(cpus) // jobs)
    return [cpus[(i * share) % len(cpus) :][:share] for i in range(jobs)]


def pin_to_cpus() -> None:
    """Pin this process to ``ICIL_CPUS`` (comma-separated CPU ids) if set: a worker's share.

    Called by ``icil.runtime.backend.use_all_cores`` before any thread starts, so that every thread
    inherits it.
    """
    value = os.environ.get("ICIL_CPUS")
    if not value:
        return
    try:
        cpus = {int(cpu) for cpu in value.split(",")}
        os.sched_setaffinity(0, cpus)
    except (ValueError, OSError) as error:
        raise IcilError(
            f"ICIL_CPUS must list CPU ids this process may use, got {value!r} ({error})"
        ) from None


def use_all_cores() -> None:
    """Ask XLA for one CPU device per core this process may use, and pin a worker to its CPUs.

    ``ICIL_CORES`` sets the count (icil's own worker processes get their share this way); without
    it, a device count already in ``XLA_FLAGS`` wins. ``ICIL_CPUS`` pins the process to those CPUs
    (a worker's share). Takes effect only if JAX has not initialised its backend yet: after that it
    changes nothing, and a fit runs on the devices JAX already has.
    """
    pin_to_cpus()
    flags = os.environ.get("XLA_FLAGS", "")
    if "ICIL_CORES" not in os.environ and DEVICE_COUNT_FLAG in flags:
        return
    count = available_cores()
    flags = re.sub(rf"{DEVICE_COUNT_FLAG}=\S*", "", flags).strip()
    os.environ["XLA_FLAGS"] = f"{flags} {DEVICE_COUNT_FLAG}={count}".strip()
