"""Figure patterns the thesis experiments share, built on :mod:`jilmpc.plotting`.

Every helper takes NumPy-convertible arrays and returns a matplotlib Figure (or a
pair); the registry saves and closes them. Batches are 1-based as in the thesis.
Not an experiment module (the leading underscore).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np

from jilmpc import plotting

_STYLES = ("-", "--", "-.", ":")


def batches_within(candidates: Sequence[int], K: int) -> list[int]:
    """The sorted distinct batches of ``candidates`` that exist among 1..K."""
    return sorted({int(k) for k in candidates if 1 <= k <= K})


def step_signal(n: int, start: int, size: float) -> np.ndarray:
    """(n,) signal: 0 before sample ``start``, ``size`` from it on."""
    return np.where(np.arange(n) >= start, size, 0.0)


def disturbance_profile(t, signals: Mapping[str, np.ndarray], *, xlabel: str = "time",
                        ylabel: str = "d", title: str | None = None):
    """Disturbance signals over one batch (zero-order hold), one line style each."""
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for i, (label, sig) in enumerate(signals.items()):
        ax.step(np.asarray(t), np.asarray(sig), where="post", ls=_STYLES[i % len(_STYLES)],
                label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def output_input_figures(t, Y, U, batches: Sequence[int], *, title: str, reference=None,
                         points=None, y_bounds=None, u_bounds=None, ylabel: str = "y",
                         ulabel: str = "u", xlabel: str = "time"):
    """(output figure, input figure) of the given batches: Y (K, N+1) over t (N+1,),
    U (K, N) as steps over t[:-1]; reference (N+1,) dashed, points (times, values)."""
    t = np.asarray(t)
    fy = plotting.batch_lines(t, Y, batches, reference=reference, points=points,
                              bounds=y_bounds, ylabel=ylabel, xlabel=xlabel,
                              title=f"{title}: output")
    fu = plotting.batch_lines(t[:-1], U, batches, ylabel=ulabel, step=True, bounds=u_bounds,
                              xlabel=xlabel, title=f"{title}: input")
    return fy, fu


def outputs_inputs(t, Y, U, batches: Sequence[int], *, title: str, reference=None,
                   u_bounds=None, ylabels: Sequence[str] | None = None,
                   ulabels: Sequence[str] | None = None, xlabel: str = "time"):
    """One figure: outputs (top row) and inputs (bottom row), one column per channel.

    Y: (K, N+1, n_y), U: (K, N, n_u) with n_y = n_u; reference: (N+1, n_y) or None.
    """
    Y, U = np.asarray(Y), np.asarray(U)
    t = np.asarray(t)
    n = Y.shape[-1]
    ylabels = ylabels or [f"y{i + 1}" if n > 1 else "y" for i in range(n)]
    ulabels = ulabels or [f"u{i + 1}" if n > 1 else "u" for i in range(n)]
    fig, axs = plt.subplots(2, n, figsize=(max(6.4, 4.8 * n), 6.0), squeeze=False)
    for i in range(n):
        ref = None if reference is None else np.asarray(reference)[:, i]
        plotting.batch_lines(t, Y[..., i], batches, reference=ref, ax=axs[0, i],
                             ylabel=ylabels[i], xlabel=xlabel)
        plotting.batch_lines(t[:-1], U[..., i], batches, ax=axs[1, i], ylabel=ulabels[i],
                             step=True, bounds=u_bounds, xlabel=xlabel)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def compare_batches(t, runs: Mapping[str, np.ndarray], batches: Sequence[int], *, title: str,
                    points=None, ylabel: str = "y", xlabel: str = "time"):
    """Several controllers' batches on one axis: runs {label: (K, T)}, one line style per
    controller; points (times, values) as open circles."""
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    t = np.asarray(t)
    for k in batches:
        for i, (label, Y) in enumerate(runs.items()):
            ax.plot(t, np.asarray(Y)[k - 1], _STYLES[i % len(_STYLES)], lw=1.2,
                    label=f"{label}, iteration {k}")
    if points is not None:
        ax.plot(np.asarray(points[0]), np.asarray(points[1]), "ko", mfc="none", ms=7,
                label="reference points")
    return plotting.finish(fig, ax, xlabel=xlabel, ylabel=ylabel, title=title, legend_size=7)


def final_batches(t, runs: Mapping[str, np.ndarray], *, ax=None, reference=None,
                  step: bool = False, bound: float | None = None, ylabel: str = "y",
                  xlabel: str = "time", title: str | None = None):
    """One batch of each run on one axis: runs {label: (T,)}; reference (T,) dashed."""
    if ax is None:
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
    else:
        fig = ax.figure
    t = np.asarray(t)
    for i, (label, y) in enumerate(runs.items()):
        ls = _STYLES[i % len(_STYLES)]
        if step:
            ax.step(t, np.asarray(y), where="post", ls=ls, label=label)
        else:
            ax.plot(t, np.asarray(y), ls, label=label)
    if reference is not None:
        ax.plot(t, np.asarray(reference), "k--", label="reference")
    if bound is not None:
        ax.axhline(bound, color="r", ls=":")
    return plotting.finish(fig, ax, xlabel=xlabel, ylabel=ylabel, title=title)


def final_outputs_inputs(t, outputs: Mapping[str, np.ndarray], inputs: Mapping[str, np.ndarray],
                         *, reference=None, ylabel: str = "y", ulabel: str = "u",
                         xlabel: str = "time", title: str | None = None):
    """One figure: one batch's output (top, over t (N+1,)) and input (bottom, steps over
    t[:-1]) of each run: outputs {label: (N+1,)}, inputs {label: (N,)}."""
    t = np.asarray(t)
    fig, axs = plt.subplots(2, 1, figsize=(6.4, 6.0))
    final_batches(t, outputs, ax=axs[0], reference=reference, ylabel=ylabel, xlabel=xlabel)
    final_batches(t[:-1], inputs, ax=axs[1], step=True, ylabel=ulabel, xlabel=xlabel)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def convergence(series: Mapping[str, np.ndarray] | np.ndarray, *, title: str,
                ylabel: str = r"$\|e_k\|_2$", xlabel: str = "batch k", hline=None,
                levels: Mapping[str, float] | None = None, log: bool = True):
    """Per-batch error measure (``plotting.error_norms``), optionally with a labelled
    limit ``hline`` = (value, label) and dotted ``levels`` {label: value} (e.g. e* per run,
    in the colour of the series at the same position)."""
    fig = plotting.error_norms(series, log=log, ylabel=ylabel, title=title, hline=hline)
    ax = fig.axes[0]
    ax.set_xlabel(xlabel)
    if levels:
        colors = [line.get_color() for line in ax.lines]
        for i, (label, v) in enumerate(levels.items()):
            ax.axhline(max(float(v), 1e-16) if log else float(v), ls=":", lw=1.0,
                       color=colors[i % len(colors)], label=label)
        ax.legend(fontsize=8)
    return fig


def mean_bands(series: Mapping[str, tuple], *, title: str, hline=None,
               ylabel: str = r"$\|e_k\|_2$"):
    """Per-batch means with shaded bands: series {label: (mean, lo, hi)}, each (K,)."""
    fig = plotting.error_norms({k: np.asarray(v[0]) for k, v in series.items()}, hline=hline,
                               ylabel=ylabel, title=title)
    ax = fig.axes[0]
    for mean, lo, hi in series.values():
        k = np.arange(1, len(mean) + 1)
        ax.fill_between(k, np.asarray(lo), np.asarray(hi), alpha=0.15)
    return fig


def quantile_bands(values: Mapping[str, np.ndarray], *, title: str,
                   q: tuple[float, float] = (0.1, 0.9), ylabel: str = r"$\|e_k\|_2$"):
    """Median and quantile band over realisations per entry: values {label: (n, K)}."""
    ax = None
    for label, v in values.items():
        fig = plotting.quantile_band(np.asarray(v), q=q, ax=ax, label=label, ylabel=ylabel)
        ax = fig.axes[0]
    ax.set_title(title)
    fig.tight_layout()
    return fig


def tracking_stack(t, Y, R, batches: Sequence[int], *, title: str, xlabel: str = "time"):
    """One panel per 1-based batch: output Y[k−1] over its own reference R[k−1]."""
    fig, axes = plt.subplots(len(batches), 1, figsize=(6.4, 1.6 * len(batches)), sharex=True,
                             squeeze=False)
    axes = axes[:, 0]
    for ax, k in zip(axes, batches, strict=True):
        ax.plot(t, R[k - 1], "k--", lw=1.0, label="reference")
        ax.plot(t, Y[k - 1], lw=0.8, label=f"batch {k}")
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(True, alpha=0.3)
    axes[0].set_title(title, fontsize=9)
    axes[-1].set_xlabel(xlabel)
    fig.tight_layout()
    return fig
