"""Demonstrations: ``Transitions`` (vector observations) and ``FrameTransitions`` (frame-indexed
observations), the dataset store and its manifest, and clinical tables (``tabular``). It imports
no other part of icil but ``errors`` and ``io``.
"""
