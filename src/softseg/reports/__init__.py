"""The PDF report: the whole pipeline on one set of inputs, drawn page by page.

:func:`softseg.reports.report.build_report` runs it (``softseg report`` is a thin shell over it);
:mod:`softseg.reports.figures` holds one drawing function per page.
"""

__all__: list[str] = []
