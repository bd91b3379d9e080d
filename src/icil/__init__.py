"""icil: generalizable strictly-batch imitation learning (Invariant Causal Imitation Learning)."""

import os

# icil's numpy work is on small matrices (experts acting during rollouts); OpenBLAS threads there
# only fight JAX's threads for the cores and made evaluation 2-10x slower. Set before numpy loads;
# an explicit OPENBLAS_NUM_THREADS wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
