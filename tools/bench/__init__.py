"""The benchmarks: ``make bench`` (``python -m teleop.tools.bench``, all of them into docs/BENCHMARKS.md)
and the single ones it draws on, each also a command of its own (``python -m teleop.tools.bench.NAME``).

Modules: :mod:`.suite` (the whole run, its stages and the command line of ``make bench``),
:mod:`.report` (its markdown), :mod:`.transport` (``teleop-bench-transport``: raw UDP vs Zenoh),
:mod:`.world` (a pymunk world step), :mod:`.telemetry` (the sinks' cost on the tick), :mod:`.flood`
(a flood of refused messages), :mod:`.operator_flood` (a set-point flood on the tick), :mod:`.viewer` and :mod:`.worker_memory` (memory over a long run).
"""
