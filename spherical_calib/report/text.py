"""Readable text summaries of calibration results (value ± sigma in µm and millidegrees)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from spherical_calib.kinematics.geometry import IS_LENGTH, PARAMETER_NAMES


def format_value(value: float, is_length: bool, sigma: float | None = None) -> str:
    """'+123.4 ± 5.6 µm' for lengths (m in), '+12.345 ± 0.678 mdeg' for angles (rad in)."""
    if is_length:
        v, unit, fmt = value * 1e6, "µm", "{:+9.2f}"
        s = None if sigma is None else sigma * 1e6
    else:
        v, unit, fmt = math.degrees(value) * 1e3, "mdeg", "{:+9.3f}"
        s = None if sigma is None else math.degrees(sigma) * 1e3
    text = fmt.format(v)
    if s is not None:
        text += " ± " + fmt.format(s).replace("+", "").strip().rjust(8)
    return f"{text} {unit:<4}"


def parameter_table(
    columns: Sequence[tuple[str, np.ndarray, np.ndarray | None]], fixed: Sequence[str] = ()
) -> str:
    """A table of the 14 errors: one (title, values (14,), sigmas (14,) or None) per column."""
    widths = [max(len(t), 30 if s is not None else 16) for t, _, s in columns]
    head = f"{'parameter':<10}" + "".join(
        f"  {t:>{w}}" for (t, _, _), w in zip(columns, widths, strict=True)
    )
    lines = [head, "-" * len(head)]
    for k, name in enumerate(PARAMETER_NAMES):
        cells = []
        for (_, vals, sig), w in zip(columns, widths, strict=True):
            cell = format_value(vals[k], IS_LENGTH[k], None if sig is None else sig[k])
            cells.append(f"  {cell:>{w}}")
        tag = "  (fixed)" if name in fixed else ""
        lines.append(f"{name:<10}" + "".join(cells) + tag)
    return "\n".join(lines)


def result_summary(result, title: str | None = None, images: Sequence[str] | None = None) -> str:
    """The summary the calibrate command prints."""
    info = result.info
    head = title or f"Calibration ({result.method})"
    state = "converged" if result.converged else "DID NOT CONVERGE"
    lines = [
        f"{head}: {state} after {result.iterations} iterations on "
        f"{info.get('n_observations', '?')} observations",
        f"  noise: {info.get('noise', '?')}; robust kernel: {result.robust}",
        "",
        parameter_table([("estimate ± sigma", result.errors.vector, result.sigma)], result.fixed),
        "",
    ]
    b, a = result.residuals_before, result.residuals_after
    inl = np.setdiff1d(np.arange(len(a.r)), result.outliers)
    lines += [
        f"{'residuals (RMS over inliers)':<30} {'before':>12} {'after':>12}",
        f"{'  position':<30} {b.rms_position_um(inl):9.2f} µm {a.rms_position_um(inl):9.2f} µm",
        f"{'  rotation':<30} {b.rms_rotation_arcsec(inl):7.2f} arcsec "
        f"{a.rms_rotation_arcsec(inl):6.2f} arcsec",
    ]
    if "chi2_per_dof" in info:
        lines.append(
            f"  chi2 / dof after: {info['chi2_per_dof']:.3f} (1 when the noise model fits)"
        )
    if result.outliers:
        where = [
            f"row {i + 1}" + (f" ({images[i]})" if images is not None else "")
            for i in result.outliers
        ]
        lines.append(f"  outliers ({len(where)}): " + ", ".join(where))
    else:
        lines.append("  outliers: none")
    return "\n".join(lines)
