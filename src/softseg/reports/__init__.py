"""The PDF report (a later issue)."""

__all__: list[str] = []
