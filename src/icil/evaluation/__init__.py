"""Rolling policies out in the suites' environments and scoring them: control returns and action
match (``control``), frames (``frames``), and the clinical metrics (``metrics``).
"""
