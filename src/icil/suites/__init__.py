"""The benchmark suites behind one interface (``suite``: ``Suite``, ``make_suite``,
``suite_from_json``): control (``control``: CartPole, Acrobot and LunarLander with spurious copies),
pixels (``pixels``: BeamRider on rotated frames), clinical (``clinical``: ICU hospitals); a control
dataset's manifest (``collect``), recording games (``collect_frames``) and the gymnasium ids
(``registration``).
"""
