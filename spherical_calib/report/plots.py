"""The report's figures, as PNG bytes ready to embed in one self-contained HTML file.

Every function takes plain arrays (display units already applied where the argument name says
so) and returns the PNG of one figure. Figures are drawn on :class:`matplotlib.figure.Figure`
with its Agg canvas, never through ``pyplot``: no global backend is chosen or changed (a
notebook's inline backend stays as it is) and no window can open. matplotlib is imported inside
the functions so that ``import spherical_calib`` stays fast.
"""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np

#: Resolution of the embedded PNGs; the figures are sized in inches for a ~900 px column.
DPI = 100
#: Colours: before calibration, after calibration, outliers, weak directions.
BEFORE, AFTER, OUTLIER, WEAK = "#9aa5b1", "#1f6fb2", "#d62728", "#e08e0b"


def _figure(width_in: float, height_in: float):
    """A new Agg-backed figure with the report's font sizes."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    return fig


def _png(fig) -> bytes:
    """Render a figure to PNG bytes (no 'Software' metadata, so no URL inside the file)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return buf.getvalue()


def _style(ax, title: str | None = None) -> None:
    ax.grid(True, color="#e5e7eb", linewidth=0.8)
    ax.set_axisbelow(True)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    if title:
        ax.set_title(title, fontsize=11, loc="left")
    ax.tick_params(labelsize=9)


def correlation_heatmap(
    corr: np.ndarray,
    names: Sequence[str],
    strongest: Sequence[tuple[int, int]] = (),
    separators: Sequence[int] = (),
) -> bytes:
    """Heat map of a correlation matrix.

    Args:
        corr: Correlation matrix, NaN where a variable is fixed. Shape (n, n).
        names: Variable names, length n.
        strongest: (i, j) index pairs (i < j) whose two cells are outlined (their values are
            listed in a table beside the figure: at this size text in the cells is unreadable).
        separators: Indices k where a new group of variables starts (e.g. the first pose
            tangent after the mechanism's parameters); a line is drawn before each.

    Returns:
        PNG bytes.
    """
    n = len(names)
    side = float(np.clip(2.2 + 0.24 * n, 4.0, 8.6))
    fig = _figure(side, side * 0.88)
    ax = fig.add_subplot()
    shown = np.ma.masked_invalid(np.asarray(corr, dtype=float))
    im = ax.imshow(shown, cmap="RdBu_r", vmin=-1.0, vmax=1.0, interpolation="nearest")
    ax.set_xticks(range(n), names, rotation=90, fontsize=8)
    ax.set_yticks(range(n), names, fontsize=8)
    ax.set_facecolor("#f0f0f0")  # fixed variables (NaN) show as light grey
    for k in separators:
        if 0 < k < n:
            ax.axhline(k - 0.5, color="black", linewidth=0.8)
            ax.axvline(k - 0.5, color="black", linewidth=0.8)
    from matplotlib.patches import Rectangle

    for i, j in strongest:
        for a, b in ((i, j), (j, i)):
            ax.add_patch(Rectangle((b - 0.5, a - 0.5), 1, 1, fill=False, edgecolor="#ffb000",
                                   linewidth=2.0))  # fmt: skip
    cb = fig.colorbar(im, ax=ax, shrink=0.8, pad=0.02)
    cb.set_label("correlation coefficient", fontsize=9)
    cb.ax.tick_params(labelsize=8)
    return _png(fig)


def singular_values_chart(
    singular_values: np.ndarray, weak_threshold: float = 1.0, n_weakest: int = 0
) -> bytes:
    """Log bar chart of the scaled singular values, weak ones coloured.

    Args:
        singular_values: Scaled singular values (1/s ~ std in mm or mrad), largest first.
            Shape (n,).
        weak_threshold: Values below it are drawn in the 'weak' colour, with a line at it.
        n_weakest: The last ``n_weakest`` bars are labelled w1, w2, ... (weakest = w1), matching
            the table of named combinations.

    Returns:
        PNG bytes.
    """
    s = np.asarray(singular_values, dtype=float)
    n = len(s)
    fig = _figure(8.6, 3.4)
    ax = fig.add_subplot()
    colors = [WEAK if v < weak_threshold else AFTER for v in s]
    x = np.arange(1, n + 1)
    ax.bar(x, np.maximum(s, 1e-12), color=colors, width=0.75)
    ax.set_yscale("log")
    ax.axhline(weak_threshold, color=WEAK, linestyle="--", linewidth=1)
    ax.text(n + 0.6, weak_threshold, " weak", color=WEAK, va="bottom", ha="right", fontsize=9)
    for k in range(min(n_weakest, n)):
        idx = n - 1 - k
        ax.text(x[idx], s[idx] * 1.15, f"w{k + 1}", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(x[::1] if n <= 30 else x[::5])
    ax.set_xlim(0.3, n + 0.7)
    ax.set_xlabel("combination (right singular vector), strongest first", fontsize=9)
    ax.set_ylabel("scaled singular value", fontsize=9)
    _style(ax)
    return _png(fig)


def residuals_per_pose(
    before_um: np.ndarray,
    after_um: np.ndarray,
    before_arcsec: np.ndarray,
    after_arcsec: np.ndarray,
    outliers: Sequence[int] = (),
    before_label: str = "before (nominal model)",
) -> bytes:
    """Position and rotation residual per pose, before and after, on log axes.

    Args:
        before_um, after_um: Position residual norms, µm. Shape (N,) each (``before`` may be
            None when absent).
        before_arcsec, after_arcsec: Rotation residual angles, arcsec. Shape (N,) each.
        outliers: 0-based rows to highlight.
        before_label: Legend of the "before" points (what the starting model was).

    Returns:
        PNG bytes.
    """
    fig = _figure(8.6, 5.6)
    axes = fig.subplots(2, 1, sharex=True)
    out = np.asarray(list(outliers), dtype=int)
    panels = (
        (axes[0], before_um, after_um, "position residual (µm)"),
        (axes[1], before_arcsec, after_arcsec, "rotation residual (arcsec)"),
    )
    for ax, before, after, label in panels:
        after = np.asarray(after, dtype=float)
        x = np.arange(1, len(after) + 1)
        for k in out:
            ax.axvspan(k + 0.5, k + 1.5, color=OUTLIER, alpha=0.12, linewidth=0)
        if before is not None:
            ax.plot(x, before, "o", color=BEFORE, markersize=4, label=before_label)
        ax.plot(x, after, "o", color=AFTER, markersize=4, label="after calibration")
        if out.size:
            ax.plot(out + 1, after[out], "x", color=OUTLIER, markersize=8, mew=2,
                    label="outlier (after)")  # fmt: skip
        ax.set_yscale("log")
        ax.set_ylabel(label, fontsize=9)
        _style(ax)
    axes[0].legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, 1.22), ncol=3,
                   frameon=False)  # fmt: skip
    axes[1].set_xlabel("pose (row of the observations, 1-based)", fontsize=9)
    return _png(fig)


def workspace_maps(
    q1_deg: np.ndarray,
    q5_deg: np.ndarray,
    panels: Sequence[tuple[str, np.ndarray, str]],
    outliers: Sequence[int] = (),
    xlabel: str = "q1 (deg)",
    ylabel: str = "q5 (deg)",
) -> bytes:
    """Scatter maps of residuals over the space of two joints, one panel each, 2 per row.

    The colour scale of each panel spans the inliers only, so that a few gross outliers (drawn
    as black crosses) do not wash out the structure of the rest.

    Args:
        q1_deg, q5_deg: Readings of the first and second joint of the rows, in display units
            (degrees, or mm for a prismatic joint). Shape (N,) each.
        panels: (title, values (N,), colour-bar label) per panel.
        outliers: 0-based rows to mark.
        xlabel, ylabel: Axis labels with their units.

    Returns:
        PNG bytes.
    """
    q1, q5 = np.asarray(q1_deg, float), np.asarray(q5_deg, float)
    out = np.zeros(len(q1), dtype=bool)
    out[np.asarray(list(outliers), dtype=int)] = True
    rows = (len(panels) + 1) // 2
    fig = _figure(8.6, 3.7 * rows)
    axes = np.atleast_1d(fig.subplots(rows, 2, squeeze=False)).ravel()
    if out.any():
        from matplotlib.lines import Line2D

        marker = Line2D([], [], marker="x", color="black", linestyle="none", markersize=7, mew=2)
        fig.legend([marker], ["outlier (left out of the colour scale)"], loc="outside upper center",
                   fontsize=8, frameon=False)  # fmt: skip
    for ax, (title, values, label) in zip(axes, panels, strict=False):
        v = np.asarray(values, dtype=float)
        inl = v[~out & np.isfinite(v)]
        vmin, vmax = (float(inl.min()), float(inl.max())) if inl.size else (None, None)
        sc = ax.scatter(q1[~out], q5[~out], c=v[~out], cmap="viridis", vmin=vmin, vmax=vmax,
                        s=60, edgecolors="white", linewidths=0.5)  # fmt: skip
        if out.any():
            ax.scatter(q1[out], q5[out], marker="x", color="black", s=60, linewidths=2)
        ax.margins(0.08)
        cb = fig.colorbar(sc, ax=ax, pad=0.02)
        cb.set_label(label, fontsize=9)
        cb.ax.tick_params(labelsize=8)
        ax.set_xlabel(xlabel, fontsize=9)
        ax.set_ylabel(ylabel, fontsize=9)
        if xlabel.endswith("(deg)") and ylabel.endswith("(deg)"):
            ax.set_aspect("equal", adjustable="datalim")
        _style(ax, title)
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    return _png(fig)


def histogram(values: np.ndarray, xlabel: str, bins: int | str = "auto") -> bytes:
    """A plain histogram.

    Args:
        values: The samples. Shape (n,).
        xlabel: Axis label with its unit.
        bins: Passed to ``Axes.hist``.

    Returns:
        PNG bytes.
    """
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    fig = _figure(6.0, 3.0)
    ax = fig.add_subplot()
    ax.hist(v, bins=bins, color=AFTER, edgecolor="white")
    if v.size:
        med = float(np.median(v))
        ax.axvline(med, color="black", linestyle="--", linewidth=1, label=f"median {med:.3g}")
        ax.legend(fontsize=8, frameon=False, loc="upper right")
    ax.set_xlabel(xlabel, fontsize=9)
    ax.set_ylabel("count", fontsize=9)
    _style(ax)
    return _png(fig)


def corner_noise_by_tilt(
    tilt_deg: np.ndarray, own_px: np.ndarray, prior_px: np.ndarray, used_px: np.ndarray
) -> bytes:
    """Each picture's corner noise against its board's tilt.

    Args:
        tilt_deg: The angle between the board's normal and the line of sight, deg (n,).
        own_px: Each picture's own within-pose sigma, px (n,).
        prior_px: The prior's scale at its tilt and distance, px (n,).
        used_px: The moderated sigma it is weighted with, px (n,).

    Returns:
        PNG bytes.
    """
    t = np.asarray(tilt_deg, dtype=float)
    fig = _figure(6.0, 3.2)
    ax = fig.add_subplot()
    ax.scatter(t, own_px, s=14, color=BEFORE, label="its own (within-pose residual)")
    ax.scatter(t, used_px, s=10, color=AFTER, label="weighted with (moderated)")
    ax.scatter(t, prior_px, s=12, color="black", marker="x", linewidths=0.8,
               label="prior's scale at its tilt and distance")  # fmt: skip
    ax.set_xlabel("board tilt to the line of sight (deg)", fontsize=9)
    ax.set_ylabel("corner noise σ (px)", fontsize=9)
    ax.legend(fontsize=8, frameon=False, loc="best")
    _style(ax)
    return _png(fig)


def predicted_vs_actual(
    predicted_mm: np.ndarray,
    actual_mm: np.ndarray,
    predicted_deg: np.ndarray,
    actual_deg: np.ndarray,
) -> bytes:
    """Held-out rows: actual error against the calibration's predicted standard deviation,
    position and rotation side by side, with the lines actual = 1x and 2x predicted.

    Args:
        predicted_mm: sqrt(trace) of each row's predicted position covariance, mm (n,).
        actual_mm: Each row's position error, mm (n,).
        predicted_deg: The same for rotation, deg (n,). actual_deg: rotation error, deg (n,).
    """
    fig = _figure(7.5, 3.2)
    for k, (p, a, unit) in enumerate(((predicted_mm, actual_mm, "mm"),
                                      (predicted_deg, actual_deg, "deg"))):  # fmt: skip
        ax = fig.add_subplot(1, 2, k + 1)
        p, a = np.asarray(p, float), np.asarray(a, float)
        top = float(max(np.max(p, initial=0), np.max(a, initial=0))) * 1.1 or 1.0
        x = np.array([0.0, top])
        ax.plot(x, x, color="black", linewidth=1, label="actual = predicted σ")
        ax.plot(x, 2 * x, color="black", linewidth=1, linestyle=":", label="2 σ")
        ax.scatter(p, a, s=18, color=AFTER, zorder=3)
        ax.set_xlim(0, top)
        ax.set_ylim(0, top)
        ax.set_xlabel(f"predicted σ ({unit})", fontsize=9)
        ax.set_ylabel(f"actual error ({unit})", fontsize=9)
        _style(ax, "position" if k == 0 else "rotation")
        if k == 0:
            ax.legend(fontsize=8, frameon=False, loc="upper left")
    return _png(fig)


def before_after_bars(
    before: np.ndarray | None, after: np.ndarray, ylabel: str, xlabel: str = "held-out pose"
) -> bytes:
    """Grouped bars of one figure of merit per item, before and after, on a log axis.

    Args:
        before: Values before calibration, or None. Shape (n,).
        after: Values after calibration. Shape (n,).
        ylabel: Axis label with its unit.
        xlabel: What the items are.

    Returns:
        PNG bytes.
    """
    a = np.asarray(after, dtype=float)
    x = np.arange(1, len(a) + 1)
    fig = _figure(8.6, 3.2)
    ax = fig.add_subplot()
    w = 0.4 if before is not None else 0.7
    if before is not None:
        ax.bar(x - w / 2, before, width=w, color=BEFORE, label="before (nominal model)")
        ax.bar(x + w / 2, a, width=w, color=AFTER, label="after calibration")
    else:
        ax.bar(x, a, width=w, color=AFTER, label="after calibration")
    ax.set_yscale("log")
    ax.set_xticks(x if len(x) <= 40 else x[::5])
    ax.set_xlabel(xlabel, fontsize=9)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.legend(fontsize=8, frameon=False, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=2)
    _style(ax)
    return _png(fig)


def parameter_bars(
    names: Sequence[str],
    values: np.ndarray,
    sigmas: np.ndarray,
    is_length: Sequence[bool],
    truth: np.ndarray | None = None,
) -> bytes:
    """Estimates with their 95% intervals (±1.96 σ) as horizontal bars, lengths and angles apart.

    Args:
        names: Parameter names, length P (only estimated ones; held ones are listed apart).
        values: Estimates in display units (µm for lengths, mdeg for angles). Shape (P,).
        sigmas: Their standard deviations, same units. Shape (P,).
        is_length: Per parameter, a length (µm panel) or an angle (mdeg panel). Length P.
        truth: True values in the same units (NaN where unknown), or None. Shape (P,).

    Returns:
        PNG bytes.
    """
    v, s = np.asarray(values, float), np.asarray(sigmas, float)
    is_len = np.asarray(is_length, dtype=bool)
    groups = [(m, lab) for m, lab in ((is_len, "length error (µm)"),
                                      (~is_len, "angle error (mdeg)")) if m.any()]  # fmt: skip
    heights = [max(int(m.sum()), 1) for m, _ in groups] or [1]
    fig = _figure(8.6, 1.0 + 0.28 * sum(heights) + 0.6 * len(groups))
    axes = fig.subplots(len(groups) or 1, 1, squeeze=False, height_ratios=heights).ravel()
    for ax, (mask, label) in zip(axes, groups, strict=False):
        idx = np.flatnonzero(mask)
        y = np.arange(len(idx))[::-1]
        ax.axvline(0.0, color="black", linewidth=0.8)
        ax.errorbar(v[idx], y, xerr=1.96 * s[idx], fmt="o", color=AFTER, ecolor=AFTER,
                    markersize=4, capsize=3, label="estimate ± 1.96 σ")  # fmt: skip
        if truth is not None:
            t = np.asarray(truth, float)[idx]
            ok = np.isfinite(t)
            if ok.any():
                ax.plot(t[ok], y[ok], "x", color=OUTLIER, markersize=7, mew=2, label="truth")
        ax.set_yticks(y, [names[i] for i in idx], fontsize=8)
        ax.set_ylim(-0.7, len(idx) - 0.3)
        ax.set_xlabel(label, fontsize=9)
        _style(ax)
    if groups:
        axes[0].legend(fontsize=8, frameon=False, loc="lower center", bbox_to_anchor=(0.5, 1.0),
                       ncol=2)  # fmt: skip
    return _png(fig)
