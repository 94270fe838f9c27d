"""How the bench scripts write their pictures."""

from __future__ import annotations

from pathlib import Path


def save_figure(fig, path: Path) -> Path:
    """Lay out a matplotlib figure and write it to `path` (its format from the suffix; the
    folder made when missing); returns `path`."""
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path
