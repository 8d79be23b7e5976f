"""The comparison report's figures, as PNG bytes (the calibration report's style and helpers).

Like :mod:`.plots`: plain arrays in (display units where the argument name says so), one
Agg-backed :class:`~matplotlib.figure.Figure` per call, never ``pyplot``; matplotlib is
imported inside the functions.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from spherical_calib.report.plots import AFTER, BEFORE, OUTLIER, WEAK, _figure, _png, _style


def z_chart(names: Sequence[str], z: np.ndarray, w: np.ndarray, threshold: float) -> bytes:
    """Horizontal bars of the z-scores (largest first, on top), Baarda's w as markers.

    Args:
        names: Parameter names, in the order of z (largest |z| first). Length P.
        z: Marginal z-scores. Shape (P,). w: single-change statistics. Shape (P,).
        threshold: |z| drawn as dashed lines (the two-sided 99.9% point of N(0, 1)).

    Returns:
        PNG bytes.
    """
    z, w = np.asarray(z, float), np.asarray(w, float)
    n = len(names)
    fig = _figure(8.6, 1.0 + 0.3 * max(n, 1))
    ax = fig.add_subplot()
    y = np.arange(n)[::-1]
    colors = [OUTLIER if abs(v) > threshold else AFTER for v in z]
    ax.barh(y, z, color=colors, height=0.6, label="z = difference / σ")
    ax.plot(w, y, "d", color="black", markersize=5, label="w (single-change statistic)")
    for s in (-threshold, threshold):
        ax.axvline(s, color=WEAK, linestyle="--", linewidth=1)
    ax.axvline(0.0, color="black", linewidth=0.8)
    ax.set_yticks(y, list(names), fontsize=8)
    ax.set_ylim(-0.7, n - 0.3)
    ax.set_xlabel(
        f"standard deviations (dashed: ±{threshold:.2f}, 99.9% for one parameter)", fontsize=9
    )
    ax.legend(fontsize=8, frameon=False, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=2)
    _style(ax)
    return _png(fig)


def band_profile(
    difference: np.ndarray,
    sigma: np.ndarray,
    claimed_a: np.ndarray,
    claimed_b: np.ndarray,
    ylabel: str,
    labels: tuple[str, str] = ("A", "B"),
    band_sigmas: float = 2.0,
    tolerance: float | None = None,
) -> bytes:
    """A difference over the grid points against its band and the claimed accuracies.

    The points are sorted by their band so that the band reads as one rising curve.

    Args:
        difference: The difference's size at each grid point, display units. Shape (G,).
        sigma: Its standard deviation under "no change". Shape (G,).
        claimed_a, claimed_b: Each result's own accuracy there (NaN: none). Shape (G,).
        ylabel: Axis label with its unit. labels: the two results' names.
        band_sigmas: The band's half width in sigmas. tolerance: drawn as a line if given.

    Returns:
        PNG bytes.
    """
    order = np.argsort(sigma, kind="stable")
    x = np.arange(1, len(order) + 1)
    fig = _figure(8.6, 3.4)
    ax = fig.add_subplot()
    ax.fill_between(
        x,
        0.0,
        band_sigmas * np.asarray(sigma)[order],
        color=AFTER,
        alpha=0.15,
        linewidth=0,
        label=f"{band_sigmas:g} σ band (no change)",
    )
    for c, lab, style in ((claimed_a, labels[0], "-"), (claimed_b, labels[1], "--")):
        c = np.asarray(c, float)[order]
        if np.isfinite(c).any():
            ax.plot(x, c, style, color=BEFORE, linewidth=1.4, label=f"claimed 1σ of {lab}")
    ax.plot(x, np.asarray(difference)[order], "o", color=AFTER, markersize=3, label="difference")
    if tolerance is not None:
        ax.axhline(tolerance, color=OUTLIER, linestyle=":", linewidth=1.5, label="tolerance")
    ax.set_xlabel("grid point (sorted by the band)", fontsize=9)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.set_ylim(bottom=0.0)
    ax.legend(fontsize=8, frameon=False, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=3)
    _style(ax)
    return _png(fig)


def trends(
    names: Sequence[str],
    values: np.ndarray,
    sigmas: np.ndarray,
    is_length: Sequence[bool],
    labels: Sequence[str],
) -> bytes:
    """Each parameter's estimate over the series, ±1.96 σ error bars, one panel each.

    Args:
        names: Parameter names, length P. values, sigmas: display units (µm, mdeg), NaN
            where held. Shape (K, P). is_length: per parameter. labels: the K results.

    Returns:
        PNG bytes.
    """
    v, s = np.asarray(values, float), np.asarray(sigmas, float)
    P, K = len(names), v.shape[0]
    cols = 4 if P > 4 else max(P, 1)
    rows = (P + cols - 1) // cols
    fig = _figure(8.6, 0.6 + 2.0 * rows)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    x = np.arange(K)
    for j, ax in enumerate(axes):
        if j >= P:
            ax.set_visible(False)
            continue
        ok = np.isfinite(v[:, j])
        ax.errorbar(
            x[ok],
            v[ok, j],
            yerr=1.96 * s[ok, j],
            fmt="o-",
            color=AFTER,
            ecolor=AFTER,
            markersize=4,
            capsize=3,
            linewidth=1,
        )
        ax.set_title(f"{names[j]} ({'µm' if is_length[j] else 'mdeg'})", fontsize=9, loc="left")
        ax.set_xticks(x, [str(k + 1) for k in x], fontsize=8)
        _style(ax)
        ax.tick_params(labelsize=8)
    fig.supxlabel("result (1 = " + labels[0] + ", in the series' order)", fontsize=9)
    return _png(fig)


__all__ = ["band_profile", "trends", "z_chart"]
