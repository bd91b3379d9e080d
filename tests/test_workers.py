"""Worker processes end with the process that started them, however it ends."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from grids import tiny_grid_toml

PARENT = """
import sys, time
from icil.runtime.workers import WorkerProcess
worker = WorkerProcess("busy_worker")
worker.send("work")  # the worker is now busy for ten minutes
print(worker.process.pid, flush=True)
time.sleep(600)
"""

BUSY_WORKER = """
import time
from icil.runtime.workers import serve
serve(lambda message: time.sleep(600))
"""


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie has ended; only its parent's wait is missing
    status = Path(f"/proc/{pid}/status")
    return not (status.exists() and "\nState:\tZ" in status.read_text())


def wait_until_gone(pids: list[int], seconds: float) -> list[int]:
    deadline = time.time() + seconds
    while time.time() < deadline and any(alive(p) for p in pids):
        time.sleep(0.2)
    return [p for p in pids if alive(p)]


def test_a_busy_worker_ends_when_its_parent_is_killed(tmp_path):
    (tmp_path / "busy_worker.py").write_text(BUSY_WORKER)
    environment = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT], env=environment, stdout=subprocess.PIPE, text=True
    )
    worker_pid = int(parent.stdout.readline())
    assert alive(worker_pid)
    parent.send_signal(signal.SIGKILL)  # no clean-up runs in the parent
    parent.wait()
    assert wait_until_gone([worker_pid], 10) == []


TRAINING_WORKER = """
from pathlib import Path
from icil.methods import build_method
from icil.engine.training import fit
from icil.methods.method import DataSpec
from icil.engine.checkpoint import TrainingCheckpoint
from icil.suites.control import get_suite
from icil.runtime.workers import serve

def train(folder):
    data = get_suite("cartpole").demonstrations(n_traj=1, seed=0)
    bc = build_method("bc", DataSpec.of(data), {"steps": 10**8})
    chunks = Path(folder) / "chunks"
    fit(bc, [data], [0], chunk_steps=50, checkpoint=TrainingCheckpoint(Path(folder) / "training", every_s=3600),
        on_chunk=lambda phase, done, total, metrics: chunks.write_text(str(done)))

serve(train)
"""


def test_an_interrupted_worker_keeps_its_training_to_the_last_finished_chunk(tmp_path, monkeypatch):
    from icil.engine.checkpoint import PROGRESS_FILE
    from icil.runtime.workers import WorkerProcess

    (tmp_path / "training_worker.py").write_text(TRAINING_WORKER)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), *sys.path]))
    worker = WorkerProcess("training_worker")
    chunks = tmp_path / "chunks"
    try:
        worker.send(str(tmp_path))
        deadline = time.time() + 120
        while not (chunks.exists() and chunks.read_text() and int(chunks.read_text()) >= 100):
            assert time.time() < deadline and worker.process.poll() is None, "the worker never trained"
            time.sleep(0.2)
        seen = int(chunks.read_text())
        started = time.time()
        worker.interrupt()
    finally:
        worker.process.kill()
    # it ended itself (not killed at the end of the grace), having saved though its clock was not due
    assert worker.process.returncode == 128 + signal.SIGTERM and time.time() - started < 20
    progress = json.loads((tmp_path / "training" / PROGRESS_FILE).read_text())
    assert (
        progress["phase_index"] == 0 and progress["steps_done"] >= seen and progress["steps_done"] % 50 == 0
    )
    assert progress["history"][-1]["step"] == progress["steps_done"]


def children_of(pid: int) -> list[int]:
    tasks = Path(f"/proc/{pid}/task")
    found = []
    for task in tasks.iterdir():
        children = task / "children"
        if children.exists():
            found += [int(p) for p in children.read_text().split()]
    return found


def test_sigterm_to_a_sweep_ends_its_cell_workers(tmp_path):
    grid_file = tmp_path / "tiny.toml"
    # cells long enough that the workers are busy when the signal comes
    grid_file.write_text(
        tiny_grid_toml(n_traj=[1, 2], runs=2, episodes=3, eval_envs=["test"], steps=1_000_000)
    )
    command = [sys.executable, "-m", "icil.cli", "reproduce", "figure3", "--grid-file", str(grid_file)]
    sweep = subprocess.Popen(
        [*command, "--out", str(tmp_path / "out"), "--jobs", "2"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    workers: list[int] = []
    while len(workers) < 2 and time.time() < deadline:
        time.sleep(0.5)
        workers = children_of(sweep.pid)
    assert len(workers) == 2, "the sweep never started its two workers"
    time.sleep(3)  # the workers are inside their first cell
    sweep.send_signal(signal.SIGTERM)
    _, error = sweep.communicate(timeout=60)
    assert sweep.returncode == 128 + signal.SIGTERM and "terminated" in error
    assert wait_until_gone(workers, 5) == [], error


AFFINITY_WORKER = """
import os
from icil.runtime.workers import serve
serve(lambda message: sorted(os.sched_getaffinity(0)))
"""


def test_workers_are_dealt_disjoint_cpus_and_pinned_to_them(tmp_path, monkeypatch):
    from icil.runtime.backend import cpu_shares
    from icil.runtime.workers import WorkerProcess

    cpus = sorted(os.sched_getaffinity(0))
    shares = cpu_shares(len(cpus))
    assert sorted(cpu for share in shares for cpu in share) == cpus  # disjoint, and every CPU used
    assert cpu_shares(1) == [cpus]
    assert [len(share) for share in cpu_shares(2 * len(cpus))] == [1] * (2 * len(cpus))

    (tmp_path / "affinity_worker.py").write_text(AFFINITY_WORKER)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), *sys.path]))
    for share in shares:
        worker = WorkerProcess("affinity_worker", {"ICIL_CPUS": ",".join(map(str, share))})
        try:
            worker.send("cpus?")
            assert worker.recv() == share
        finally:
            worker.stop()


def test_a_bad_cpu_list_is_refused_by_name():
    environment = {**os.environ, "ICIL_CPUS": "0,x"}
    result = subprocess.run(
        [sys.executable, "-c", USE_ALL_CORES], env=environment, capture_output=True, text=True
    )
    assert result.returncode != 0 and "ICIL_CPUS must list CPU ids" in result.stderr


USE_ALL_CORES = "from icil.runtime.backend import use_all_cores; use_all_cores()"
REPORT = "import json, os, jax; print(json.dumps([os.environ.get('XLA_FLAGS'), sorted(os.sched_getaffinity(0)), jax.device_count()]))"


def test_importing_icil_sets_no_xla_flag_and_pins_nothing_and_use_all_cores_does_both():
    environment = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    environment.update(ICIL_CPUS="0", ICIL_CORES="2")

    def report(code: str) -> list:
        done = subprocess.run([sys.executable, "-c", code], env=environment, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        return json.loads(done.stdout.splitlines()[-1])

    assert report(f"import icil; {REPORT}") == [None, sorted(os.sched_getaffinity(0)), 1]
    flags, cpus, devices = report(f"import icil; {USE_ALL_CORES}; {REPORT}")
    assert (flags, cpus, devices) == ("--xla_force_host_platform_device_count=2", [0], 2)
