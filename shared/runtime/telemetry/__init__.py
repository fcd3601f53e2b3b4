"""Live and after-the-fact visualisation with rerun: a batched sink off the tick.

By concern: :mod:`.viewer` (the ``--viewer`` option, the rerun executable, usage analytics),
:mod:`.layout` (ids, entity paths, colours, the 2-D scene, the blueprint), :mod:`.encoder` (rows
as rerun columns), :mod:`.sinks` (:class:`RerunSink`, in this process) and :mod:`.worker`
(:class:`ProcessSink`, the daemons' sink, rerun in a worker process). What a recording holds and
what each sink costs the tick: docs/TELEMETRY.md. Importing this package imports neither rerun
nor pyarrow (only the worker and an in-process :class:`RerunSink` load rerun).
"""
