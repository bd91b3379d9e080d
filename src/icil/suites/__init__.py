"""The benchmark suites and their demonstrations: control (``control``: CartPole, Acrobot and
LunarLander with spurious copies), pixels (``pixels``: BeamRider on rotated frames), clinical
(``clinical``: ICU hospitals); collecting demonstrations (``collect``, ``collect_frames``) and the
gymnasium ids (``registration``).
"""
