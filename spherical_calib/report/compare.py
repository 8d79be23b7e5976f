"""The comparison report: one self-contained HTML page from a :class:`~spherical_calib.comparison.
Comparison` or :class:`~spherical_calib.comparison.Series`.

It is the calibration report's page (the same ``base.html.j2``, style sheet and macros, plots
embedded as base64 PNGs, nothing fetched), with the sections of a comparison: the verdicts, the
block tests, the parameters sorted by |z|, the two poses, the device's difference over its
workspace against its band and the accuracy each result claims, and for a series the trends
and the consecutive tests. The figures are those of ``compare --json``: both are read from the
same object.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from spherical_calib.comparison import (
    BAND_SIGMAS,
    CONFIDENCE,
    RAD_TO_ARCMIN,
    RANK_RTOL,
    Comparison,
    Quantity,
    Series,
)
from spherical_calib.report.sections import Note, _card, _cell, _figure
from spherical_calib.report.view import dfmt, fmt

RAD_TO_ARCSEC = RAD_TO_ARCMIN * 60.0
#: Two-sided 99.9% point of N(0, 1): the |z| flagged for one parameter.
Z_999 = 3.2905


def _verdict_cell(changed: bool, yes: str = "changed", no: str = "consistent") -> dict:
    return _cell(yes, "bad") if changed else _cell(no, "good")


def _scale(q: Quantity) -> tuple[float, str]:
    return (1e6, "µm") if q.is_length else (RAD_TO_ARCMIN, "arcmin")


# ---- sections -----------------------------------------------------------------------------------
def build_summary(c: Comparison, series: Series | None) -> dict:
    dev = c.tests["device"]
    top = c.top
    cards = [
        _card("device" if dev.n else "poses", top.verdict, "bad" if top.changed else "good"),
        _card("χ² / dof", f"{top.chi2:.2f} / {top.dof}"),
        _card("p-value", fmt(top.p_value, ".3g")),
        _card("camera moved", *(("yes", "bad") if c.camera_moved else ("no", "good"))),
        _card("target moved", *(("yes", "bad") if c.target_moved else ("no", "good"))),
        _card("mechanism", c.mechanism_name),
    ]
    for t in c.tolerances:
        cls = {"matters": "bad", "does not matter": "good"}.get(t.verdict, "warn")
        cards.append(_card(f"tolerance ({t.quantity})", t.verdict, cls))
    results = series.results if series is not None else (c.a, c.b)
    rows = [
        [
            str(k + 1),
            r.label,
            r.method,
            _cell("yes", "good") if r.converged else _cell("no", "bad"),
            str(r.n_observations) if r.n_observations is not None else "—",
            r.noise or "—",
            r.timestamp or "—",
        ]
        for k, r in enumerate(results)
    ]
    return {
        "cards": cards,
        "interpretation": c.interpretation,
        "tested": c.tested,
        "results": rows,
        "pair": f"{c.a.label} → {c.b.label}",
        "series": series is not None,
        "order": series.order if series is not None else None,
        "confidence": f"{100 * CONFIDENCE:g}%",
    }


def build_tests(c: Comparison, series: Series | None) -> dict:
    names = {
        "device": "device parameters (marginal)",
        "all": "all differences jointly",
    } | {p.name: p.name for p in c.poses}
    rows = [
        [
            names[t.name],
            str(t.n),
            str(t.dof),
            fmt(t.chi2, ".3f"),
            fmt(t.p_value, ".3g"),
            _verdict_cell(t.changed) if t.n else "—",
        ]
        for t in c.tests.values()
    ]
    return {"rows": rows, "rtol": f"{RANK_RTOL:g}", "confidence": f"{100 * CONFIDENCE:g}%"}


def build_parameters(c: Comparison, series: Series | None) -> dict | Note:
    if not c.parameters:
        return Note("No error parameter is estimated in both results.")
    from spherical_calib.report import compare_plots

    rows = []
    for p in c.parameters:
        z_cls = "bad" if abs(p.z) > Z_999 else ""
        rows.append(
            [
                p.name,
                "µm" if p.is_length else "mdeg",
                f"{dfmt(p.a, p.is_length)} ± {dfmt(p.sigma_a, p.is_length, False)}",
                f"{dfmt(p.b, p.is_length)} ± {dfmt(p.sigma_b, p.is_length, False)}",
                dfmt(p.difference, p.is_length),
                dfmt(p.sigma, p.is_length, False),
                _cell(f"{p.z:+.2f}", z_cls),
                f"{p.w:+.2f}",
            ]
        )
    png = compare_plots.z_chart(
        [p.name for p in c.parameters],
        [p.z for p in c.parameters],
        [p.w for p in c.parameters],
        Z_999,
    )
    sc, rest = c.single_change, c.single_change_rest()
    single = None
    if sc is not None:
        single = {
            "name": sc.name,
            "size": dfmt(sc.single_change, sc.is_length),
            "sigma": dfmt(sc.single_change_sigma, sc.is_length, False),
            "unit": "µm" if sc.is_length else "mdeg",
            "w": f"{sc.w:+.2f}",
            "rest": None
            if rest is None
            else f"χ² = {rest.chi2:.2f} on {rest.dof} dof, p = {rest.p_value:.3g}",
            "explains": rest is not None and not rest.changed,
        }
    held = [[n, r] for n, r in c.not_compared.items()]
    return {
        "rows": rows,
        "a": c.a.label,
        "b": c.b.label,
        "single": single,
        "held": held,
        "figure": _figure(
            png,
            "z of each parameter's difference (bars; red beyond the 99.9% "
            "point for one parameter) and Baarda's single-change statistic w "
            "(diamonds).",
            "z-scores of the parameter differences",
        ),
        "changed": c.tests["device"].changed,
    }


def build_poses(c: Comparison, series: Series | None) -> dict:
    from spherical_calib.report.text import unit_for

    rows = []
    for p in c.poses:
        d, s = p.difference, p.sigma
        # each pose's unit chosen by its size (a turn of 179° reads in degrees, not arcsec)
        kt, ut = unit_for(max(np.max(np.abs(d[:3])), np.max(s[:3])), True)
        kr, ur = unit_for(max(np.max(np.abs(d[3:])), np.max(s[3:])), False)
        rows.append(
            {
                "name": p.name,
                "d": [f"{v * kt:+.4g} {ut}" for v in d[:3]]
                + [f"{v * kr:+.4g} {ur}" for v in d[3:]],
                "s": [f"{v * kt:.3g} {ut}" for v in s[:3]] + [f"{v * kr:.3g} {ur}" for v in s[3:]],
                "z": [_cell(f"{v:+.2f}", "bad" if abs(v) > Z_999 else "") for v in d / s],
                "test": f"χ² = {p.test.chi2:.2f} on {p.test.dof} dof, p = {p.test.p_value:.3g}",
                "verdict": _verdict_cell(p.test.changed, "moved", "consistent"),
            }
        )
    return {"rows": rows, "a": c.a.label, "b": c.b.label}


def build_workspace(c: Comparison, series: Series | None) -> dict | Note:
    ws = c.workspace
    if ws is None:
        return Note(
            f"This device has no parameters: its difference is that of {c.poses[0].name} and "
            f"{c.poses[1].name} (above)."
        )
    from spherical_calib.report import compare_plots, plots

    tol = {t.quantity: t for t in c.tolerances}
    rows, figures = [], []
    for q in ws.quantities:
        k, u = _scale(q)
        s = q.summary()
        t = tol.get(q.name)
        rows.append(
            [
                f"{q.name} ({u})",
                fmt(s["largest"] * k, ".4g"),
                fmt(s["rms"] * k, ".4g"),
                fmt(s["largest_band"] * k, ".4g"),
                f"{s['outside_band']} of {s['points']}",
                fmt(s["rms_claimed_a"] * k, ".4g"),
                fmt(s["rms_claimed_b"] * k, ".4g"),
                "—"
                if t is None
                else _cell(
                    f"{t.tolerance * k:.4g}: {t.verdict}",
                    {"matters": "bad", "does not matter": "good"}.get(t.verdict, "warn"),
                ),
            ]
        )
    for q in ws.quantities:
        k, u = _scale(q)
        t = tol.get(q.name)
        png = compare_plots.band_profile(
            q.difference * k,
            q.sigma * k,
            q.claimed_a * k,
            q.claimed_b * k,
            f"{q.name} difference ({u})",
            (c.a.label, c.b.label),
            BAND_SIGMAS,
            None if t is None else t.tolerance * k,
        )
        figures.append(
            _figure(
                png,
                f"The {q.name} difference at each grid point (dots) against "
                f"its {BAND_SIGMAS:g} σ band under 'no change' (shaded) and the "
                f"accuracy each result claims (grey lines), in {u}.",
                f"{q.name} difference against its band",
            )
        )
    # The map: of the quantity that stands out most against its band.
    with np.errstate(divide="ignore", invalid="ignore"):
        main = max(ws.quantities, key=lambda q: float(np.nanmax(q.difference / q.sigma)))
        ratio = main.difference / main.sigma
    k, u = _scale(main)
    # No map of a difference that is the same everywhere (it would show rounding only).
    varies = np.ptp(main.difference) > 1e-6 * np.max(np.abs(main.difference))
    if ws.joints.shape[1] == 2 and varies:
        from spherical_calib.report.view import joint_display

        j1, u1 = joint_display(ws.joints[:, 0], bool(ws.joint_is_angle[0]))
        j2, u2 = joint_display(ws.joints[:, 1], bool(ws.joint_is_angle[1]))
        png = plots.workspace_maps(
            j1,
            j2,
            [
                (f"{main.name} difference", main.difference * k, u),
                ("difference / σ (no change)", ratio, "σ"),
            ],
            xlabel=f"{ws.joint_names[0]} ({u1})",
            ylabel=f"{ws.joint_names[1]} ({u2})",
        )
        figures.append(
            _figure(
                png,
                f"The {main.name} difference over the joint grid, and the "
                "same in units of its standard deviation.",
                f"map of the {main.name} difference",
            )
        )
    return {
        "rows": rows,
        "figures": figures,
        "band": f"{BAND_SIGMAS:g}",
        "pointing": ws.get("pointing") is not None,
        "points": int(ws.joints.shape[0]),
    }


def build_series(c: Comparison, series: Series | None) -> dict | Note:
    if series is None:
        return Note("Two results: no series.")
    from spherical_calib.report import compare_plots

    rows = [
        [
            f"{x.a.label} → {x.b.label}",
            fmt(x.top.chi2, ".2f"),
            str(x.top.dof),
            fmt(x.top.p_value, ".3g"),
            _verdict_cell(x.top.changed),
            _verdict_cell(x.camera_moved, "moved", "no"),
            _verdict_cell(x.target_moved, "moved", "no"),
            ", ".join(p.name for p in x.parameters[:2]) or "—",
        ]
        for x in series.consecutive
    ]
    free = [j for j in range(len(series.names)) if np.isfinite(series.values[:, j]).any()]
    scale = np.where(series.is_length, 1e6, math.degrees(1.0) * 1e3)
    png = compare_plots.trends(
        [series.names[j] for j in free],
        (series.values * scale)[:, free],
        (series.sigma * scale)[:, free],
        [bool(series.is_length[j]) for j in free],
        [r.label for r in series.results],
    )
    return {
        "rows": rows,
        "figure": _figure(
            png,
            "Each parameter's estimate in the series' order, with ±1.96 σ error bars (µm or mdeg).",
            "parameter trends",
        ),
        "order": series.order,
        "labels": [f"{k + 1}: {r.label}" for k, r in enumerate(series.results)],
    }


SECTIONS: tuple[tuple[str, str, Callable], ...] = (
    ("compare_summary", "Summary", build_summary),
    ("compare_tests", "Tests", build_tests),
    ("compare_parameters", "Parameters, largest z first", build_parameters),
    ("compare_poses", "Camera and target poses", build_poses),
    ("compare_workspace", "Over the workspace", build_workspace),
    ("compare_series", "Series", build_series),
    ("compare_method", "How it is computed", lambda c, s: {}),
)


def build_compare_report(obj: Comparison | Series, title: str | None = None) -> str:
    """The comparison report as a single self-contained HTML page.

    Args:
        obj: Two results compared, or a series (whose first-against-last comparison heads
            the page).
        title: Page title.

    Returns:
        The HTML text (plots as base64 PNGs, inline CSS).
    """
    import markupsafe

    import spherical_calib
    from spherical_calib.report.html import _css, _environment

    series = obj if isinstance(obj, Series) else None
    c = obj.overall if series is not None else obj
    env = _environment()
    rendered = []
    for anchor, heading, build in SECTIONS:
        if anchor == "compare_series" and series is None:
            continue
        data = build(c, series)
        note = data.text if isinstance(data, Note) else None
        html = (
            None
            if note
            else markupsafe.Markup(env.get_template(f"{anchor}.html.j2").render(d=data))
        )
        rendered.append({"anchor": anchor, "title": heading, "note": note, "html": html})
    what = f"a series of {len(series.results)} calibrations" if series else "two calibrations"
    return env.get_template("base.html.j2").render(
        title=title or f"Comparison — {c.a.label} → {c.b.label}",
        subtitle=f"Has the {c.mechanism_name} changed? {what.capitalize()} compared against "
        f"their stated uncertainty ({c.a.label} → {c.b.label}"
        + (", first against last" if series else "")
        + ").",
        css=_css(),
        sections=rendered,
        version=spherical_calib.__version__,
    )


__all__ = ["SECTIONS", "build_compare_report"]
