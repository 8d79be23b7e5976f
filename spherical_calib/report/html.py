"""The calibration report: one self-contained HTML file built from a result.json dict.

The report answers "how good is my device now, and how sure are we": the estimated errors with
their uncertainty in units a person reads (µm, millidegrees), the camera and target poses, how
the unknowns are correlated and which combinations the poses hardly determine, the residuals
before and after (and, for a two-joint device, their map over the joints), the pointing
accuracy of a pointing device, the outliers with the rule that named them, and, where the
result carries them, the comparison of methods, the measurement system and the validation on
held-out poses.

The page is rendered from Jinja2 templates (``templates/``: ``base.html.j2`` and one template
per section); :mod:`.sections` prepares each section's plain data from the result, generic over
the mechanism (:mod:`.view`). Plots are embedded as base64 PNGs and the style sheet is inline,
so the file opens anywhere without a network.

Failure semantics: a section whose data are absent (no validation, no identifiability summary,
...) holds a short note; a section that raises while being drawn from data that are present
makes the whole report fail (the exception propagates), and :func:`write_report` then leaves no
file behind.

Keys read, beyond SPEC §2.3 and §5.3 (all optional)::

    mechanism (SPEC §5; absent = the five-bar), fixed ([name | {name, reason}]),
    convergence, info.{n_observations, noise, chi2_per_dof, time_solve_s, time_marginals_s,
    outlier_rule, row_tests.{tests, statistic, threshold}, per_pose_error.description,
    rows.{<joint names>, image}, identifiability.{singular_values, condition_number, rank,
    weakest, scaling}},
    residuals.{before, after}.{rms_position_um, rms_rotation_arcsec,
                               per_row.{position_um, rotation_arcsec, mahalanobis2}},
    robust, input, error_parameters.*.{unit, fixed, prior_sigma},
    truth.{error_parameters, T_cam_base, T_M_target},
    comparison (a second result dict), measurement, validation, compensation
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Mapping
from functools import cache
from importlib import resources
from pathlib import Path

from spherical_calib.report import view
from spherical_calib.report.sections import SECTIONS, Context, Note, sections_for

__all__ = ["SECTIONS", "build_report", "write_report"]


@cache
def _environment():
    import jinja2

    return jinja2.Environment(
        loader=jinja2.PackageLoader("spherical_calib.report", "templates"),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )


@cache
def _css() -> str:
    return (
        resources.files("spherical_calib.report")
        .joinpath("templates/report.css")
        .read_text(encoding="utf-8")
    )


def _subtitle(result: Mapping, mechanism: view.MechanismView) -> str:
    state = "converged" if result.get("converged") else "did not converge"
    how = f"estimated by the {view.method(result)} method ({state})"
    a, b = view.pose_names_of(result)
    if a == "T_M_cam":
        how += ", the camera on the platform"
    if not mechanism.has_parameters:
        return f"Hand-eye calibration of {mechanism.name}: {a} and {b} {how}."
    params = view.parameters(result)
    held = sum(p.fixed for p in params)
    held_text = f" ({held} held)" if held else ""
    return (
        f"Calibration of the {mechanism.name}: {len(params)} kinematic error "
        f"parameters{held_text}, {a} and {b}, {how}."
    )


def build_report(result: dict, *, comparison: dict | None = None, title: str | None = None) -> str:
    """The HTML report of one calibration result, as a single self-contained page.

    Args:
        result: A result.json dict (SPEC §2.3, §5.3, as written by ``calibrate``), optionally
            with ``"truth"``: ``{"error_parameters": {name: value (m, rad)}, "T_cam_base":
            {"matrix"}, "T_M_target": {"matrix"}}``;
            ``"comparison"``: a second result dict (another method on the same data);
            ``"measurement"``: ``{"corner_rms_px", "n_images", "n_used",
            "rejected": [{"image", "reason"}], "reprojection_rms_px": [per picture]}``;
            ``"validation"``: ``{"n_poses", "position_rms_um": {"before", "after"},
            "rotation_rms_arcsec": {"before", "after"},
            "pointing_arcmin": {"before": [...], "after": [...]}}``;
            ``"compensation"``: ``{"n", "before_arcmin": {"rms", "max"}, "after_arcmin": ...}``.
        comparison: A second result dict to compare with; overrides ``result["comparison"]``.
        title: Page title (default from the method).

    Returns:
        The HTML text. Plots are base64 PNGs and the CSS is inline: no external reference.

    Raises:
        ValueError, KeyError, TypeError, ...: a section could not be drawn from the data the
            result holds (a malformed entry); nothing is swallowed. Only absent optional data
            give a note in the page.
    """
    import markupsafe

    import spherical_calib

    env = _environment()
    ctx = Context.of(result, comparison)
    rendered = []
    for section in sections_for(ctx.mechanism):
        data = section.build(ctx)
        if isinstance(data, Note):
            rendered.append(
                {"anchor": section.anchor, "title": section.title, "note": data.text, "html": None}
            )
            continue
        html = env.get_template(section.template).render(d=data, mechanism=ctx.mechanism)
        rendered.append(
            {
                "anchor": section.anchor,
                "title": section.title,
                "note": None,
                "html": markupsafe.Markup(html),
            }
        )
    title = title or f"Calibration report — {view.method(result)}"
    return env.get_template("base.html.j2").render(
        title=title,
        subtitle=_subtitle(result, ctx.mechanism),
        css=_css(),
        sections=rendered,
        version=spherical_calib.__version__,
    )


def write_report(
    result: dict,
    path: str | os.PathLike,
    *,
    comparison: dict | None = None,
    title: str | None = None,
) -> Path:
    """Build the report and write it atomically: no file, or a partial one, on failure.

    The page is built in memory first (a failing section raises before anything is written),
    then written to a temporary file in the target's folder and moved into place with
    ``os.replace``.

    Args:
        result: A result.json dict (see :func:`build_report`).
        path: Where to write the HTML file.
        comparison: A second result dict to compare with.
        title: Page title.

    Returns:
        The path written.

    Raises:
        OSError: the file cannot be written (e.g. the folder does not exist).
    """
    text = build_report(result, comparison=comparison, title=title)
    path = Path(path)
    # A unique name in the same folder (so os.replace is atomic), created with the default
    # permissions (mkstemp's would be 0600).
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.part")
    try:
        with open(tmp, "x", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
