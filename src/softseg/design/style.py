"""The one style of softseg's figures: palette, labels and the shading of the controller's modes (stdlib only).

:func:`shade_modes` shades a matplotlib axes (the report's PDF and ``softseg plot``); :func:`mode_spans` gives the
same intervals to the Bokeh views (``softseg rig watch``, the HTML report), in the same :data:`MODE_COLOURS`.
One colour per controller everywhere (:data:`CONTROLLER_COLOURS`), one per chamber (:data:`PRESSURE_COLOURS`).
Importing this module imports no plotting library.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = ["CONTROLLER_COLOURS", "CONTROLLER_LABELS", "PRESSURE_COLOURS", "PRESSURE_STYLES", "MODE_COLOURS",
           "MODE_ALPHA", "THETA_LABEL", "PRESSURE_LABEL", "DELTA_HAT_LABEL", "TORQUE_LABEL", "TIME_LABEL",
           "mode_spans", "shade_modes"]

#: One colour per controller (matplotlib's tab10 order).
CONTROLLER_COLOURS: dict[str, str] = {"smc": "#1f77b4", "smcndo": "#ff7f0e", "smcndo-sat": "#2ca02c",
                                      "smcwndos": "#d62728"}
#: The controllers' display names.
CONTROLLER_LABELS: dict[str, str] = {"smc": "SMC", "smcndo": "SMCNDO", "smcndo-sat": "SMCNDO (sat.-aware)",
                                     "smcwndos": "SMCWNDOS"}
#: Chambers 1, 2, 3 where one figure draws them in colours of their own (the live view, ``softseg plot``).
PRESSURE_COLOURS: tuple[str, str, str] = ("#1f77b4", "#d62728", "#9467bd")
#: Chambers 1, 2, 3 where they share a colour (the report's pages: a column per controller).
PRESSURE_STYLES: tuple[str, str, str] = ("-", "--", ":")
#: The shading of the switching controller's modes (``normal``: none).
MODE_COLOURS: dict[str, str] = {"compliant": "#f6c85f", "recovery": "#9dd9d2"}
#: The opacity of that shading in a matplotlib figure.
MODE_ALPHA = 0.5

THETA_LABEL = "theta [deg]"
PRESSURE_LABEL = "chamber pressure [psi]"
DELTA_HAT_LABEL = "Delta_hat [N.m]"
TORQUE_LABEL = "[N.m]"
TIME_LABEL = "t [s]"


def mode_spans(t: Sequence[Any], mode: Sequence[Any]) -> list[tuple[Any, Any, str]]:
    """``(start, end, mode)`` of every stretch of a shaded mode (:data:`MODE_COLOURS`), in order.

    A stretch ends at the time of the next row of another mode, the last at the last row's time.  ``t`` and
    ``mode`` have one entry per row (a mode may be None: not shaded).
    """
    out: list[tuple[Any, Any, str]] = []
    n = min(len(t), len(mode))
    start = 0
    for i in range(1, n + 1):
        if i == n or mode[i] != mode[start]:
            m = mode[start]
            if m is not None and str(m) in MODE_COLOURS:
                out.append((t[start], t[min(i, n - 1)], str(m)))
            start = i
    return out


def shade_modes(ax, t, mode) -> None:
    """Shade ``ax`` (matplotlib) where ``mode`` (one per sample of ``t``) is a shaded mode; nothing for < 2 rows."""
    if len(mode) < 2:
        return
    for x0, x1, m in mode_spans(t, mode):
        ax.axvspan(x0, x1, color=MODE_COLOURS[m], alpha=MODE_ALPHA, lw=0)
