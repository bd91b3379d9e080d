"""The environments the suites are made of, and stepping many of them at once (``rollout``, ``pool``)."""
