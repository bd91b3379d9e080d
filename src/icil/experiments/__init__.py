"""The paper's experiments as grids: what a grid is (``spec``: cells, grid files, checks, selection
spaces, pre-registered rules), running one (``run``: the resumable runner, sweeps, the suites as a
cell sees them, model selection, calibrations), the tables it fills (``results``: columns, schema,
migration) and the reports drawn from them (``report``: figures, curves, rliable statistics).
The grid files are ``configs/*.toml``.
"""
