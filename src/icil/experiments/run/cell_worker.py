"""A sweep's worker process: runs the cells its parent sends, one at a time (``run_grid(jobs=N)``).
Each message is ``(cell, saved)``, the arguments of ``run_cell``."""

from icil.experiments.run.runner import run_cell
from icil.runtime.workers import serve

if __name__ == "__main__":
    serve(lambda job: run_cell(*job))
