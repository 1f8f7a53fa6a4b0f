"""The study's results page (``recipes/study/report.py``), one module per job.

``loading`` (the records as runs per variant), ``statistics`` (bootstrap, verdicts, rank
correlation), ``claims`` (the paper's claims and the robust-critic target), ``audit`` (the
attack audit and learned adversaries: strongest attack per metric, claim A again), ``tables``,
``figures`` and ``page`` (the prose template ``results.md.tmpl`` filled in).
"""
