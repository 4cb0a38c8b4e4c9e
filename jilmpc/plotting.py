"""Matplotlib figures in the thesis's style: outputs/inputs per batch, error norms.

All functions take NumPy-convertible arrays and return the figure; ``save``
writes PNG (and SVG on request) and closes it. The backend is matplotlib's own choice
(Agg where there is no display); importing this module changes nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np


def finish(fig, ax, *, xlabel: str, ylabel: str, title: str | None = None,
           legend_size: int = 8):
    """Label, grid and legend an axis in the figures' common style; tighten the layout.

    Example:
        >>> fig, ax = plt.subplots()
        >>> _ = ax.plot([0, 1], [0, 1], label="y")
        >>> ax = finish(fig, ax, xlabel="t (min)", ylabel="y").axes[0]
        >>> ax.get_xlabel(), ax.get_legend() is not None
        ('t (min)', True)
        >>> plt.close(fig)
    """
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=legend_size)
    fig.tight_layout()
    return fig


def batch_lines(
    t, Y, batches: Sequence[int], *, reference=None, ref_t=None, ax=None, ylabel: str = "y",
    xlabel: str = "time", title: str | None = None, points=None, label_fmt: str = "batch {k}",
    bounds: tuple[float | None, float | None] | None = None, step: bool = False,
):
    """Plot ``Y[k-1]`` over ``t`` for each 1-based batch ``k`` in ``batches``.

    Y: (K, T) array. reference: (T_r,) drawn dashed over ``ref_t`` (default ``t``).
    points: optional (times, values) drawn as markers (PTP reference points).

    Example:
        >>> Y = np.array([[0.0, 0.5, 0.8], [0.0, 0.9, 1.0]])          # K = 2 batches, 3 samples
        >>> fig = batch_lines(np.arange(3), Y, [1, 2], reference=np.ones(3))
        >>> [line.get_label() for line in fig.axes[0].lines]
        ['reference', 'batch 1', 'batch 2']
        >>> plt.close(fig)
    """
    Y = np.asarray(Y)
    t = np.asarray(t)
    if ax is None:
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
    else:
        fig = ax.figure
    if reference is not None:
        ax.plot(np.asarray(t if ref_t is None else ref_t), np.asarray(reference), "k--", lw=1.2,
                label="reference")
    if points is not None:
        ax.plot(np.asarray(points[0]), np.asarray(points[1]), "ko", mfc="none", ms=7,
                label="reference points")
    for k in batches:
        draw = ax.step if step else ax.plot
        kw = {"where": "post"} if step else {}
        draw(t, Y[k - 1], lw=1.2, label=label_fmt.format(k=k), **kw)
    if bounds is not None:
        for b in bounds:
            if b is not None:
                ax.axhline(b, color="r", ls=":", lw=1.0)
    return finish(fig, ax, xlabel=xlabel, ylabel=ylabel, title=title)


def error_norms(norms: dict[str, np.ndarray] | np.ndarray, *, log: bool = True, ax=None,
                ylabel: str = r"$\|e_k\|_2$", title: str | None = None, hline=None):
    """Per-batch error norms (one line per entry of a dict), log scale by default.

    Example:
        >>> fig = error_norms({"ILMPC": [1.0, 0.1, 0.01], "Q-ILC": [1.0, 0.5, 0.25]})
        >>> ax = fig.axes[0]
        >>> ax.get_yscale(), [line.get_label() for line in ax.lines]
        ('log', ['ILMPC', 'Q-ILC'])
        >>> plt.close(fig)
    """
    if ax is None:
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
    else:
        fig = ax.figure
    series = norms if isinstance(norms, dict) else {"": norms}
    for name, v in series.items():
        v = np.asarray(v)
        ax.plot(np.arange(1, v.shape[0] + 1), v, "o-", ms=3, lw=1.2, label=name or None)
    if hline is not None:
        ax.axhline(hline[0], color="k", ls="--", lw=1.0, label=hline[1])
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("batch k")
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    if isinstance(norms, dict) or hline is not None:
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def quantile_band(values, *, q: tuple[float, float] = (0.1, 0.9), ax=None, label: str = "median",
                  log: bool = True, ylabel: str = r"$\|e_k\|_2$"):
    """Median over realisations with a quantile band. values: (n_realisations, K).

    Example:
        >>> v = np.array([[1.0, 0.5], [2.0, 1.0], [3.0, 1.5]])       # 3 realisations, K = 2
        >>> fig = quantile_band(v)
        >>> fig.axes[0].lines[0].get_ydata().tolist()                # the median per batch
        [2.0, 1.0]
        >>> plt.close(fig)
    """
    v = np.asarray(values)
    if ax is None:
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
    else:
        fig = ax.figure
    k = np.arange(1, v.shape[1] + 1)
    lo, med, hi = np.quantile(v, [q[0], 0.5, q[1]], axis=0)
    (line,) = ax.plot(k, med, lw=1.5, label=label)
    ax.fill_between(k, lo, hi, color=line.get_color(), alpha=0.25,
                    label=f"{int(q[0]*100)}–{int(q[1]*100)} % band")
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("batch k")
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def save(fig, path: str | Path, *, svg: bool = False) -> list[str]:
    """Write ``path`` (.png) and optionally the .svg beside it; close the figure.

    Example:
        >>> import shutil, tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> fig, ax = plt.subplots()
        >>> files = save(fig, folder / "fig1", svg=True)          # also closes the figure
        >>> [Path(f).name for f in files], all(Path(f).stat().st_size > 0 for f in files)
        (['fig1.png', 'fig1.svg'], True)
        >>> shutil.rmtree(folder)
    """
    path = Path(path).with_suffix(".png")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    out = [str(path)]
    if svg:
        fig.savefig(path.with_suffix(".svg"))
        out.append(str(path.with_suffix(".svg")))
    plt.close(fig)
    return out


def plot_sweep(values, *, q: tuple[float, float] = (0.1, 0.9), ax=None, label: str = "median",
               log: bool = True, ylabel: str = r"$\|e_k\|_2$"):
    """Median per batch of a sweep's (n, K) values with a quantile band (:func:`quantile_band`).

    Example:
        >>> norms = np.exp(-np.arange(5.0))[None, :] * np.array([[1.0], [2.0], [4.0]])   # (n, K)
        >>> fig = plot_sweep(norms)
        >>> np.round(fig.axes[0].lines[0].get_ydata(), 6)[:2]        # median: the middle row
        array([2.      , 0.735759])
        >>> plt.close(fig)
    """
    return quantile_band(np.asarray(values), q=q, ax=ax, label=label, log=log, ylabel=ylabel)
