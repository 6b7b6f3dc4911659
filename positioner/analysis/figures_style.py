"""What every figure of ``analysis.figures`` shares: the matplotlib style and the colours of
the signals (the measured estimate solid, the simulator's truth dashed, the setpoint black)."""

from __future__ import annotations

STYLE = {"font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10, "legend.fontsize": 8.5,
         "figure.titlesize": 12, "axes.grid": True, "grid.alpha": 0.3, "lines.linewidth": 1.0,
         "axes.formatter.useoffset": False}
EST, TRUTH, SP, ERR = "C0", "C1", "k", "C2"  # estimate, truth, setpoint, decoder error

__all__ = ["ERR", "EST", "SP", "STYLE", "TRUTH"]
