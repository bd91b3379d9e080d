"""What a process of icil sets up before it computes: one XLA CPU device per core and the CPU
pinning of a worker (``backend``, applied by an explicit call: the CLI's, the API's, a worker's),
the persistent compilation cache (``compile_cache``) and icil's worker processes (``workers``).
Nothing here loads JAX at import.
"""
