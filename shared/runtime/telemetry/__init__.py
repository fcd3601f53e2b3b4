"""Live and after-the-fact visualisation with rerun: a batched sink off the tick.

The package, by concern (each module says more at its top):

* :mod:`.viewer`: the ``--viewer`` option (:class:`ViewerSpec`, :func:`parse_viewer`), the
  rerun executable and the printed hints, rerun's usage analytics (:func:`disable_analytics`);
* :mod:`.layout`: the recording's identity and entity paths, colours, the 2-D scene's
  geometry (a planar chain of n links: :func:`link_lengths` is the one place an arm is read,
  :func:`joint_count` reads n off a schema), the blueprint (after the paper's figures, a row
  of panels per joint);
* :mod:`.encoder`: a station's rows as rerun columns (:class:`SideEncoder`), through rerun's
  public columnar API (``rr.send_columns``) only;
* :mod:`.sinks`: what both live sinks share, and :class:`RerunSink` (rerun in this process);
* :mod:`.worker`: :class:`ProcessSink` (rerun in a worker process under SCHED_IDLE, the
  daemons' default through :func:`make_sink`), its pipe protocol, its rotation and budgets,
  and the worker loop (``python -m teleop.shared.runtime.telemetry --worker``).

Recordings of saved traces, merging the stations' files and reading recordings back are the
tools' business: ``teleop.tools.recording``.

Importing this package does not import rerun or pyarrow (the station's process imports it
for the sinks' tick side; only the worker and an in-process :class:`RerunSink` load rerun).
"""
