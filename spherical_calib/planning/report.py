"""Writing a plan: ``plan.csv`` (SPEC §6) and the self-contained ``plan.html``.

plan.csv has the mechanism's joint columns (``q1,q5`` for the five-bar), rad or m, one row per
picture in the order to take them. plan.html shows the planned poses, numbered in that order
and joined by the path, over the predicted pointing-error map of the calibration they give
(matplotlib, embedded as a base64 PNG), the candidate grid (usable and rejected), the predicted
sigmas and, when given, the set-up comparison.
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
from pathlib import Path

import numpy as np

from spherical_calib.planning.information import RAD_TO_ARCMIN
from spherical_calib.planning.plan import Comparison, Plan


def write_plan_csv(plan: Plan, path: str | os.PathLike) -> None:
    """Write plan.csv atomically (header of joint names, full float precision)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    try:
        with open(tmp, "w", encoding="utf-8", newline="") as f:
            f.write(",".join(plan.scene.mechanism.joint_names) + "\n")
            for row in plan.joints:
                f.write(",".join(repr(float(v)) for v in row) + "\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _axis_values(plan: Plan, q: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Joint values for plotting: degrees for angles, mm for lengths; and axis labels."""
    mech = plan.scene.mechanism
    is_angle = np.asarray(mech.joint_is_angle)
    scale = np.where(is_angle, 180.0 / math.pi, 1e3)
    labels = [
        f"{n} ({'deg' if a else 'mm'})" for n, a in zip(mech.joint_names, is_angle, strict=True)
    ]
    return np.asarray(q, float) * scale, labels


def plan_figure(plan: Plan) -> bytes:
    """The planned poses over the predicted pointing-error map (PNG bytes)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 6.0), dpi=100, layout="constrained")
    ax = fig.add_subplot()
    q, labels = _axis_values(plan, plan.joints)
    if plan.map_sigma_rad.size:
        g, _ = _axis_values(plan, plan.map_joints)
        n = int(round(math.sqrt(len(g))))
        X = g[:, 0].reshape(n, n)
        Y = g[:, 1].reshape(n, n)
        Z = (plan.map_sigma_rad * RAD_TO_ARCMIN).reshape(n, n)
        im = ax.pcolormesh(X, Y, Z, shading="gouraud", cmap="viridis")
        fig.colorbar(im, ax=ax, label="predicted pointing std (arcmin)")
    cand, _ = _axis_values(plan, plan.candidates)
    if cand.shape[1] >= 2:
        ok = plan.visibility.ok
        ax.plot(
            cand[ok, 0], cand[ok, 1], ".", color="white", ms=3, alpha=0.7, label="usable candidates"
        )
        if (~ok).any():
            ax.plot(
                cand[~ok, 0], cand[~ok, 1], "x", color="#d62728", ms=4, label="rejected candidates"
            )
        ax.plot(q[:, 0], q[:, 1], "-", color="#d62728", lw=1.5, label="path (order)")
        ax.plot(q[:, 0], q[:, 1], "o", mfc="#f5a623", mec="black", ms=8, label="planned")
        for k, (x, y) in enumerate(q[:, :2]):
            ax.annotate(str(k + 1), (x, y), fontsize=7, ha="center", va="center")
        lo, hi = cand[:, :2].min(axis=0), cand[:, :2].max(axis=0)
        pad = 0.05 * (hi - lo)
        ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
        ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
    ax.legend(fontsize=8, loc="upper right", framealpha=0.8)
    p = plan.prediction
    title = f"{len(q)} planned pictures"
    if p.pointing_rms_arcmin is not None:
        title += (
            f": predicted pointing RMS {p.pointing_rms_arcmin:.3f} arcmin, "
            f"max {p.pointing_max_arcmin:.3f}"
        )
    ax.set_title(title, fontsize=11, loc="left")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    return buf.getvalue()


def _fmt_sigma(value: float, is_length: bool) -> str:
    return f"{value * 1e6:.3f} µm" if is_length else f"{value * 180 / math.pi * 3600:.3f} arcsec"


def plan_html(plan: Plan, comparison: Comparison | None = None) -> str:
    """The self-contained page (no external reference)."""
    e = html.escape
    p = plan.prediction
    mech = plan.scene.mechanism
    png = base64.b64encode(plan_figure(plan)).decode("ascii")
    rows = []
    is_len = dict(zip(mech.parameter_names, np.asarray(mech.parameter_is_length), strict=True))
    for k in range(12):
        is_len[p.names[-12:][k]] = k % 6 < 3
    for name in list(mech.parameter_names) + list(p.names[-12:]):
        s = p.sigma[name]
        text = "held" if name in p.fixed else _fmt_sigma(s, bool(is_len[name]))
        rows.append(f"<tr><td>{e(name)}</td><td class=num>{e(text)}</td></tr>")
    q, labels = _axis_values(plan, plan.joints)
    joint_rows = "".join(
        "<tr><td>"
        + str(k + 1)
        + "</td>"
        + "".join(f"<td class=num>{v:.3f}</td>" for v in r)
        + "</tr>"
        for k, r in enumerate(q)
    )
    summary = [
        f"mechanism: {e(mech.name)}; placement: {e(plan.scene.source)}",
        f"corner noise {plan.scene.sigma_px:.3g} px per axis ({e(plan.scene.sigma_source)}); "
        f"criterion {e(plan.criterion)}: "
        f"{plan.value:.4g} (greedy start {plan.greedy_value:.4g}, {plan.swaps} exchanges)",
        f"{int(plan.visibility.ok.sum())} of {len(plan.candidates)} candidates usable (margin "
        f"{plan.constraints.margin_px:g} px, obliqueness <= "
        f"{plan.constraints.max_obliqueness_deg:g} deg, "
        f"{e(plan.placement.describe() if plan.placement else '')})",
        f"joint travel {plan.travel:.3f}; planned in {plan.seconds:.2f} s",
    ]
    if p.pointing_rms_arcmin is not None:
        summary.insert(
            0,
            f"<b>predicted pointing RMS {p.pointing_rms_arcmin:.3f} arcmin, "
            f"max {p.pointing_max_arcmin:.3f} arcmin</b>",
        )
    compare = ""
    if comparison is not None:
        compare = "<h2>Set-ups compared</h2><pre>" + e(comparison.table()) + "</pre>"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Picture plan</title>
<style>
body {{ font-family: sans-serif; max-width: 60em; margin: 2em auto; color: #222; }}
table {{ border-collapse: collapse; margin: 1em 0; }}
td, th {{ border-bottom: 1px solid #ddd; padding: 0.2em 0.8em; }}
td.num {{ text-align: right; font-variant-numeric: tabular-nums; }}
img {{ max-width: 100%; }}
</style></head><body>
<h1>Picture plan</h1>
<ul>{"".join(f"<li>{s}</li>" for s in summary)}</ul>
<figure><img src="data:image/png;base64,{png}" alt="planned poses over the predicted
pointing-error map"><figcaption>Planned poses (numbered in the order to take them) over the
predicted pointing std of the calibration they give.</figcaption></figure>
<h2>Pictures, in order</h2>
<table><tr><th>#</th>{"".join(f"<th>{e(x)}</th>" for x in labels)}</tr>{joint_rows}</table>
<h2>Predicted sigmas</h2>
<table><tr><th>unknown</th><th>sigma</th></tr>{"".join(rows)}</table>
{compare}
</body></html>
"""


def write_plan_report(
    plan: Plan, path: str | os.PathLike, comparison: Comparison | None = None
) -> None:
    """Write plan.html atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    try:
        tmp.write_text(plan_html(plan, comparison), encoding="utf-8")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
