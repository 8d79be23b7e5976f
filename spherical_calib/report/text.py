"""Readable text summaries of calibration results (value ± sigma in µm and millidegrees).

Generic over the mechanism like the HTML report: parameter names, units and held parameters
are read from the result (:mod:`.view`), never from the five-bar's list, except where a caller
hands bare vectors of the five-bar's 14 errors to :func:`parameter_table`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from spherical_calib.kinematics.geometry import IS_LENGTH, PARAMETER_NAMES
from spherical_calib.kinematics.rig import ALL_POSE_KEYS, rig_of
from spherical_calib.report import view


def unit_for(magnitude: float, is_length: bool) -> tuple[float, str]:
    """(factor from SI, unit) that reads best at this size: µm below 1 mm, mm below 1 m, else
    m; arcsec below 1', arcmin below 1°, else degrees."""
    a = abs(float(magnitude)) if math.isfinite(magnitude) else 0.0
    if is_length:
        return (1e6, "µm") if a < 1e-3 else (1e3, "mm") if a < 1.0 else (1.0, "m")
    deg = math.degrees(a)
    if deg < 1.0 / 60.0:
        return math.degrees(1.0) * 3600.0, "arcsec"
    return (math.degrees(1.0) * 60.0, "arcmin") if deg < 1.0 else (math.degrees(1.0), "°")


def format_quantity(value: float, is_length: bool, sigma: float | None = None,
                    signed: bool = True) -> str:  # fmt: skip
    """'+652.8 ± 3.1 µm', '+2.985 ± 0.02 °': SI in, the unit chosen by the larger of the
    value and its sigma (:func:`unit_for`)."""
    size = max(abs(value), abs(sigma) if sigma is not None and math.isfinite(sigma) else 0.0)
    k, u = unit_for(size, is_length)
    text = f"{value * k:+.4g}" if signed else f"{value * k:.4g}"
    if sigma is not None:
        text += f" ± {sigma * k:.2g}"
    return f"{text} {u}"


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
    columns: Sequence[tuple[str, np.ndarray, np.ndarray | None]],
    fixed: Sequence[str] | Mapping[str, str | None] = (),
    names: Sequence[str] | None = None,
    is_length: Sequence[bool] | None = None,
) -> str:
    """A table of error parameters: one (title, values (P,), sigmas (P,) or None) per column.

    Args:
        columns: Per column its title, the values (m, rad) and optionally their sigmas, in the
            order of ``names``. Shape (P,) each.
        fixed: Names of the held parameters, or name -> reason; they are tagged.
        names: The P parameter names (default: the five-bar's 14, SPEC §1.2).
        is_length: Per parameter, a length (m) rather than an angle (rad) (default: from the
            five-bar's table when ``names`` is the default, else from the names' prefixes).

    Returns:
        The table text, one line per parameter.
    """
    if names is None:
        names = PARAMETER_NAMES
        is_length = IS_LENGTH if is_length is None else is_length
    elif is_length is None:
        is_length = [view.parameter_is_length(n) for n in names]
    for title, vals, sig in columns:
        if len(vals) != len(names) or (sig is not None and len(sig) != len(names)):
            raise ValueError(f"column {title!r} has {len(vals)} values for {len(names)} names")
    reasons = dict(fixed) if isinstance(fixed, Mapping) else dict.fromkeys(fixed)
    width = max([10, *(len(n) + 1 for n in names)])
    widths = [max(len(t), 30 if s is not None else 16) for t, _, s in columns]
    head = f"{'parameter':<{width}}" + "".join(
        f"  {t:>{w}}" for (t, _, _), w in zip(columns, widths, strict=True)
    )
    lines = [head, "-" * len(head)]
    for k, name in enumerate(names):
        held = name in reasons
        cells = []
        for (_, vals, sig), w in zip(columns, widths, strict=True):
            s = None if sig is None or held else sig[k]
            cells.append(f"  {format_value(vals[k], bool(is_length[k]), s):>{w}}")
        tag = ""
        if held:
            tag = "  (held" + (f": {reasons[name]}" if reasons[name] else "") + ")"
        lines.append(f"{name:<{width}}" + "".join(cells) + tag)
    return "\n".join(lines)


def _pose_lines(data: Mapping) -> list[str]:
    lines = [f"{'pose':<14} {'translation (mm)':>30}   {'rotation vector (deg)':>30}"]
    for key in ALL_POSE_KEYS:
        if key not in data:
            continue
        from spherical_calib.kinematics.lie import so3_log

        T = np.asarray(data[key]["matrix"], dtype=float)
        t = " ".join(f"{v:+9.3f}" for v in T[:3, 3] * 1e3)
        w = " ".join(f"{v:+9.4f}" for v in np.degrees(so3_log(T[:3, :3])))
        lines.append(f"{key:<14} {t:>30}   {w:>30}")
    return lines


def per_pose_lines(per_pose: Mapping | None) -> list[str]:
    """The per-pose error terms with their tests (result.json's ``per_pose_error``, SPEC §11):
    a heading with the rule and one line a term: its sigma, its 95% interval (Satterthwaite's,
    :func:`~spherical_calib.kinematics.per_pose.sigma_interval`), LR statistic, p-value and
    verdict. Empty without terms."""
    from spherical_calib.kinematics.per_pose import format_interval, format_sigma

    terms = (per_pose or {}).get("terms") or []
    if not terms:
        return []
    tested = [t for t in terms if t.get("lr_statistic") is not None]
    family = ((per_pose or {}).get("test_size") or {}).get("family")
    level = f"{100 * view.to_float(family):.3g}%" if family is not None else "?"
    lines = [f"  per-pose error terms ({per_pose.get('test') or 'not tested'}):"]
    if not tested:
        lines[0] = "  per-pose error terms: none in the model (not tested)"
        return lines
    lines.append(f"    {'term':<24}{'sigma':>14}{'95% interval':>24}{'LR':>10}{'p-value':>10}"
                 f"  verdict")  # fmt: skip
    for t in tested:
        is_angle = t.get("unit") == "rad"
        sigma = view.to_float(t.get("sigma"))
        ci = t.get("interval_95")
        ci = format_interval(*map(view.to_float, ci), is_angle) if ci else "-"
        name = t["name"] if t.get("kind") != "joint reading" else f"{t['name']} reading"
        if t.get("supported"):
            verdict = f"supported at {level}"
        else:
            verdict = f"not supported at {level}" + (", kept" if sigma > 0 else ", held at 0")
        lines.append(f"    {name:<24}{format_sigma(sigma, is_angle):>14}{ci:>24}"
                     f"{view.to_float(t['lr_statistic']):>10.3g}"
                     f"{view.to_float(t['p_value']):>10.2g}  {verdict}")  # fmt: skip
    return lines


def result_summary(result, title: str | None = None, images: Sequence[str] | None = None) -> str:
    """The summary the calibrate command prints.

    Args:
        result: A :class:`~spherical_calib.calibration.result.CalibrationResult` or its
            result.json dict (anything with ``to_json_dict()``, or a mapping).
        title: First words of the first line (default "Calibration (<method>)").
        images: The picture of each row, to name the outliers (default: ``info.rows.image``).

    Returns:
        The text: state, noise model, parameter table (or the poses, for a device without
        parameters), residuals before/after and the outliers with their rule.
    """
    data = result if isinstance(result, Mapping) else result.to_json_dict()
    info = data.get("info") or {}
    mech = view.mechanism_view(data)
    head = title or f"Calibration ({view.method(data)})"
    state = "converged" if data.get("converged") else "DID NOT CONVERGE"
    reason = view.convergence_reason(data)
    n = view.n_rows(data)
    noise, source = view.noise_description(data)
    lines = [
        f"{head}: {state} after {data.get('iterations', '?')} iterations on "
        f"{n if n is not None else '?'} observations" + (f" ({reason})" if reason else ""),
        f"  device: {mech.name}",
        f"  noise: {noise or '?'}" + (f" ({source})" if source else "")
        + f"; robust kernel: {data.get('robust', '?')}",
        *per_pose_lines(data.get("per_pose_error")),
        "",
    ]  # fmt: skip
    params = view.parameters(data)
    if params:
        lines.append(
            parameter_table(
                [("estimate ± sigma", [p.value for p in params], [p.sigma for p in params])],
                {p.name: p.reason for p in params if p.fixed},
                names=[p.name for p in params],
                is_length=[p.is_length for p in params],
            )
        )
    else:
        lines += _pose_lines(data)
    lines.append("")
    res = data.get("residuals") or {}
    b, a = res.get("before") or {}, res.get("after") or {}

    def num(d: Mapping, key: str) -> float:
        return view.to_float(d.get(key))

    lines += [
        f"{'residuals (RMS over inliers)':<30} {'before':>12} {'after':>12}",
        f"{'  position':<30} {num(b, 'rms_position_um'):9.2f} µm "
        f"{num(a, 'rms_position_um'):9.2f} µm",
        f"{'  rotation':<30} {num(b, 'rms_rotation_arcsec'):7.2f} arcsec "
        f"{num(a, 'rms_rotation_arcsec'):6.2f} arcsec",
    ]
    if info.get("level") == "corner" and "pixel_rms_after" in info:
        lines.append(
            f"  corners: {view.to_float(info['pixel_rms_after']):.4f} px RMS per axis after "
            f"(the pose residuals compare with the PnP poses of the data set's camera)"
        )
    if "chi2_per_dof" in info:
        lines.append(
            f"  chi2 / dof after: {view.to_float(info['chi2_per_dof']):.3f} "
            "(1 when the noise model fits)"
        )
    out = view.outliers(data)
    images = images if images is not None else view.images(data)
    if out:
        where = [
            f"row {i + 1}" + (f" ({images[i]})" if images is not None and i < len(images) else "")
            for i in out
        ]
        lines.append(f"  outliers ({len(where)}): " + ", ".join(where))
    else:
        lines.append("  outliers: none")
    lines.append(f"  outlier rule: {view.outlier_rule(data)}")
    return "\n".join(lines)


def standoff_note(result) -> str | None:
    """With the camera on the platform, the camera's standoff along its own axis trades
    against the focal length: from corners seen with exact intrinsics it is pinned to well
    under a micrometre, below what any camera calibration supports (issue 26). The note for a
    corner-level result of that rig whose intrinsics were not refined (refined ones are in
    its info); None otherwise."""
    if (result.info.get("level") != "corner" or "intrinsics" in result.info
            or rig_of(result.mechanism) != "platform"):  # fmt: skip
        return None
    i = result.n_params + 2  # T_M_cam's [dt; dr] in the camera frame: tz along the axis
    sigma_um = float(np.sqrt(result.user_covariance[i, i])) * 1e6
    return (
        f"note: T_M_cam.tz, the camera's standoff along its axis, has sigma "
        f"{sigma_um:.2g} µm only if camera.json's intrinsics are exact: it trades against "
        f"the focal length. --refine-intrinsics counts the intrinsics' uncertainty."
    )
