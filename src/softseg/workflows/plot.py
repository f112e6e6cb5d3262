"""Plotting a result file as a library call: :func:`plot` does what ``softseg plot`` does (a trace.csv,
metrics.json or sweep .jsonl drawn to a PNG, PDF or SVG, or a window) and returns an
:class:`~softseg.workflows.workspace.Outcome`.
"""

from __future__ import annotations

from pathlib import Path

from softseg.errors import SoftsegError
from softseg.files import check_output_file, write_atomic
from softseg.workflows.workspace import Outcome, Say, say_to

__all__ = ["plot"]


def plot(*, file: str, out_file: str | None = None, show: bool = False, say: Say | None = print) -> Outcome:
    """Draw a trace.csv, metrics.json or sweep .jsonl file (nothing is re-run).

    Parameters
    ----------
    file : str
        trace.csv, metrics.json or a sweep .jsonl file.
    out_file : str, optional
        The image to write (default FILE with .png, beside it).
    show : bool
        Open a window instead of writing a file.
    say : callable, optional

    Returns
    -------
    Outcome
        ``result`` the figure, ``paths["image"]`` the file written.
    """
    from softseg.reports.plot import plot_file

    path = Path(file)
    out = Path(out_file) if out_file else path.with_name(path.stem + ".png")
    if out.suffix.lower() not in (".png", ".pdf", ".svg"):
        raise SoftsegError(f"--out-file {out}: must end in .png, .pdf or .svg")
    if show:   # a pyplot figure: it has a window
        import matplotlib.pyplot as plt

        fig = plot_file(path, fig=plt.figure(figsize=(8.0, 7.0), layout="constrained"))
        plt.show()
        return Outcome(0, fig)
    check_output_file(out, "image")
    fig = plot_file(path)
    write_atomic(out, lambda tmp: fig.savefig(tmp, dpi=120, format=out.suffix.lower()[1:]), "image")
    say_to(say)(f"wrote {out}")
    return Outcome(0, fig, {"image": out})
