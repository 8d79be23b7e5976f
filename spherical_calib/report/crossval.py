"""The cross-validation report: one self-contained HTML page from a
:class:`~spherical_calib.validation.crossval.CrossValidation`.

The calibration report's page (the same ``base.html.j2``, style sheet and macros, plots
embedded as base64 PNGs): the figures over folds (mean ± sd, against the nominal model), each
fold's figures, and every held-out row's actual error against the σ the fold's calibration
predicted for it. The figures are those of ``crossval --json``: both are read from the same
object.
"""

from __future__ import annotations

import math

import numpy as np

from spherical_calib.report.sections import _card, _figure
from spherical_calib.report.view import fmt
from spherical_calib.validation.crossval import CrossValidation

RAD_TO_DEG = 180.0 / math.pi


def _pm(d: dict | None, scale: float, spec: str) -> str:
    if d is None:
        return "—"
    return f"{d['mean'] * scale:{spec}} ± {d['sd'] * scale:{spec}}"


def build_summary(cv: CrossValidation) -> dict:
    chi = cv.figure("mean_chi2_per_dof")
    n_bad = len(cv.unconverged())
    cards = [
        _card("scheme", "leave-one-out" if cv.leave_one_out else f"{cv.k}-fold"),
        _card("fits", str(len(cv.folds))),
        _card("rows", str(cv.n_rows)),
        _card(
            "fits converged",
            f"{len(cv.folds) - n_bad} of {len(cv.folds)}",
            "warn" if n_bad else "",
        ),
        _card(
            "predictive χ²/6", _pm(chi, 1.0, ".3f"), "" if 0.7 <= chi["mean"] <= 1.5 else "warn"
        ),  # fmt: skip
    ]
    if np.any(np.isfinite(cv.rows_reference_dof())):
        eq = cv.figure("mean_chi2_equivalent_per_dof")
        cards.append(_card("χ²/6 referred to F(6, ν)", _pm(eq, 1.0, ".3f"),
                           "" if 0.7 <= eq["mean"] <= 1.5 else "warn"))  # fmt: skip
    rows = [
        ["position mean (mm)", _pm(cv.figure("position_mean_m"), 1e3, ".3f"),
         _pm(cv.nominal_figure("position_mean_m"), 1e3, ".3f")],
        ["rotation mean (deg)", _pm(cv.figure("rotation_mean_rad"), RAD_TO_DEG, ".4f"),
         _pm(cv.nominal_figure("rotation_mean_rad"), RAD_TO_DEG, ".4f")],
    ]  # fmt: skip
    if cv.is_pointing:
        rows.append(["pointing RMS (arcmin)", _pm(cv.figure("pointing_rms_arcmin"), 1, ".3f"),
                     _pm(cv.nominal_figure("pointing_rms_arcmin"), 1, ".3f")])  # fmt: skip
    return {"cards": cards, "rows": rows, "source": cv.source}


def build_folds(cv: CrossValidation) -> dict:
    rows = []
    for f in cv.folds:
        d = f.figures()
        row = [str(f.repeat + 1), str(f.index + 1), str(len(f.rows)),
               fmt(d["position_mean_m"] * 1e3, ".3f"),
               fmt(d["rotation_mean_rad"] * RAD_TO_DEG, ".4f")]  # fmt: skip
        if cv.is_pointing:
            row.append(fmt(d.get("pointing_rms_arcmin"), ".3f"))
        row.append(fmt(d["mean_chi2_per_dof"], ".3f"))
        row.append(fmt(d["mean_chi2_equivalent_per_dof"], ".3f"))
        row.append("yes" if f.converged else f"no: {f.convergence}")
        rows.append(row)
    columns = ["repeat", "fold", "held out", "position mean (mm)", "rotation mean (deg)"]
    columns += ["pointing RMS (arcmin)"] if cv.is_pointing else []
    return {"columns": columns + ["χ²/6", "χ²/6 referred to F(6, ν)", "converged"], "rows": rows}


def build_predicted(cv: CrossValidation) -> dict:
    from spherical_calib.report import plots

    S = np.concatenate([f.predicted_covariance for f in cv.folds])
    e = np.concatenate([f.residual for f in cv.folds])
    png = plots.predicted_vs_actual(
        np.sqrt(np.trace(S[:, :3, :3], axis1=1, axis2=2)) * 1e3,
        np.linalg.norm(e[:, :3], axis=1) * 1e3,
        np.degrees(np.sqrt(np.trace(S[:, 3:, 3:], axis1=1, axis2=2))),
        np.degrees(np.linalg.norm(e[:, 3:], axis=1)),
    )
    chi = cv.rows_chi2()
    hist = plots.histogram(chi, "held-out row's χ² / 6 (1 on average when honest)")
    return {
        "figures": [
            _figure(png, "Every held-out row's actual error against the σ its fold's calibration "
                    "predicted (the estimate's uncertainty, the device's per-pose error and the "
                    "measurement's noise).", "actual against predicted error"),
            _figure(hist, f"χ²/6 of every held-out row: mean {np.mean(chi):.3f}, median "
                    f"{np.median(chi):.3f} (χ²₆/6 has mean 1, median 0.89).",
                    "histogram of the held-out rows' chi-square"),
        ]
    }  # fmt: skip


SECTIONS = (
    ("crossval_summary", "Held-out figures", build_summary),
    ("crossval_predicted", "Predicted against actual", build_predicted),
    ("crossval_folds", "Folds", build_folds),
)


def build_crossval_report(cv: CrossValidation, title: str | None = None) -> str:
    """The cross-validation report as a single self-contained HTML page."""
    import markupsafe

    import spherical_calib
    from spherical_calib.report.html import _css, _environment

    env = _environment()
    rendered = []
    for anchor, heading, build in SECTIONS:
        html = markupsafe.Markup(env.get_template(f"{anchor}.html.j2").render(d=build(cv)))
        rendered.append({"anchor": anchor, "title": heading, "note": None, "html": html})
    scheme = "leave-one-out" if cv.leave_one_out else f"{cv.k}-fold, spread over joint space"
    return env.get_template("base.html.j2").render(
        title=title or "Cross-validation",
        subtitle=f"How well the calibration predicts rows it never saw: {scheme}, "
        f"{len(cv.folds)} fits of {cv.n_rows} rows ({cv.source}).",
        css=_css(),
        sections=rendered,
        version=spherical_calib.__version__,
    )


__all__ = ["SECTIONS", "build_crossval_report"]
