"""positioner.analysis: what a recording shows, and the paper's figures beside it.

``paper.report(path)`` is the way in: ``measure`` finds the experiments and measures each
(``responses``: steps, staircases, holds, moves; ``bookkeeping``: loop latency, messages,
calibration in use, faults, accounting), ``criteria`` judges them against the paper's
claims, ``report`` holds the result and its JSON, ``render`` shows it. Beside it:
``noise`` (``noise_stats`` on a recording's holds), ``figures`` (PNGs: ``figures_paper``,
``figures_noise``), ``rerun_view`` (Rerun files, laid out by ``rerun_layout``) and
``cyclic`` (a calibration scored against the truth). ``steps`` and ``metrics`` are the
figures on arrays, ``reading`` the channels as read, ``units`` the units shown.
"""
