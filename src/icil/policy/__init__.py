"""Trained policies: saving, loading and checking them (``trained``), predicting and exporting
(``predict``).
"""
