"""``gridtick bench --plot``: lateness over cycles of every run (matplotlib, files only)."""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ._units import UsageError, format_ns

__all__ = ["plot_runs"]

_COLORS = {
    ("grid", "asyncio"): "tab:blue",
    ("grid", "uvloop"): "tab:cyan",
    ("grid+lead", "asyncio"): "tab:green",
    ("grid+lead", "uvloop"): "tab:olive",
    ("legacy", "asyncio"): "tab:red",
    ("legacy", "uvloop"): "tab:orange",
    ("raw", "asyncio"): "black",
    ("raw", "uvloop"): "tab:gray",
}


def plot_runs(
    path: Path,
    runs: Sequence[dict[str, Any]],
    period_ns: int,
    duration_ns: int,
    series_points: int,
) -> None:
    """Lateness over cycles of every run of the first round, symlog scale, into ``path``."""
    matplotlib: Any = importlib.import_module("matplotlib")
    matplotlib.use("Agg")  # files only: never open a window or need a display
    plt: Any = importlib.import_module("matplotlib.pyplot")
    fig, ax = plt.subplots(figsize=(11, 6), layout="constrained")
    for r in runs:
        if r.get("round", 1) != 1:
            continue  # one line per (mode, loop): the first round's
        series = r.get("series") or {"x": [], "y": []}
        ax.plot(
            series["x"],
            [y / 1000 for y in series["y"]],
            label=f"{r['mode']}/{r['loop']}",
            color=_COLORS.get((r["mode"], r["loop"])),
            linewidth=0.8,
            alpha=0.85,
        )
    # symlog: LEGACY's drift spans decades while GRID stays in a flat band near the floor;
    # lateness under 10 µs is noise on any Linux box, so that part stays linear.
    ax.set_yscale("symlog", linthresh=10)
    ticker: Any = importlib.import_module("matplotlib.ticker")
    ax.yaxis.set_major_locator(
        ticker.SymmetricalLogLocator(base=10, linthresh=10, subs=(1.0, 2.0, 5.0))
    )
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _pos: f"{v:,g}"))
    ax.set_xlabel("cycle index")
    ax.set_ylabel("lateness (µs, symlog)")
    ax.set_title(
        f"lateness per cycle, period {format_ns(period_ns)}, "
        f"{format_ns(duration_ns)} per run (max per bucket, ≤ {series_points} points)"
    )
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(loc="center right")  # upper left is where LEGACY climbs
    try:
        fig.savefig(path, dpi=120)
    except OSError as exc:
        raise UsageError(f"`--plot` cannot write {str(path)!r}: {exc.strerror}") from None
    finally:
        plt.close(fig)
