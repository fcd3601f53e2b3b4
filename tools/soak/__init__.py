"""``teleop-soak``: both daemons for a long run under a network profile, beside an idle probe.

Starts the pair with ``scenarios/soak-NAME.toml`` (loopback, or ``--hosts two``: two network
namespaces), runs an idle probe in its own process over the same window, samples RSS and CPU
every second, then writes report.json / report.md, resources.csv, the probe's files and the
plots into ``--out`` and judges the figures against ``scenarios/soak-thresholds.toml``
(exit 0 all hold, 1 one broke, 2 usage error, 130 interrupted). Top-level timing figures are
the worse of the two stations; transport latency is measured by the receiver.

Modules: :mod:`.thresholds` (profiles, loss models, :class:`Thresholds`), :mod:`.judging` (the
verdict, pure), :mod:`.report` (the figures and their markdown), :mod:`.plots`, :mod:`.run` (the
processes, the probe, the command line), :mod:`.finish` (the report of a run).
"""
