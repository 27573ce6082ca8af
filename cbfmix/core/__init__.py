"""The pure core: barriers, QP rows, solvers and the human-in-the-loop mixer.

Imports numpy, scipy and piqp only: no Zenoh, no Rerun, no clock, no files.
"""
