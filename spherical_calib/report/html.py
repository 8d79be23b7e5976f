"""The calibration report: one self-contained HTML file built from a result.json dict.

The report answers "how good is my device now, and how sure are we": the estimated errors with
their uncertainty in units a person reads (µm, millidegrees), how the unknowns are correlated
and which combinations the poses hardly determine, the residuals before and after, the
outliers with their pictures, and, where the result carries them, the comparison of methods,
the measurement system and the validation on held-out poses.

Plots are embedded as base64 PNGs and the style sheet is inline, so the file opens anywhere
without a network. Sections whose data are absent are kept in the table of contents with a
short note saying what is missing.

Keys read, beyond SPEC §2.3 (all optional)::

    info.n_observations, info.noise, info.chi2_per_dof, info.time_solve_s,
    info.time_marginals_s, info.outlier_threshold_chi2_6, info.rows.{q1, q5, image},
    info.identifiability.{singular_values, condition_number, rank, weakest, scaling},
    residuals.{before, after}.{rms_position_um, rms_rotation_arcsec,
                               per_row.{position_um, rotation_arcsec, mahalanobis2}},
    robust, input, fixed, error_parameters.*.prior_sigma,
    truth.error_parameters.{name: value},
    comparison (a second result dict), measurement, validation  (see build_report)
"""

from __future__ import annotations

import base64
import html
import logging
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spherical_calib.kinematics.geometry import IS_LENGTH, PARAMETER_NAMES
from spherical_calib.report.text import format_value

log = logging.getLogger(__name__)

_IS_LENGTH = dict(zip(PARAMETER_NAMES, (bool(v) for v in IS_LENGTH), strict=True))
#: Strongest correlation pairs annotated in the heat map and listed below it.
N_STRONGEST = 10
#: |z| above which an estimate is flagged against the truth.
Z_FLAG = 3.0

CSS = """
:root { --fg: #1f2933; --muted: #616e7c; --line: #d9dee3; --accent: #1f6fb2;
        --bad: #c62828; --good: #2e7d32; --warn: #b26a00; --bg-alt: #f5f7fa; }
* { box-sizing: border-box; }
body { font-family: -apple-system, "Segoe UI", "DejaVu Sans", Helvetica, Arial, sans-serif;
       color: var(--fg); margin: 0; background: #fff; line-height: 1.45; font-size: 15px; }
main { max-width: 960px; margin: 0 auto; padding: 24px 28px 48px; }
h1 { font-size: 26px; margin: 0 0 4px; }
h2 { font-size: 20px; margin: 36px 0 10px; padding-top: 8px; border-top: 2px solid var(--line); }
h3 { font-size: 16px; margin: 18px 0 6px; }
p { margin: 6px 0 10px; }
.sub { color: var(--muted); margin-bottom: 16px; }
.note { color: var(--muted); font-style: italic; background: var(--bg-alt);
        padding: 8px 12px; border-left: 3px solid var(--line); }
.warn { color: var(--warn); }
.bad { color: var(--bad); font-weight: 600; }
.good { color: var(--good); font-weight: 600; }
nav.toc { background: var(--bg-alt); padding: 10px 18px; border-radius: 6px; margin: 12px 0; }
nav.toc ol { margin: 4px 0; padding-left: 22px; columns: 2; }
nav.toc a { color: var(--accent); text-decoration: none; }
.cards { display: grid; grid-template-columns: repeat(auto-fill, minmax(170px, 1fr));
         gap: 8px; margin: 12px 0; }
.card { border: 1px solid var(--line); border-radius: 6px; padding: 6px 10px; }
.card .k { color: var(--muted); font-size: 12px; }
.card .v { font-size: 16px; font-weight: 600; overflow-wrap: anywhere; }
.scroll { overflow-x: auto; }
table { border-collapse: collapse; margin: 8px 0 12px; font-size: 13.5px; }
th, td { padding: 3px 9px; border-bottom: 1px solid var(--line); text-align: left;
         vertical-align: top; }
th { background: var(--bg-alt); font-weight: 600; white-space: nowrap; }
tbody tr:nth-child(even) td { background: #fafbfc; }
td.n, th.n { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
.name { font-family: "DejaVu Sans Mono", Menlo, Consolas, monospace; font-size: 12.5px; }
tr.outlier td { background: #fdecea !important; }
figure { margin: 10px 0 18px; }
figure img { max-width: 100%; height: auto; display: block; border: 1px solid var(--line); }
figcaption { color: var(--muted); font-size: 13px; margin-top: 4px; }
footer { color: var(--muted); font-size: 12px; margin-top: 40px; }
"""


# --------------------------------------------------------------------------- small helpers


def _esc(x: object) -> str:
    return html.escape(str(x), quote=True)


def _f(x: object) -> float:
    """A JSON number as float; None (a NaN written as null) and junk become NaN."""
    try:
        return float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


def _fmt(x: object, spec: str = ".3g", missing: str = "—") -> str:
    v = _f(x)
    return missing if not math.isfinite(v) else format(v, spec)


def _arr(x: object) -> np.ndarray:
    """A JSON list of numbers (None -> NaN) as a float array."""
    return np.array([_f(v) for v in (x or [])], dtype=float)


def _rms(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def _note(text: str) -> str:
    return f'<p class="note">{_esc(text)}</p>'


def _figure(png: bytes, caption: str, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (
        f'<figure><img src="data:image/png;base64,{data}" alt="{_esc(alt)}">'
        f"<figcaption>{caption}</figcaption></figure>"
    )


def _table(
    header: Sequence[str],
    rows: Sequence[Sequence[str]],
    kinds: str | None = None,
    row_classes: Sequence[str] | None = None,
) -> str:
    """An HTML table; cells are given already escaped (they may hold markup).

    Args:
        header: Column titles (escaped).
        rows: Cells (escaped).
        kinds: One letter per column: ``t`` text, ``n`` number (right-aligned), ``m`` a name
            (monospace). Default all text.
        row_classes: CSS class per row ("" for none).
    """
    kinds = kinds or "t" * len(header)
    css = {"t": "", "n": ' class="n"', "m": ' class="name"'}
    cls = [css[k] for k in kinds]
    head = "".join(
        f"<th{c}>{h}</th>" for h, c in zip(header, [css["n" if k == "n" else "t"] for k in kinds],
                                           strict=True)
    )  # fmt: skip
    body = []
    for k, row in enumerate(rows):
        rc = f' class="{row_classes[k]}"' if row_classes and row_classes[k] else ""
        cells = "".join(f"<td{c}>{v}</td>" for v, c in zip(row, cls, strict=True))
        body.append(f"<tr{rc}>{cells}</tr>")
    return (
        f'<div class="scroll"><table><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table></div>"
    )


def _cards(items: Sequence[tuple[str, str]]) -> str:
    return (
        '<div class="cards">'
        + "".join(
            f'<div class="card"><div class="k">{k}</div><div class="v">{v}</div></div>'
            for k, v in items
        )  # fmt: skip
        + "</div>"
    )


def _is_length(name: str, entry: dict | None = None) -> bool:
    if name in _IS_LENGTH:
        return _IS_LENGTH[name]
    if entry and "unit" in entry:
        return entry["unit"] == "m"
    return name.rsplit(".", 1)[-1].startswith("t")  # pose tangents: tx, ty, tz vs rx, ry, rz


def _display(value_si: float, is_length: bool) -> float:
    """SI (m, rad) to the report's units (µm, mdeg), as :func:`format_value` shows them."""
    return value_si * 1e6 if is_length else math.degrees(value_si) * 1e3


def _unit(is_length: bool) -> str:
    return "µm" if is_length else "mdeg"


def _dfmt(value_si: float, is_length: bool, signed: bool = True) -> str:
    """A value in display units with format_value's precision (2 decimals µm, 3 mdeg)."""
    v = _display(value_si, is_length)
    if not math.isfinite(v):
        return "—"
    return format(v, ("+" if signed else "") + (".2f" if is_length else ".3f"))


def _fv(value: float, is_length: bool, sigma: float | None = None) -> str:
    """:func:`format_value`, with its column padding collapsed for HTML."""
    if not math.isfinite(value):
        return "—"
    if sigma is not None and not math.isfinite(sigma):
        sigma = None
    return " ".join(format_value(value, is_length, sigma).split())


def _params(result: dict) -> list[tuple[str, dict]]:
    """(name, entry) of the error parameters, SPEC order first."""
    params = result.get("error_parameters") or {}
    names = [n for n in PARAMETER_NAMES if n in params] + [
        n for n in params if n not in PARAMETER_NAMES
    ]
    return [(n, params[n] if isinstance(params[n], dict) else {"value": params[n]}) for n in names]


def _truth(result: dict) -> dict[str, float]:
    t = (result.get("truth") or {}).get("error_parameters") or {}
    return {k: _f(v["value"] if isinstance(v, dict) else v) for k, v in t.items()}


def _time_s(result: dict) -> float:
    info = result.get("info") or {}
    if "time_s" in result:
        return _f(result["time_s"])
    parts = [_f(info[k]) for k in ("time_solve_s", "time_marginals_s") if k in info]
    return float(sum(parts)) if parts else math.nan


def _n_rows(result: dict) -> int | None:
    info = result.get("info") or {}
    if "n_observations" in info:
        return int(info["n_observations"])
    per_row = ((result.get("residuals") or {}).get("after") or {}).get("per_row") or {}
    if "position_um" in per_row:
        return len(per_row["position_um"])
    return None


def _per_row(result: dict, which: str, key: str) -> np.ndarray | None:
    per_row = ((result.get("residuals") or {}).get(which) or {}).get("per_row") or {}
    return _arr(per_row[key]) if key in per_row else None


def _outliers(result: dict) -> list[int]:
    return [int(i) for i in (result.get("outliers") or [])]


def _yes_no(flag: object) -> str:
    if flag is None:
        return "—"
    return '<span class="good">yes</span>' if flag else '<span class="bad">no</span>'


def _method(result: dict) -> str:
    return str(result.get("method", "?"))


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class _Context:
    result: dict
    comparison: dict | None


def _section_summary(ctx: _Context) -> str:
    r = ctx.result
    info = r.get("info") or {}
    res = r.get("residuals") or {}
    conv_html = _yes_no(r.get("converged"))
    n = _n_rows(r)
    n_out = len(_outliers(r))
    chi2 = _f(info.get("chi2_per_dof"))
    chi2_html = _fmt(chi2, ".3f")
    if math.isfinite(chi2) and not 0.5 < chi2 < 2.0:
        chi2_html = f'<span class="warn">{chi2_html}</span>'

    def before_after(key: str, unit: str) -> str:
        b = _f((res.get("before") or {}).get(key))
        a = _f((res.get("after") or {}).get(key))
        return f"{_fmt(b, '.4g')} → {_fmt(a, '.4g')} {unit}"

    cards = [
        ("method", _esc(_method(r))),
        ("converged", conv_html),
        ("iterations", _esc(r.get("iterations", "—"))),
        ("observations", _esc(n if n is not None else "—")),
        ("outliers", _esc(n_out)),
        ("noise assumption", _esc(info.get("noise", "—"))),
        ("robust kernel", _esc(r.get("robust", "—"))),
        ("χ² / dof (after)", chi2_html),
        ("position RMS", before_after("rms_position_um", "µm")),
        ("rotation RMS", before_after("rms_rotation_arcsec", "arcsec")),
        ("solve time", _esc(_fmt(_time_s(r), ".3g") + " s")),
    ]
    if "input" in r:
        cards.append(("input", _esc(r["input"])))
    text = (
        "<p>Residual RMS figures are over the inlier rows, before (nominal model, poses "
        "re-fitted) → after calibration. χ²/dof near 1 means the residuals match the assumed "
        "measurement noise, so the sigmas below can be taken at face value.</p>"
    )
    return _cards(cards) + text


def _section_parameters(ctx: _Context) -> str:
    r = ctx.result
    params = _params(r)
    if not params:
        return _note("The result has no error_parameters.")
    truth = _truth(r)
    fixed = set(r.get("fixed") or [])
    header = ["parameter", "unit", "estimate", "σ", "95% interval (±1.96σ)"]
    kinds = "mtnnn"
    if truth:
        header += ["true", "z = (est − true)/σ"]
        kinds += "nn"
    rows, classes, zs, all_flags = [], [], [], []
    for name, e in params:
        is_len = _is_length(name, e)
        v, s = _f(e.get("value")), _f(e.get("sigma"))
        is_fixed = bool(e.get("fixed")) or name in fixed
        lo, hi = v - 1.96 * s, v + 1.96 * s
        interval = (
            f"[{_dfmt(lo, is_len)}, {_dfmt(hi, is_len)}]"
            if math.isfinite(s) and s > 0 and not is_fixed
            else "—"
        )
        row = [
            _esc(name),
            _unit(is_len),
            _dfmt(v, is_len),
            _dfmt(s, is_len, signed=False) if not is_fixed else "—",
            interval,
        ]
        cls = ""
        if truth:
            t = truth.get(name, math.nan)
            z = (v - t) / s if math.isfinite(t) and s > 0 and not is_fixed else math.nan
            ztxt = _fmt(z, "+.2f")
            if math.isfinite(z):
                zs.append(z)
                if abs(z) > Z_FLAG:
                    ztxt = f'<span class="bad">{ztxt}</span>'
                    cls = "outlier"
            row += [_dfmt(t, is_len), ztxt]
        flags = []
        if is_fixed:
            flags.append("fixed at 0")
        if "prior_sigma" in e:
            flags.append(f"prior σ {_dfmt(_f(e['prior_sigma']), is_len, signed=False)}")
        all_flags.append(_esc(", ".join(flags)))
        rows.append(row)
        classes.append(cls)
    if any(all_flags):  # a flags column only where something is fixed or has a prior
        header.append("flags")
        kinds += "t"
        rows = [[*row, f] for row, f in zip(rows, all_flags, strict=True)]
    out = _table(header, rows, kinds, classes)
    notes = [
        "Lengths in micrometres (µm), angles in millidegrees (mdeg, 1 mdeg = 3.6 arcsec). "
        "σ is the marginal standard deviation from the joint covariance of all 26 unknowns; "
        "the interval assumes Gaussian errors."
    ]
    if zs:
        z = np.asarray(zs)
        inside = int(np.sum(np.abs(z) < 1.96))
        notes.append(
            f"Against the truth: {inside} of {len(z)} true values lie inside their 95% "
            f"interval; mean z² = {np.mean(z**2):.2f} (≈ 1 when the sigmas are honest)."
            + (
                f" Rows with |z| > {Z_FLAG:g} are highlighted."
                if np.any(np.abs(z) > Z_FLAG)
                else ""
            )  # fmt: skip
        )
    return out + "".join(f"<p>{_esc(t)}</p>" for t in notes)


def _correlation(result: dict) -> tuple[np.ndarray, list[str]] | None:
    cov = result.get("covariance") or {}
    if "matrix" not in cov:
        return None
    C = np.array([[_f(v) for v in row] for row in cov["matrix"]], dtype=float)
    names = list(cov.get("order") or [f"x{k}" for k in range(len(C))])
    if C.ndim != 2 or C.shape[0] != C.shape[1] or C.shape[0] != len(names):
        raise ValueError(f"covariance.matrix {C.shape} does not match order ({len(names)})")
    s = np.sqrt(np.clip(np.diag(C), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        R = C / np.outer(s, s)
    R[~np.isfinite(R)] = np.nan
    R[s == 0, :] = np.nan
    R[:, s == 0] = np.nan
    return R, names


def _strongest(R: np.ndarray, n: int) -> list[tuple[int, int]]:
    iu = np.triu_indices(len(R), k=1)
    vals = np.abs(R[iu])
    ok = np.isfinite(vals)
    order = np.argsort(-np.where(ok, vals, -1.0))[: min(n, int(ok.sum()))]
    return [(int(iu[0][k]), int(iu[1][k])) for k in order]


def _section_correlation(ctx: _Context) -> str:
    from spherical_calib.report import plots

    cr = _correlation(ctx.result)
    if cr is None:
        return _note("The result has no covariance matrix.")
    R, names = cr
    pairs = _strongest(R, N_STRONGEST)
    png = plots.correlation_heatmap(R, names, pairs)
    cap = (
        f"Correlation coefficients of the {len(names)} unknowns (the 14 errors, then the "
        "tangents of T_cam_base and T_M_target: t = translation, r = rotation, body frame), "
        "from the estimate's covariance. Red = positive, blue = negative; grey rows are "
        f"fixed parameters. The {len(pairs)} strongest pairs are outlined in orange and listed "
        "below."
    )
    rows = [
        [_esc(names[i]),
         _esc(names[j]), f"{R[i, j]:+.4f}"]
        for i, j in pairs
    ]  # fmt: skip
    text = (
        "<p>Correlations near ±1 mean the data determine only a combination of the two "
        "(typically an error against a pose component it mimics); each σ alone then looks "
        "large while the combination is well known.</p>"
    )
    return (
        _figure(png, cap, "correlation heat map")
        + "<h3>Strongest correlations</h3>"
        + _table(["unknown", "unknown", "correlation"], rows, "mmn")
        + text
    )


def _combination(terms: Sequence[Sequence[object]]) -> str:
    parts = []
    for k, (name, c) in enumerate(terms):
        c = _f(c)
        sign = "−" if c < 0 else "+"
        lead = ("−" if c < 0 else "") if k == 0 else f" {sign} "
        parts.append(f"{lead}{abs(c):.2f}·<span class='name'>{_esc(name)}</span>")
    return "".join(parts)


def _section_identifiability(ctx: _Context) -> str:
    from spherical_calib.kinematics.identifiability import WEAK_SINGULAR_VALUE
    from spherical_calib.report import plots

    ident = (ctx.result.get("info") or {}).get("identifiability")
    if not ident or "singular_values" not in ident:
        return _note("The result has no identifiability summary (info.identifiability).")
    s = _arr(ident["singular_values"])
    weakest = list(ident.get("weakest") or [])
    png = plots.singular_values_chart(s, WEAK_SINGULAR_VALUE, n_weakest=len(weakest))
    scaling = ident.get("scaling", "lengths in mm, angles in mrad; rows whitened by the noise")
    cap = (
        f"Singular values of the whitened stacked Jacobian over all {len(s)} unknowns "
        f"({_esc(scaling)}), log scale. A singular value s means that combination is "
        f"determined to about 1/s mm or mrad; orange bars (s &lt; {WEAK_SINGULAR_VALUE:g}) are "
        "weak. w1, w2, ... label the combinations named in the table."
    )
    cards = _cards([
        ("condition number", _esc(_fmt(ident.get("condition_number"), ".4g"))),
        ("rank", _esc(f"{ident.get('rank', '—')} of {len(s)}")),
        ("smallest s", _esc(_fmt(np.nanmin(s) if s.size else math.nan, ".3g"))),
    ])  # fmt: skip
    out = cards + _figure(png, cap, "singular values")
    if weakest:
        rows = [
            [f"w{k + 1}", _fmt(c.get("singular_value"), ".3g"),
             _fmt(1.0 / _f(c.get("singular_value")), ".3g"), _combination(c.get("terms") or [])]
            for k, c in enumerate(weakest)
        ]  # fmt: skip
        out += "<h3>Weakest combinations</h3>" + _table(
            ["", "s", "≈ σ (mm or mrad)", "combination (unit vector, terms ≥ 0.15)"],
            rows,
            "tnnt",
        )
        out += (
            "<p>A weak combination that mixes an error with a pose component is an error "
            "the camera cannot tell apart from where the camera or the target sits; more "
            "poses spread over the workspace, or a prior on that error, strengthen it.</p>"
        )
    return out


def _section_residuals(ctx: _Context) -> str:
    from spherical_calib.report import plots

    r = ctx.result
    a_um, a_as = _per_row(r, "after", "position_um"), _per_row(r, "after", "rotation_arcsec")
    if a_um is None or a_as is None:
        return _note("The result has no per-row residuals (residuals.after.per_row).")
    b_um, b_as = _per_row(r, "before", "position_um"), _per_row(r, "before", "rotation_arcsec")
    out = _outliers(r)
    inl = np.setdiff1d(np.arange(len(a_um)), out)
    rows = [
        ["position (µm)", _fmt(_rms(b_um[inl]) if b_um is not None else math.nan, ".4g"),
         _fmt(_rms(a_um[inl]), ".4g"), _fmt(np.max(a_um[inl]) if inl.size else math.nan, ".4g")],
        ["rotation (arcsec)", _fmt(_rms(b_as[inl]) if b_as is not None else math.nan, ".4g"),
         _fmt(_rms(a_as[inl]), ".4g"), _fmt(np.max(a_as[inl]) if inl.size else math.nan, ".4g")],
    ]  # fmt: skip
    table = _table(
        ["residual (inliers)", "RMS before", "RMS after", "max after"], rows,
        "tnnn",
    )  # fmt: skip
    png = plots.residuals_per_pose(b_um, a_um, b_as, a_as, out)
    cap = (
        "Residual of each pose observation: position |t_pred − t_meas| in µm (top) and "
        "rotation angle |Log(R_pred R_measᵀ)| in arcsec (bottom), camera frame, log scale. "
        "Grey: nominal model (errors zero, both poses re-fitted); blue: calibrated model. "
        "Outlier rows are shaded red and crossed."
    )
    return table + _figure(png, cap, "residuals per pose")


def _section_maps(ctx: _Context) -> str:
    from spherical_calib.report import plots

    r = ctx.result
    rows = (r.get("info") or {}).get("rows") or {}
    if "q1" not in rows or "q5" not in rows:
        return _note("The result has no joint readings per row (info.rows.q1, q5).")
    q1, q5 = np.degrees(_arr(rows["q1"])), np.degrees(_arr(rows["q5"]))
    panels = []
    for which, label in (("before", "before calibration"), ("after", "after calibration")):
        for key, unit in (("position_um", "µm"), ("rotation_arcsec", "arcsec")):
            v = _per_row(r, which, key)
            if v is not None and len(v) == len(q1):
                quantity = "position" if key == "position_um" else "rotation"
                panels.append((which, key, (f"{quantity}, {label}", v, f"{quantity} ({unit})")))
    if not panels:
        return _note("The result has no per-row residuals to map.")
    # Position on the first row (before | after), rotation on the second.
    panels.sort(key=lambda p: (p[1] != "position_um", p[0] != "before"))
    png = plots.workspace_maps(q1, q5, [p[2] for p in panels], _outliers(r))
    cap = (
        "Residual of each pose over the workspace of the actuated joints (q1, q5 in degrees): "
        "position in µm and rotation in arcsec, before and after calibration. Each panel has "
        "its own colour scale over the inliers; outliers are black crosses. Structure left "
        "after calibration (a gradient, a corner) would point at an unmodelled effect."
    )
    return _figure(png, cap, "residual maps over the workspace")


def _section_outliers(ctx: _Context) -> str:
    r = ctx.result
    out = _outliers(r)
    info = r.get("info") or {}
    thr = info.get("outlier_threshold_chi2_6")
    corner_level = "picture_chi2" in info
    if corner_level:
        rule = "pixel χ² of its corners above the 99.9% point of χ² with 2M dof (M corners)"
    elif thr is not None:
        rule = (
            f"squared whitened residual above {_fmt(thr, '.4g')} (the 99.9% point of χ² with 6 dof)"
        )
    else:
        rule = "squared whitened residual above the threshold"
    if not out:
        return f"<p>No outliers: no row has a {_esc(rule)}.</p>"
    rows_info = info.get("rows") or {}
    images = rows_info.get("image")
    q1, q5 = _arr(rows_info.get("q1")), _arr(rows_info.get("q5"))
    pos, rot = _per_row(r, "after", "position_um"), _per_row(r, "after", "rotation_arcsec")
    m2 = _arr(info["picture_chi2"]) if corner_level else _per_row(r, "after", "mahalanobis2")
    limit = _arr(info.get("picture_chi2_threshold")) if corner_level else None

    def cell(a: np.ndarray | None, i: int, spec: str) -> str:
        return _fmt(a[i], spec) if a is not None and i < len(a) else "—"

    rows = []
    for i in out:
        img = _esc(images[i]) if images is not None and i < len(images) else "—"
        rows.append([
            str(i + 1), img,
            _fmt(math.degrees(q1[i]), "+.2f") if i < len(q1) else "—",
            _fmt(math.degrees(q5[i]), "+.2f") if i < len(q5) else "—",
            cell(pos, i, ".4g"), cell(rot, i, ".4g"),
            cell(m2, i, ".4g") + (f" / {cell(limit, i, '.4g')}" if limit is not None else ""),
        ])  # fmt: skip
    chi2_head = "pixel χ² / limit" if corner_level else "χ² (whitened)"
    table = _table(
        ["row", "picture", "q1 (deg)", "q5 (deg)", "position (µm)", "rotation (arcsec)",
         chi2_head],
        rows, "nmnnnnn",
    )  # fmt: skip
    kernel = r.get("robust", "none")
    how = (
        f"found under the {_esc(kernel)} kernel and left out of the final Gaussian refit"
        if kernel not in (None, "none")
        else "flagged after the fit (no robust kernel: they did pull the estimate)"
    )
    return (
        f"<p>{len(out)} row(s) with a {_esc(rule)}, {how}. Position and rotation are the pose "
        "residuals of the calibrated model. Rows are 1-based, as in the observations "
        "file.</p>" + table
    )


def _section_comparison(ctx: _Context) -> str:
    r = ctx.result
    other = ctx.comparison if ctx.comparison is not None else r.get("comparison")
    if not other:
        return _note("Only one method was run (no comparison result given).")
    a_name, b_name = _method(r), _method(other)
    if a_name == b_name:
        b_name += " (2)"
    pa, pb = dict(_params(r)), dict(_params(other))
    truth = _truth(r)
    header = ["parameter"] + (["true"] if truth else []) + [a_name, b_name, "Δ", "Δ / σ"]
    header = [_esc(h) for h in header]
    rows = []
    for name, ea in pa.items():
        eb = pb.get(name, {})
        is_len = _is_length(name, ea)
        va, sa, vb, sb = (_f(ea.get("value")), _f(ea.get("sigma")), _f(eb.get("value")),
                          _f(eb.get("sigma")))  # fmt: skip
        d = va - vb
        dz = d / sa if sa > 0 else math.nan
        row = [_esc(name)]
        if truth:
            row.append(_fv(truth.get(name, math.nan), is_len))
        row += [_fv(va, is_len, sa), _fv(vb, is_len, sb), _dfmt(d, is_len), _fmt(dz, "+.2f")]
        rows.append(row)
    table = _table(header, rows, "m" + "n" * (len(header) - 1))

    def rms(res: dict, key: str) -> str:
        return _fmt(((res.get("residuals") or {}).get("after") or {}).get(key), ".4g")

    def info(res: dict, key: str, spec: str) -> str:
        return _fmt((res.get("info") or {}).get(key), spec)

    summary = _table(
        ["", _esc(a_name), _esc(b_name)],
        [
            ["converged", _yes_no(r.get("converged")), _yes_no(other.get("converged"))],
            ["iterations", _esc(r.get("iterations", "—")), _esc(other.get("iterations", "—"))],
            ["time (s)", _fmt(_time_s(r), ".3g"), _fmt(_time_s(other), ".3g")],
            ["χ² / dof", info(r, "chi2_per_dof", ".3f"), info(other, "chi2_per_dof", ".3f")],
            ["position RMS after (µm)", rms(r, "rms_position_um"),
             rms(other, "rms_position_um")],
            ["rotation RMS after (arcsec)", rms(r, "rms_rotation_arcsec"),
             rms(other, "rms_rotation_arcsec")],
            ["outliers", str(len(_outliers(r))), str(len(_outliers(other)))],
        ],
        "tnn",
    )  # fmt: skip
    return (
        summary
        + "<h3>Estimates</h3>"
        + table
        + f"<p>Estimate ± σ (µm, mdeg) of each method; Δ = {_esc(a_name)} − {_esc(b_name)}, "
        f"and Δ / σ divides it by the {_esc(a_name)} σ. Both methods fit the same data, so "
        "their estimates are strongly correlated: differences well below one σ are "
        "expected.</p>"
    )


def _section_measurement(ctx: _Context) -> str:
    from spherical_calib.report import plots

    m = ctx.result.get("measurement")
    if not m:
        return _note("No measurement-system summary (the result came from pose observations, "
                     "not from pictures).")  # fmt: skip
    rejected = list(m.get("rejected") or [])
    cards = _cards([
        ("corner RMS", _esc(_fmt(m.get("corner_rms_px"), ".3g") + " px")),
        ("pictures", _esc(m.get("n_images", "—"))),
        ("used", _esc(m.get("n_used", "—"))),
        ("rejected", _esc(len(rejected))),
    ])  # fmt: skip
    out = cards
    rms = _arr(m.get("reprojection_rms_px"))
    if rms.size:
        png = plots.histogram(rms, "reprojection RMS per picture (px)")
        cap = (
            f"Reprojection RMS of the detected target corners, per used picture ({rms.size} "
            "pictures), in pixels, after each picture's PnP fit. A long tail points at blurred "
            "or badly lit pictures."
        )
        out += _figure(png, cap, "reprojection RMS histogram")
    if rejected:
        rows = [
            [_esc(x.get("image", "?")), _esc(x.get("reason", "?"))]
            for x in rejected
        ]  # fmt: skip
        out += "<h3>Rejected pictures</h3>" + _table(["picture", "reason"], rows, "mt")
    else:
        out += "<p>No picture was rejected.</p>"
    return out


def _section_validation(ctx: _Context) -> str:
    from spherical_calib.report import plots

    v = ctx.result.get("validation")
    if not v:
        return _note("No validation on held-out poses in this result.")

    def ba(key: str) -> tuple[float, float]:
        d = v.get(key) or {}
        return _f(d.get("before")), _f(d.get("after"))

    point = v.get("pointing_arcmin") or {}
    pb = _arr(point.get("before")) if point.get("before") is not None else None
    pa = _arr(point.get("after")) if point.get("after") is not None else None
    rows = []
    for label, (b, a) in (("position RMS (µm)", ba("position_rms_um")),
                          ("rotation RMS (arcsec)", ba("rotation_rms_arcsec"))):  # fmt: skip
        if math.isfinite(b) or math.isfinite(a):
            rows.append([label, _fmt(b, ".4g"), _fmt(a, ".4g"), _fmt(b / a, ".3g") + "×"])
    if pa is not None and pa.size:
        b_rms = _rms(pb) if pb is not None else math.nan
        b_max = float(np.nanmax(pb)) if pb is not None and pb.size else math.nan
        rows.append(["pointing RMS (arcmin)", _fmt(b_rms, ".4g"), _fmt(_rms(pa), ".4g"),
                     _fmt(b_rms / _rms(pa), ".3g") + "×"])  # fmt: skip
        rows.append(["pointing max (arcmin)", _fmt(b_max, ".4g"), _fmt(np.nanmax(pa), ".4g"),
                     _fmt(b_max / np.nanmax(pa), ".3g") + "×"])  # fmt: skip
    out = f"<p>{_esc(v.get('n_poses', '?'))} held-out poses, not used to calibrate.</p>"
    out += _table(["figure", "before", "after", "improvement"], rows, "tnnn")
    if pa is not None and pa.size:
        png = plots.before_after_bars(pb, pa, "pointing error (arcmin)")
        cap = (
            "Pointing error of the platform axis on each held-out pose, in arcmin (log scale): "
            "grey with the nominal model, blue with the calibrated model."
        )
        out += _figure(png, cap, "pointing error before and after")
    return out


#: (anchor, title, builder) of every section, in order.
SECTIONS: tuple[tuple[str, str, Callable[[_Context], str]], ...] = (
    ("summary", "Summary", _section_summary),
    ("parameters", "Error parameters", _section_parameters),
    ("correlation", "Correlations", _section_correlation),
    ("identifiability", "Identifiability", _section_identifiability),
    ("residuals", "Residuals per pose", _section_residuals),
    ("maps", "Residual maps over the workspace", _section_maps),
    ("outliers", "Outliers", _section_outliers),
    ("comparison", "Comparison of methods", _section_comparison),
    ("measurement", "Measurement system", _section_measurement),
    ("validation", "Validation on held-out poses", _section_validation),
)


def build_report(result: dict, *, comparison: dict | None = None, title: str | None = None) -> str:
    """The HTML report of one calibration result, as a single self-contained page.

    Args:
        result: A result.json dict (SPEC §2.3, as written by ``calibrate``), optionally with
            ``"truth"``: ``{"error_parameters": {name: value (m, rad)}}``;
            ``"comparison"``: a second result dict (another method on the same data);
            ``"measurement"``: ``{"corner_rms_px", "n_images", "n_used",
            "rejected": [{"image", "reason"}], "reprojection_rms_px": [per picture]}``;
            ``"validation"``: ``{"n_poses", "position_rms_um": {"before", "after"},
            "rotation_rms_arcsec": {"before", "after"},
            "pointing_arcmin": {"before": [...], "after": [...]}}``.
        comparison: A second result dict to compare with; overrides ``result["comparison"]``.
        title: Page title (default from the method).

    Returns:
        The HTML text. Plots are base64 PNGs and the CSS is inline: no external reference.
        A section whose data are absent holds a short note instead; one whose data are
        malformed says so and the rest still renders.
    """
    import spherical_calib

    ctx = _Context(result, comparison)
    title = title or f"Calibration report — {_method(result)}"
    body = []
    for anchor, heading, build in SECTIONS:
        try:
            content = build(ctx)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            log.warning("report section %r could not be drawn: %s", heading, exc)
            content = _note(f"This section could not be drawn from the result "
                            f"({type(exc).__name__}: {exc}).")  # fmt: skip
        body.append(f'<section id="{anchor}"><h2>{_esc(heading)}</h2>{content}</section>')
    toc = "".join(f'<li><a href="#{a}">{_esc(h)}</a></li>' for a, h, _ in SECTIONS)
    state = "converged" if result.get("converged") else "did not converge"
    sub = (
        f"Spherical five-bar calibration: 14 kinematic errors, T_cam_base and T_M_target, "
        f"estimated by the {_esc(_method(result))} method ({state})."
    )
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{_esc(title)}</title><style>{CSS}</style></head>\n<body><main>"
        f'<h1>{_esc(title)}</h1><p class="sub">{sub}</p>'
        f'<nav class="toc"><strong>Contents</strong><ol>{toc}</ol></nav>\n'
        + "\n".join(body)
        + f"<footer>spherical_calib {_esc(spherical_calib.__version__)}</footer>"
        "</main></body></html>\n"
    )


def write_report(
    result: dict,
    path: str | os.PathLike,
    *,
    comparison: dict | None = None,
    title: str | None = None,
) -> Path:
    """Build the report and write it atomically (no partial file is left on failure).

    Args:
        result: A result.json dict (see :func:`build_report`).
        path: Where to write the HTML file.
        comparison: A second result dict to compare with.
        title: Page title.

    Returns:
        The path written.
    """
    text = build_report(result, comparison=comparison, title=title)
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
