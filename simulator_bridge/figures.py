"""Saving matplotlib figures so that a reader never finds a half-drawn image."""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING

from models.atomic_write import write_atomic

if TYPE_CHECKING:
    import matplotlib.figure


def save_figure(fig: "matplotlib.figure.Figure", path: Path) -> None:
    """Render ``fig`` in memory in the format of ``path``'s suffix, then write it atomically.

    ``savefig`` straight to the path streams into the final file, so an interrupted run (or a crash
    inside a backend) leaves a truncated image where the last good one was.
    """
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    if not fmt:
        raise ValueError(f"{path} has no suffix to take the image format from (e.g. .png)")
    buffer = io.BytesIO()
    fig.savefig(buffer, format=fmt)
    write_atomic(path, buffer.getvalue())
