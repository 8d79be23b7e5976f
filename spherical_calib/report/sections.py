"""The report's sections as plain data: what each template of ``templates/`` shows.

Each ``build_*`` function reads the result dict (through :mod:`.view`, so it knows no particular
mechanism) and returns either a dict of plain values for its template (strings, numbers, lists
of rows, base64 PNGs) or a :class:`Note` when optional data are missing. Nothing here catches
an exception: a section that cannot be drawn from data that are present fails the report.

:data:`SECTIONS` lists them in page order, each with the rule saying whether it belongs to the
report of a given mechanism (a two-joint device has a residual map over its joints, only a
pointing device has a pointing section, a device without parameters has no parameter table).
"""

from __future__ import annotations

import base64
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from spherical_calib.report import view
from spherical_calib.report.view import (
    POSE_PREFIXES,
    MechanismView,
    dfmt,
    fmt,
    mechanism_view,
    pose_names_of,
    to_array,
    to_float,
)
from spherical_calib.stats import dof_range_text

#: Strongest correlation pairs outlined in the heat map and listed below it.
N_STRONGEST = 10
#: |z| above which an estimate is flagged against the truth.
Z_FLAG = 3.0
RAD_TO_ARCSEC = 180.0 / math.pi * 3600.0


@dataclass(frozen=True)
class Note:
    """A section without its (optional) data: the short note shown in its place."""

    text: str


@dataclass(frozen=True)
class Context:
    """What every section builder gets.

    Attributes:
        result: The result.json dict.
        comparison: A second result dict to compare with, or None.
        mechanism: The result's mechanism.
    """

    result: Mapping
    comparison: Mapping | None
    mechanism: MechanismView

    @staticmethod
    def of(result: Mapping, comparison: Mapping | None = None) -> Context:
        return Context(result, comparison, mechanism_view(result))


def png_data(png: bytes) -> str:
    """PNG bytes as a ``data:`` URI for an ``<img src>``."""
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _figure(png: bytes, caption: str, alt: str) -> dict:
    return {"src": png_data(png), "caption": caption, "alt": alt}


def _cell(text: str, cls: str = "") -> dict:
    return {"text": text, "cls": cls}


def _card(k: str, text: str, cls: str = "") -> dict:
    return {"k": k, "v": text, "cls": cls}


def _yes_no(flag: object) -> dict:
    if flag is None:
        return _cell("—")
    return _cell("yes", "good") if flag else _cell("no", "bad")


# --------------------------------------------------------------------------- summary


def build_summary(ctx: Context) -> dict:
    """Cards (mechanism, method, convergence, noise, RMS before → after) and the stop reason."""
    r, mech = ctx.result, ctx.mechanism
    info = r.get("info") or {}
    res = r.get("residuals") or {}
    chi2 = to_float(info.get("chi2_per_dof"))
    chi2_cls = "warn" if math.isfinite(chi2) and not 0.5 < chi2 < 2.0 else ""

    def before_after(key: str, unit: str) -> str:
        b = to_float((res.get("before") or {}).get(key))
        a = to_float((res.get("after") or {}).get(key))
        return f"{fmt(b, '.4g')} → {fmt(a, '.4g')} {unit}"

    noise, noise_source = view.noise_description(r)
    ppe = (r.get("per_pose_error") or {}).get("description")
    n = view.n_rows(r)
    cards = [
        _card("mechanism", mech.name),
        _card("method", view.method(r)),
        _card("converged", **_yes_no(r.get("converged"))),
        _card("iterations", str(r.get("iterations", "—"))),
        _card("observations", str(n) if n is not None else "—"),
        _card("outliers", str(len(view.outliers(r)))),
    ]
    if mech.has_parameters:
        params = view.parameters(r)
        held = sum(p.fixed for p in params)
        cards.append(_card("error parameters", f"{len(params) - held} estimated, {held} held"))
    cards += [
        _card("robust kernel", str(r.get("robust", "—"))),
        _card("χ² / dof (after)", fmt(chi2, ".3f"), chi2_cls),
        _card("position RMS", before_after("rms_position_um", "µm")),
        _card("rotation RMS", before_after("rms_rotation_arcsec", "arcsec")),
        _card("solve time", fmt(view.time_s(r), ".3g") + " s" if view.time_s(r) > 0 else "—"),
    ]
    if ppe:
        cards.append(_card("per-pose error", ppe.removeprefix("per-pose error ")))
    if "input" in r:
        cards.append(_card("input", str(r["input"])))
    return {
        "cards": cards,
        "convergence": view.convergence_reason(r),
        "converged": r.get("converged"),
        "noise": noise,
        "noise_source": noise_source,
        "per_pose": _per_pose_terms(r.get("per_pose_error")),
    }


def _per_pose_terms(ppe: dict | None) -> dict | None:
    """Each tested per-pose term with its test (SPEC §11), or None without tested terms."""
    from spherical_calib.kinematics.per_pose import format_interval, format_sigma

    terms = [t for t in (ppe or {}).get("terms") or [] if t.get("lr_statistic") is not None]
    if not terms:
        return None
    family = ((ppe or {}).get("test_size") or {}).get("family")
    level = f"{100 * to_float(family):.3g}%" if family is not None else "the stated level"
    rows = []
    for t in terms:
        sigma = to_float(t.get("sigma"))
        name = f"{t['name']} reading" if t.get("kind") == "joint reading" else t["name"]
        if t.get("supported"):
            verdict = {"text": f"supported at {level}", "cls": "ok"}
        else:
            verdict = {"text": f"not supported at {level}"
                       + (" (kept)" if sigma > 0 else " (held at 0)"), "cls": ""}  # fmt: skip
        prec, ci = t.get("relative_precision"), t.get("interval_95")
        is_angle = t.get("unit") == "rad"
        rows.append([name, format_sigma(sigma, is_angle)
                     + (f" ± {100 * to_float(prec):.0f}%" if prec is not None else "")
                     + (f" (95% {format_interval(*map(to_float, ci), is_angle)})" if ci else ""),
                     fmt(t["lr_statistic"], ".3g"), fmt(t["p_value"], ".2g"), verdict])  # fmt: skip
    return {"rows": rows, "rule": ppe.get("test") or ""}


# --------------------------------------------------------------------------- parameters


def build_parameters(ctx: Context) -> dict | Note:
    """The estimated parameters (µm, mdeg) with σ, 95% interval, truth and z; the held ones with
    reasons.
    """
    r = ctx.result
    params = view.parameters(r)
    if not params:
        return Note("The result has no error_parameters.")
    truth = view.truth_parameters(r)
    estimated = [p for p in params if not p.fixed]
    held = [p for p in params if p.fixed]
    rows, zs = [], []
    for p in estimated:
        ok = math.isfinite(p.sigma) and p.sigma > 0
        lo, hi = p.value - 1.96 * p.sigma, p.value + 1.96 * p.sigma
        row = {
            "name": p.name,
            "unit": p.unit,
            "value": dfmt(p.value, p.is_length),
            "sigma": dfmt(p.sigma, p.is_length, signed=False),
            "interval": f"[{dfmt(lo, p.is_length)}, {dfmt(hi, p.is_length)}]" if ok else "—",
            "prior": (
                dfmt(p.prior_sigma, p.is_length, signed=False) if p.prior_sigma is not None else ""
            ),
            "cls": "",
        }
        if truth:
            t = truth.get(p.name, math.nan)
            z = (p.value - t) / p.sigma if math.isfinite(t) and ok else math.nan
            flagged = math.isfinite(z) and abs(z) > Z_FLAG
            if math.isfinite(z):
                zs.append(z)
            row["true"] = dfmt(t, p.is_length)
            row["z"] = _cell(fmt(z, "+.2f"), "bad" if flagged else "")
            row["cls"] = "outlier" if flagged else ""
        rows.append(row)
    z_note = None
    if zs:
        z = np.asarray(zs)
        z_note = (
            f"Against the truth: {int(np.sum(np.abs(z) < 1.96))} of {len(z)} true values "
            "lie inside their 95% interval (about 95% expected); "
            f"RMS of z = {float(np.sqrt(np.mean(z**2))):.2f} (1 expected), "
            f"max |z| = {float(np.max(np.abs(z))):.2f}."
        )
    figure = None
    if estimated:
        from spherical_calib.report import plots

        t_disp = (
            np.array([view.display(truth.get(p.name, math.nan), p.is_length) for p in estimated])
            if truth
            else None
        )
        png = plots.parameter_bars(
            [p.name for p in estimated],
            np.array([view.display(p.value, p.is_length) for p in estimated]),
            np.array([view.display(p.sigma, p.is_length) for p in estimated]),
            [p.is_length for p in estimated],
            t_disp,
        )
        figure = _figure(
            png,
            "Estimated error parameters with their 95% intervals (± 1.96 σ): lengths in µm, "
            "angles in mdeg" + ("; red crosses: the true values." if truth else "."),
            "error parameters with sigma bars",
        )
    n_unknowns = len(estimated) + sum(
        1 for n in ((r.get("covariance") or {}).get("order") or []) if n.startswith(POSE_PREFIXES)
    )
    return {
        "rows": rows,
        "has_truth": bool(truth),
        "has_prior": any(row["prior"] for row in rows),
        "z_note": z_note,
        "figure": figure,
        "n_unknowns": n_unknowns,
        "held": [
            {
                "name": p.name,
                "unit": p.unit,
                "value": dfmt(p.value, p.is_length),
                "reason": p.reason or "held fixed (no reason recorded)",
            }
            for p in held
        ],
    }


# --------------------------------------------------------------------------- poses


def _covariance(result: Mapping) -> tuple[np.ndarray, list[str]] | None:
    cov = result.get("covariance") or {}
    if "matrix" not in cov:
        return None
    C = np.array([[to_float(v) for v in row] for row in cov["matrix"]], dtype=float)
    names = list(cov.get("order") or [])
    if C.ndim != 2 or C.shape[0] != C.shape[1] or C.shape[0] != len(names):
        raise ValueError(
            f"covariance.matrix {C.shape} does not match covariance.order ({len(names)} names)"
        )
    return C, names


def _rotation_vector(R: np.ndarray) -> np.ndarray:
    from spherical_calib.kinematics.lie import so3_log

    return so3_log(R)


def build_poses(ctx: Context) -> dict | Note:
    """The two estimated poses (T_cam_base and T_M_target, or with the camera on the platform
    T_M_cam and T_base_target): translation (mm), rotation vector (deg), their σ."""
    r = ctx.result
    cov = _covariance(r)
    sig = {}
    if cov is not None:
        C, names = cov
        sig = dict(zip(names, np.sqrt(np.clip(np.diag(C), 0.0, None)).tolist(), strict=True))
    truth = r.get("truth") or {}
    poses = []
    for key in pose_names_of(r):
        if key not in r:
            continue
        T = np.array([[to_float(v) for v in row] for row in r[key]["matrix"]], dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"{key}.matrix has shape {T.shape}, expected (4, 4)")
        t_mm = T[:3, 3] * 1e3
        w_deg = np.degrees(_rotation_vector(T[:3, :3]))
        s_t = [sig.get(f"{key}.t{c}", math.nan) * 1e6 for c in "xyz"]
        s_r = [sig.get(f"{key}.r{c}", math.nan) * RAD_TO_ARCSEC for c in "xyz"]
        entry = {
            "name": key,
            "t": [fmt(v, "+.3f") for v in t_mm],
            "t_sigma": [fmt(v, ".2f") for v in s_t],
            "w": [fmt(v, "+.4f") for v in w_deg],
            "w_sigma": [fmt(v, ".2f") for v in s_r],
            "error": None,
        }
        if key in truth:
            Tt = np.array(truth[key]["matrix"], dtype=float)
            dpos = float(np.linalg.norm(T[:3, 3] - Tt[:3, 3])) * 1e6
            drot = float(np.linalg.norm(_rotation_vector(T[:3, :3] @ Tt[:3, :3].T)))
            entry["error"] = (
                f"{fmt(dpos, '.3g')} µm, {fmt(drot * RAD_TO_ARCSEC, '.3g')} arcsec from the truth"
            )
        poses.append(entry)
    if not poses:
        return Note("The result has no {} / {}.".format(*pose_names_of(r)))
    return {"poses": poses, "has_sigma": bool(sig), "platform": pose_names_of(r)[0] == "T_M_cam"}


# --------------------------------------------------------------------------- correlation


def _group(name: str) -> str:
    for p in POSE_PREFIXES:
        if name.startswith(p):
            return p
    return "parameters"


def build_correlation(ctx: Context) -> dict | Note:
    """Heat map and strongest pairs of the correlations of the estimated unknowns."""
    cov = _covariance(ctx.result)
    if cov is None:
        return Note("The result has no covariance matrix.")
    C, names = cov
    s = np.sqrt(np.clip(np.diag(C), 0.0, None))
    keep = np.flatnonzero(np.isfinite(s) & (s > 0))  # held parameters have zero rows
    if keep.size < 2:
        return Note("Fewer than two estimated unknowns in the covariance: no correlations.")
    C, s = C[np.ix_(keep, keep)], s[keep]
    names = [names[k] for k in keep]
    with np.errstate(invalid="ignore", divide="ignore"):
        R = C / np.outer(s, s)
    R[~np.isfinite(R)] = np.nan
    iu = np.triu_indices(len(R), k=1)
    vals = np.abs(R[iu])
    ok = np.isfinite(vals)
    order = np.argsort(-np.where(ok, vals, -1.0))[: min(N_STRONGEST, int(ok.sum()))]
    pairs = [(int(iu[0][k]), int(iu[1][k])) for k in order]
    groups = [_group(n) for n in names]
    separators = [k for k in range(1, len(names)) if groups[k] != groups[k - 1]]
    from spherical_calib.report import plots

    png = plots.correlation_heatmap(R, names, pairs, separators)
    n_par = sum(g == "parameters" for g in groups)
    what = (f"the {n_par} estimated error parameters, then " if n_par else "") + (
        "the tangents of {} and {}: t = translation, r = rotation, body frame".format(
            *pose_names_of(ctx.result)
        )
    )
    caption = (
        f"Correlation coefficients of the {len(names)} estimated unknowns ({what}), from "
        "the estimate's covariance. Red = positive, blue = negative. The "
        f"{len(pairs)} strongest pairs are outlined in orange and listed below."
    )
    return {
        "figure": _figure(png, caption, "correlation heat map"),
        "pairs": [{"a": names[i], "b": names[j], "r": f"{R[i, j]:+.4f}"} for i, j in pairs],
    }


# --------------------------------------------------------------------------- identifiability


def build_identifiability(ctx: Context) -> dict | Note:
    """Singular values of the whitened Jacobian and the weakest combinations."""
    from spherical_calib.kinematics.identifiability import WEAK_SINGULAR_VALUE

    ident = (ctx.result.get("info") or {}).get("identifiability")
    if not ident or "singular_values" not in ident:
        return Note("The result has no identifiability summary (info.identifiability).")
    from spherical_calib.report import plots

    s = to_array(ident["singular_values"])
    weakest = list(ident.get("weakest") or [])
    png = plots.singular_values_chart(s, WEAK_SINGULAR_VALUE, n_weakest=len(weakest))
    scaling = ident.get("scaling", "lengths in mm, angles in mrad; rows whitened by the noise")
    caption = (
        f"Singular values of the whitened stacked Jacobian over all {len(s)} unknowns "
        f"({scaling}), log scale. A singular value s means that combination is "
        f"determined to about 1/s mm or mrad; orange bars (s < {WEAK_SINGULAR_VALUE:g}) "
        "are weak. w1, w2, ... label the combinations named in the table."
    )
    rows = []
    for k, c in enumerate(weakest):
        sv = to_float(c.get("singular_value"))
        terms = [{"name": str(name), "coef": to_float(coef)} for name, coef in c.get("terms") or []]
        rows.append(
            {
                "label": f"w{k + 1}",
                "s": fmt(sv, ".3g"),
                "sigma": fmt(1.0 / sv, ".3g"),
                "terms": [
                    {
                        "sign": "−" if t["coef"] < 0 else "+",
                        "abs": f"{abs(t['coef']):.2f}",
                        "name": t["name"],
                    }
                    for t in terms
                ],
            }
        )
    return {
        "cards": [
            _card("condition number", fmt(ident.get("condition_number"), ".4g")),
            _card("rank", f"{ident.get('rank', '—')} of {len(s)}"),
            _card("smallest s", fmt(np.nanmin(s) if s.size else math.nan, ".3g")),
        ],
        "figure": _figure(png, caption, "singular values"),
        "weakest": rows,
    }


# --------------------------------------------------------------------------- residuals


def build_residuals(ctx: Context) -> dict | Note:
    """Pose residuals per row before and after, with their RMS over the inliers."""
    r = ctx.result
    a_um, a_as = (
        view.per_row(r, "after", "position_um"),
        view.per_row(r, "after", "rotation_arcsec"),
    )
    if a_um is None or a_as is None:
        return Note("The result has no per-row residuals (residuals.after.per_row).")
    b_um = view.per_row(r, "before", "position_um")
    b_as = view.per_row(r, "before", "rotation_arcsec")
    out = view.outliers(r)
    inl = np.setdiff1d(np.arange(len(a_um)), out)

    def line(label: str, b: np.ndarray | None, a: np.ndarray) -> list[str]:
        return [
            label,
            fmt(view.rms(b[inl]) if b is not None else math.nan, ".4g"),
            fmt(view.rms(a[inl]), ".4g"),
            fmt(np.max(a[inl]) if inl.size else math.nan, ".4g"),
        ]

    from spherical_calib.report import plots

    has_params = ctx.mechanism.has_parameters
    before_label = "before (nominal model)" if has_params else "before (initial poses)"
    png = plots.residuals_per_pose(b_um, a_um, b_as, a_as, out, before_label=before_label)
    caption = (
        "Residual of each pose observation: position |t_pred − t_meas| in µm (top) and "
        "rotation angle |Log(R_pred R_measᵀ)| in arcsec (bottom), camera frame, log "
        "scale. Grey: "
        + (
            "nominal model (errors zero, both poses re-fitted)"
            if ctx.mechanism.has_parameters
            else "the starting poses"
        )
        + "; blue: calibrated model. Outlier rows are shaded red and crossed."
    )
    return {
        "rows": [line("position (µm)", b_um, a_um), line("rotation (arcsec)", b_as, a_as)],
        "figure": _figure(png, caption, "residuals per pose"),
        "fit_prediction": build_fit_prediction(ctx),
    }


# --------------------------------------------------------------------------- fit and prediction


def build_fit_prediction(ctx: Context) -> dict | None:
    """Each picture's fit residual beside how well the others predict it (a corner-level
    result's, shown in the residuals section); None for a result that does not record them."""
    r = ctx.result
    info = r.get("info") or {}
    ssr, n = info.get("picture_ssr_px2"), info.get("picture_n_corners")
    tests = info.get("row_tests") or {}
    names = [t.get("name") for t in tests.get("tests") or []]
    if info.get("level") != "corner" or ssr is None or n is None or "pose" not in names:
        return None
    ssr, n = to_array(ssr), to_array(n)
    j = names.index("pose")
    stat = to_array([row[j] for row in tests["statistic"]])
    limit = to_array([row[j] for row in tests["threshold"]])
    if not (len(ssr) == len(n) == len(stat)):
        raise ValueError(f"info.picture_ssr_px2 has {len(ssr)} pictures, picture_n_corners "
                         f"{len(n)}, row_tests.statistic {len(stat)}")  # fmt: skip
    fit_rms = np.sqrt(ssr / (2 * n))
    sigma = to_array(info["picture_sigma_px"]) if "picture_sigma_px" in info else None
    images = view.images(r)
    out = set(view.outliers(r))
    rows = []
    for k in range(len(ssr)):
        pred = stat[k] / 6.0
        rows.append([
            images[k] if images is not None and k < len(images) else f"row {k + 1}",
            str(int(n[k])), fmt(fit_rms[k], ".3f"),
            fmt(sigma[k], ".3f") if sigma is not None else "—",
            {"text": fmt(pred, ".3g"), "cls": "bad" if stat[k] > limit[k] else ""},
            "outlier" if k in out else "",
        ])  # fmt: skip
    fitted = np.array([k not in out for k in range(len(ssr))])
    terms = (r.get("per_pose_error") or {}).get("terms") or []
    return {
        "rows": rows,
        "fit_rms": fmt(np.sqrt(np.sum(ssr[fitted]) / np.sum(2 * n[fitted])), ".3f"),
        "predictive": fmt(float(np.mean(stat[fitted])) / 6.0, ".3g"),
        "has_per_pose": any(to_float(t.get("sigma")) > 0 for t in terms),
    }


# --------------------------------------------------------------------------- residual maps


def build_maps(ctx: Context) -> dict | Note:
    """Residuals over the space of a two-joint mechanism's joints."""
    r, mech = ctx.result, ctx.mechanism
    rows = (r.get("info") or {}).get("rows") or {}
    (j1, a1), (j2, a2) = zip(mech.joint_names, mech.joint_is_angle, strict=True)
    if j1 not in rows or j2 not in rows:
        return Note(f"The result has no joint readings per row (info.rows.{j1}, {j2}).")
    x, ux = view.joint_display(to_array(rows[j1]), a1)
    y, uy = view.joint_display(to_array(rows[j2]), a2)
    panels = []
    for which, label in (("before", "before calibration"), ("after", "after calibration")):
        for key, u in (("position_um", "µm"), ("rotation_arcsec", "arcsec")):
            v = view.per_row(r, which, key)
            if v is not None:
                if len(v) != len(x):
                    raise ValueError(
                        f"residuals.{which}.per_row.{key} has {len(v)} rows, "
                        f"info.rows.{j1} {len(x)}"
                    )
                quantity = "position" if key == "position_um" else "rotation"
                panels.append((which, key, (f"{quantity}, {label}", v, f"{quantity} ({u})")))
    if not panels:
        return Note("The result has no per-row residuals to map.")
    panels.sort(key=lambda p: (p[1] != "position_um", p[0] != "before"))
    from spherical_calib.report import plots

    png = plots.workspace_maps(
        x, y, [p[2] for p in panels], view.outliers(r), xlabel=f"{j1} ({ux})", ylabel=f"{j2} ({uy})"
    )
    caption = (
        f"Residual of each pose over the joint space ({j1}, {j2} in {ux}"
        + (f" and {uy}" if uy != ux else "")
        + "): position in µm and rotation in "
        "arcsec, before and after calibration. Each panel has its own colour scale over "
        "the inliers; outliers are black crosses. Structure left after calibration (a "
        "gradient, a corner) would point at an unmodelled effect."
    )
    return {"figure": _figure(png, caption, "residual maps over the joints"), "joints": [j1, j2]}


# --------------------------------------------------------------------------- pointing


def build_pointing(ctx: Context) -> dict | Note:
    """Pointing error of a pointing device: held-out poses and compensated directions."""
    r = ctx.result
    v = r.get("validation") or {}
    point = v.get("pointing_arcmin") or {}
    comp = r.get("compensation")
    pb = to_array(point["before"]) if point.get("before") is not None else None
    pa = to_array(point["after"]) if point.get("after") is not None else None
    if (pa is None or not pa.size) and not comp:
        return Note(
            "No pointing figures in this result (no held-out validation with pointing "
            "errors, no compensation study)."
        )
    rows, figure = [], None

    def ratio(b: float, a: float) -> str:
        return fmt(b / a, ".3g") + "×" if math.isfinite(b) and a > 0 else "—"

    if pa is not None and pa.size:
        b_rms = view.rms(pb) if pb is not None else math.nan
        b_max = float(np.nanmax(pb)) if pb is not None and pb.size else math.nan
        a_rms, a_max = view.rms(pa), float(np.nanmax(pa))
        n = len(pa)
        rows += [
            [
                f"held-out poses ({n}): RMS",
                fmt(b_rms, ".4g"),
                fmt(a_rms, ".4g"),
                ratio(b_rms, a_rms),
            ],
            [
                f"held-out poses ({n}): max",
                fmt(b_max, ".4g"),
                fmt(a_max, ".4g"),
                ratio(b_max, a_max),
            ],
        ]
        from spherical_calib.report import plots

        png = plots.before_after_bars(pb, pa, "pointing error (arcmin)")
        figure = _figure(
            png,
            "Pointing error of the platform axis on each held-out pose, in "
            "arcmin (log scale): grey with the nominal model, blue with the "
            "calibrated model.",
            "pointing error before and after",
        )
    if comp:
        b, a = comp.get("before_arcmin") or {}, comp.get("after_arcmin") or {}
        n = comp.get("n", "?")
        for stat in ("rms", "max"):
            bs, as_ = to_float(b.get(stat)), to_float(a.get(stat))
            rows.append(
                [
                    f"compensated directions ({n}): {stat}",
                    fmt(bs, ".4g"),
                    fmt(as_, ".4g"),
                    ratio(bs, as_),
                ]
            )
    return {"rows": rows, "figure": figure, "has_compensation": bool(comp)}


# --------------------------------------------------------------------------- outliers


def build_outliers(ctx: Context) -> dict:
    """The outlier rule and the outlier rows (joints, picture, residuals, χ²)."""
    r, mech = ctx.result, ctx.mechanism
    out = view.outliers(r)
    info = r.get("info") or {}
    kernel = r.get("robust", "none")
    data = {
        "rule": view.outlier_rule(r),
        "n": len(out),
        "robust": kernel not in (None, "none"),
        "kernel": str(kernel),
        "rows": [],
        "columns": [],
    }
    if not out:
        return data
    rows_info = info.get("rows") or {}
    imgs = rows_info.get("image")
    joints = [(n, a, to_array(rows_info[n])) for n, a in mech.joint_columns() if n in rows_info]
    pos = view.per_row(r, "after", "position_um")
    rot = view.per_row(r, "after", "rotation_arcsec")
    tests = info.get("row_tests") or {}
    names = [t.get("name", "?") for t in tests.get("tests", [])]
    stat = np.array(tests["statistic"], float) if "statistic" in tests else None
    limit = np.array(tests["threshold"], float) if "threshold" in tests else None

    def cell(a: np.ndarray | None, i: int, spec: str) -> str:
        return fmt(a[i], spec) if a is not None and i < len(a) else "—"

    def rejected(i: int) -> str:
        if stat is None or limit is None or i >= len(stat):
            return "—"
        hits = [f"{n} {fmt(stat[i, j], '.4g')} > {fmt(limit[i, j], '.4g')}"
                for j, n in enumerate(names) if stat[i, j] > limit[i, j]]  # fmt: skip
        return "; ".join(hits) or "—"

    columns = ["row"] + (["picture"] if imgs is not None else [])
    columns += [f"{n} ({'deg' if a else 'mm'})" for n, a, _ in joints]
    columns += ["position (µm)", "rotation (arcsec)", "rejected by (statistic > limit)"]
    rows = []
    for i in out:
        row = [str(i + 1)]
        if imgs is not None:
            row.append(str(imgs[i]) if i < len(imgs) else "—")
        for _, a, vals in joints:
            row.append(cell(view.joint_display(vals, a)[0], i, "+.2f"))
        row += [cell(pos, i, ".4g"), cell(rot, i, ".4g"), rejected(i)]
        rows.append(row)
    data.update(rows=rows, columns=columns, has_picture=imgs is not None)
    return data


# --------------------------------------------------------------------------- comparison


def build_comparison(ctx: Context) -> dict | Note:
    """Side by side with a second result (another method on the same data)."""
    r = ctx.result
    other = ctx.comparison if ctx.comparison is not None else r.get("comparison")
    if not other:
        return Note("Only one method was run (no comparison result given).")
    a_name, b_name = view.method(r), view.method(other)
    if a_name == b_name:
        b_name += " (2)"
    truth = view.truth_parameters(r)
    pb = {p.name: p for p in view.parameters(other)}
    rows = []
    for pa in view.parameters(r):
        if pa.fixed:
            continue
        q = pb.get(pa.name)
        vb = q.value if q is not None else math.nan
        sb = q.sigma if q is not None else math.nan
        d = pa.value - vb
        row = {"name": pa.name, "unit": pa.unit}
        if truth:
            row["true"] = dfmt(truth.get(pa.name, math.nan), pa.is_length)
        row.update(
            a=f"{dfmt(pa.value, pa.is_length)} ± {dfmt(pa.sigma, pa.is_length, signed=False)}",
            b=f"{dfmt(vb, pa.is_length)} ± {dfmt(sb, pa.is_length, signed=False)}",
            d=dfmt(d, pa.is_length),
            dz=fmt(d / pa.sigma if pa.sigma > 0 else math.nan, "+.2f"),
        )
        rows.append(row)

    def rms(res: Mapping, key: str) -> str:
        return fmt(((res.get("residuals") or {}).get("after") or {}).get(key), ".4g")

    def inf(res: Mapping, key: str, spec: str) -> str:
        return fmt((res.get("info") or {}).get(key), spec)

    summary = [
        ["converged", _yes_no(r.get("converged")), _yes_no(other.get("converged"))],
        [
            "iterations",
            _cell(str(r.get("iterations", "—"))),
            _cell(str(other.get("iterations", "—"))),
        ],
        ["time (s)", _cell(fmt(view.time_s(r), ".3g")), _cell(fmt(view.time_s(other), ".3g"))],
        [
            "χ² / dof",
            _cell(inf(r, "chi2_per_dof", ".3f")),
            _cell(inf(other, "chi2_per_dof", ".3f")),
        ],
        [
            "position RMS after (µm)",
            _cell(rms(r, "rms_position_um")),
            _cell(rms(other, "rms_position_um")),
        ],
        [
            "rotation RMS after (arcsec)",
            _cell(rms(r, "rms_rotation_arcsec")),
            _cell(rms(other, "rms_rotation_arcsec")),
        ],
        ["outliers", _cell(str(len(view.outliers(r)))), _cell(str(len(view.outliers(other))))],
    ]
    return {"a": a_name, "b": b_name, "summary": summary, "rows": rows, "has_truth": bool(truth)}


# --------------------------------------------------------------------------- measurement


def build_measurement(ctx: Context) -> dict | Note:
    """The measurement system: corner RMS, pictures used and rejected."""
    m = ctx.result.get("measurement")
    if not m:
        return Note(
            "No measurement-system summary (the result came from pose observations, "
            "not from pictures)."
        )
    rejected = list(m.get("rejected") or [])
    figure = None
    rms = to_array(m.get("reprojection_rms_px"))
    if rms.size:
        from spherical_calib.report import plots

        png = plots.histogram(rms, "reprojection RMS per picture (px)")
        figure = _figure(
            png,
            f"Reprojection RMS of the detected target corners, per used "
            f"picture ({rms.size} pictures), in pixels, after each picture's PnP "
            "fit. A long tail points at blurred or badly lit pictures.",
            "reprojection RMS histogram",
        )
    return {
        "noise_figure": _corner_noise_figure(ctx.result),
        "cards": [
            _card("corner RMS", fmt(m.get("corner_rms_px"), ".3g") + " px"),
            _card("pictures", str(m.get("n_images", "—"))),
            _card("used", str(m.get("n_used", "—"))),
            _card("rejected", str(len(rejected))),
        ],
        "figure": figure,
        "rejected": [
            {"image": str(x.get("image", "?")), "reason": str(x.get("reason", "?"))}
            for x in rejected
        ],
    }


def _corner_noise_figure(result: Mapping) -> dict | None:
    """Each picture's corner noise against its board's tilt (corner level), or None."""
    cn = ((result.get("info") or {}).get("noise_model") or {}).get("corner_noise") or {}
    tilt, own = to_array(cn.get("tilt_deg")), to_array(cn.get("own_sigma_px"))
    used = to_array(cn.get("sigma_px"))
    if not tilt.size or tilt.shape != own.shape or used.shape != own.shape:
        return None
    prior = to_array(cn.get("prior_sigma_px"))
    if prior.shape != own.shape:
        prior = np.full(own.shape, to_float(cn.get("s0_px")))
    from spherical_calib.report import plots

    nu0 = cn.get("prior_dof", "inf")
    nu0 = "∞" if nu0 == "inf" else fmt(to_float(nu0), ".3g")
    trend = "at its tilt and distance" if cn.get("trend") else "the same for every picture"
    return _figure(
        plots.corner_noise_by_tilt(tilt, own, prior, used),
        f"Corner noise per picture against its board's tilt ({tilt.size} pictures): its own "
        f"within-pose σ, the prior's scale ({trend}) and the moderated σ the picture is "
        f"weighted with (prior dof {nu0}). A picture far above the "
        f"prior's line is a candidate for the corner test.",
        "corner noise per picture against tilt",
    )


# --------------------------------------------------------------------------- validation


def build_validation(ctx: Context) -> dict | Note:
    """Position and rotation RMS on held-out poses, before and after; predicted against
    actual."""
    v = ctx.result.get("validation")
    if not v:
        return Note("No validation on held-out poses in this result.")
    rows = []
    for label, key in (
        ("position RMS (µm)", "position_rms_um"),
        ("rotation RMS (arcsec)", "rotation_rms_arcsec"),
    ):
        d = v.get(key) or {}
        b, a = to_float(d.get("before")), to_float(d.get("after"))
        if math.isfinite(b) or math.isfinite(a):
            imp = fmt(b / a, ".3g") + "×" if math.isfinite(b) and a > 0 else "—"
            rows.append([label, fmt(b, ".4g"), fmt(a, ".4g"), imp])
    figure = None
    chi2 = to_float(v.get("mean_chi2_per_dof"))
    per_row = v.get("rows") or []
    if per_row:
        from spherical_calib.report import plots

        S = np.array([row["predicted_covariance"] for row in per_row], float)
        e = np.array([row["residual"] for row in per_row], float)
        png = plots.predicted_vs_actual(
            np.sqrt(np.trace(S[:, :3, :3], axis1=1, axis2=2)) * 1e3,
            np.linalg.norm(e[:, :3], axis=1) * 1e3,
            np.degrees(np.sqrt(np.trace(S[:, 3:, 3:], axis1=1, axis2=2))),
            np.degrees(np.linalg.norm(e[:, 3:], axis=1)),
        )
        figure = _figure(
            png,
            f"Each row's actual error against the σ the calibration predicts for it (the "
            f"estimate's uncertainty, the device's per-pose error and the measurement's noise). "
            f"Mean χ²/6 = {fmt(chi2, '.3g')}: 1 when the prediction is honest"
            f"{_referred(v, per_row)}.",
            "actual against predicted error of the validation rows",
        )
    return {
        "n_poses": str(v.get("n_poses", "?")),
        "label": str(v.get("label", "held-out")),
        "rows": rows,
        "pointing_elsewhere": ctx.mechanism.is_pointing and bool(v.get("pointing_arcmin")),
        "mean_chi2": fmt(chi2, ".3g") if math.isfinite(chi2) else None,
        "figure": figure,
    }


def _referred(v: dict, per_row: list) -> str:
    """The caption's "; referred to F(6, nu) (nu ...), X" where the rows' dof are finite."""
    nu = np.array([math.inf if r.get("reference_dof", "inf") == "inf"
                   else to_float(r["reference_dof"]) for r in per_row], float)  # fmt: skip
    eq = to_float(v.get("mean_chi2_equivalent_per_dof"))
    if not np.any(np.isfinite(nu)) or not math.isfinite(eq):
        return ""
    return (f"; referred to F(6, ν) (ν {dof_range_text(nu)}, what the noise model "
            f"estimated), {fmt(eq, '.3g')}")  # fmt: skip


# --------------------------------------------------------------------------- the list


@dataclass(frozen=True)
class Section:
    """One section of the page.

    Attributes:
        anchor: HTML id (and template ``<anchor>.html.j2``).
        title: Heading.
        build: Context -> template data, or a :class:`Note`.
        applies: Whether the section belongs to the report of this mechanism.
    """

    anchor: str
    title: str
    build: Callable[[Context], dict | Note]
    applies: Callable[[MechanismView], bool] = lambda m: True

    @property
    def template(self) -> str:
        return f"{self.anchor}.html.j2"


SECTIONS: tuple[Section, ...] = (
    Section("summary", "Summary", build_summary),
    Section("parameters", "Error parameters", build_parameters, lambda m: m.has_parameters),
    Section("poses", "Camera and target poses", build_poses),
    Section("correlation", "Correlations", build_correlation),
    Section(
        "identifiability", "Identifiability", build_identifiability, lambda m: m.has_parameters
    ),
    Section("residuals", "Residuals per pose", build_residuals),
    Section("maps", "Residual maps over the joints", build_maps, lambda m: len(m.joint_names) == 2),
    Section("pointing", "Pointing accuracy", build_pointing, lambda m: m.is_pointing),
    Section("outliers", "Outliers", build_outliers),
    Section("comparison", "Comparison of methods", build_comparison),
    Section("measurement", "Measurement system", build_measurement),
    Section("validation", "Validation", build_validation),
)


def sections_for(mechanism: MechanismView) -> list[Section]:
    """The sections of the report of a result of this mechanism, in page order."""
    return [s for s in SECTIONS if s.applies(mechanism)]


__all__: Sequence[str] = ("SECTIONS", "Context", "Note", "Section", "sections_for")
