"""What every figure of the evaluation ends with: :func:`save_figure` (matplotlib is imported
by the caller, with its Agg backend, never here at import time)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def save_figure(fig: Any, path: str | Path, *, dpi: int, title: str | None = None,
                rect: tuple[float, float, float, float] | None = None,
                make_folder: bool = False) -> Path:
    """Title ``fig`` (``suptitle``, font size 10; none when None), lay it out (``tight_layout``
    within ``rect``), write it to ``path`` at ``dpi`` (creating its folder with
    ``make_folder``), close it; returns ``path`` as a Path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    if title is not None:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=rect)
    if make_folder:
        path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
