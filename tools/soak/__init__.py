"""``teleop-soak``: both daemons for a long run under a network profile, beside an idle probe.

Usage::

    teleop-soak --duration S [--profile NAME] [--hosts one|two] [--out DIR] [--thresholds FILE]
                [--port P] [--session NAME] [--trace-decimation N]
    teleop-soak --report-from DIR [--thresholds FILE]

What it does:

1. Starts ``teleop-remote`` and ``teleop-local`` with the profile's scenario
   (``scenarios/soak-NAME.toml``) through :func:`teleop.tools.pair.start_pair`: on loopback
   (``--hosts one``), or each in its own network namespace joined by a veth bridge
   (``--hosts two``, root only; :mod:`teleop.tools.netns`, removed on exit, Ctrl-C included).
2. Runs an idle sleep-spin probe (:class:`teleop.shared.runtime.pacing.ProbeThread`) in a process of its own
   (so it shares no GIL with anything) over exactly the daemons' ticking window, and samples
   the RSS and CPU of the two daemons and the probe every second (psutil).
3. Shows a progress line while stdout is a terminal, and otherwise logs one every
   ``--progress-every`` seconds (both stations' mode, rate, lateness and |e| from the status
   lines in their logs, and the RSS and CPU of the daemons and the probe).
4. Writes into DIR: ``report.json`` (every figure below), ``report.md``, ``resources.csv``
   (the per-second samples), ``probe.json``/``probe.npz`` and the plots ``latency.png``
   (tick lateness and transport latency), ``loss.png`` (peer-sample staleness and emulated
   delay over time), ``coordination.png`` (|e_l|, |e_r| over time), ``memory.png`` (RSS, CPU);
   the daemons leave ``local.npz``, ``remote.npz``, their summaries and logs beside them.
5. Judges the figures against thresholds (``scenarios/soak-thresholds.toml``, or
   ``--thresholds FILE``) and exits 1 when one is broken (the report says which), 0 when all
   hold, 2 on a usage error, 130 when interrupted (a partial report is still written).

How the two stations are combined: each top-level timing figure (lateness, missed ticks,
transport and added latency) is the worse of the two stations (maximum per figure); the
per-station values are under ``stations.local`` / ``stations.remote``. Transport latency is
measured by the receiver, so ``stations.local.transport_latency_us`` is the remote-to-local
direction. Loss is per direction.

Modules: :mod:`.thresholds` (profiles, loss models, :class:`Thresholds`), :mod:`.judging` (the
verdict, pure), :mod:`.report` (the figures and their markdown), :mod:`.plots`, :mod:`.run` (the
processes, the probe, the command line).
"""
