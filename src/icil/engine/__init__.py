"""Training any method: ``fit`` (``training``: groups of runs vmapped over each device, chunks of
scanned updates, checkpoints), batching, the programs it compiles (ahead, on background threads) and the
progress bars of a fit (``progress``).
"""
