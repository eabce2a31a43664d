"""Offline tools on top of the planner and the daemon: the course report and its plots
(:mod:`~layla_tools.report`, :mod:`~layla_tools.report_plots`), the 3D viewer
(:mod:`~layla_tools.viewer` with its scene and timeline), and the local cell harness the demo,
the tests and the benchmarks run (:mod:`~layla_tools.localcell`). None of it runs in the daemon
process; the CLI calls it and prints.
"""
