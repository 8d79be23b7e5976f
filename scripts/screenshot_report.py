"""Render a calibration report in headless Chromium and save a full-page screenshot.

Checks the report as a person sees it (fonts, overlapping labels, table widths) in a real
browser. Without a result.json it builds a demonstration result: a simulated device with three
gross outliers, calibrated by both methods, with made-up measurement-system and validation
figures so that every section of the report is drawn.

Usage::

    python scripts/screenshot_report.py [result.json] [-o shot.png] [--html report.html]
        [--width 1280] [--docs docs/report_screenshot.png]

Chromium (Debian's ``chromium`` package) is looked up on PATH as ``chromium`` or
``chromium-browser`` (or given by ``--chromium``). The screenshot is taken with a tall window
and the blank space below the page is cropped away.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

#: Window height used for the "full page" shot; the blank rest is cropped.
MAX_HEIGHT_PX = 16000


def find_chromium(explicit: str | None = None) -> str | None:
    """The Chromium executable: ``explicit`` if given, else the first one on PATH."""
    if explicit:
        return explicit
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


def demo_result(seed: int = 3, n_grid: int = 7) -> dict:
    """A result.json dict with every optional section filled (truth, comparison, ...).

    Args:
        seed: Seed of the simulated device, noise and outliers.
        n_grid: The poses are an n_grid x n_grid grid over +-40 degrees.

    Returns:
        The factor-graph result dict with ``truth``, ``comparison`` (the first-order result),
        ``measurement`` and ``validation`` (illustrative figures) added.
    """
    from spherical_calib.api import calibrate
    from spherical_calib.io.observations import Observations
    from spherical_calib.kinematics.geometry import PARAMETER_NAMES
    from spherical_calib.simulation import random_device, simulate_observations

    rng = np.random.default_rng(seed)
    device = random_device(rng)
    g = np.radians(np.linspace(-40.0, 40.0, n_grid))
    q = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    obs, _ = simulate_observations(device, q, 2e-5, 1e-4, rng, n_outliers=3)
    images = [f"images/img_{i:03d}.png" for i in range(len(q))]
    obs = Observations.from_arrays(obs.q, obs.T_cam_target, obs.sigma_t, obs.sigma_r,
                                   image=images)  # fmt: skip
    result = calibrate(obs, "factor-graph", robust="huber").to_json_dict()
    result["comparison"] = calibrate(obs, "first-order", robust="huber").to_json_dict()
    result["truth"] = {
        "error_parameters": dict(zip(PARAMETER_NAMES, device.errors.vector.tolist(), strict=True))
    }
    n_used = len(q)
    result["measurement"] = {
        "corner_rms_px": 0.21,
        "n_images": n_used + 3,
        "n_used": n_used,
        "rejected": [
            {"image": "images/img_049.png", "reason": "no target found"},
            {"image": "images/img_050.png", "reason": "too few corners (5 < 6)"},
            {"image": "images/img_051.png", "reason": "unreadable image"},
        ],
        "reprojection_rms_px": np.abs(rng.normal(0.2, 0.05, n_used)).tolist(),
    }
    result["validation"] = {
        "n_poses": 12,
        "position_rms_um": {"before": 812.0, "after": 21.3},
        "rotation_rms_arcsec": {"before": 1532.0, "after": 24.1},
        "pointing_arcmin": {
            "before": np.abs(rng.normal(20.0, 5.0, 12)).tolist(),
            "after": np.abs(rng.normal(0.5, 0.2, 12)).tolist(),
        },
    }
    return result


def crop_blank_bottom(png: Path, margin_px: int = 24) -> tuple[int, int]:
    """Crop the uniform background below the page's content, in place.

    Args:
        png: The screenshot.
        margin_px: Blank rows kept under the content.

    Returns:
        (width, height) of the cropped image, pixels.
    """
    from PIL import Image

    with Image.open(png) as im:
        rgb = np.asarray(im.convert("RGB"))
    background = rgb[-1, 0]
    rows = np.flatnonzero(np.any(np.abs(rgb.astype(int) - background).sum(-1) > 30, axis=1))
    bottom = min(len(rgb), (int(rows[-1]) + 1 + margin_px) if rows.size else len(rgb))
    Image.fromarray(rgb[:bottom]).save(png)
    return rgb.shape[1], bottom


def screenshot(
    html_path: Path, png_path: Path, width: int = 1280, chromium: str | None = None
) -> tuple[int, int]:
    """Full-page screenshot of a local HTML file with headless Chromium.

    Args:
        html_path: The page.
        png_path: Where to write the PNG.
        width: Window width, CSS pixels.
        chromium: The browser executable (default: found on PATH).

    Returns:
        (width, height) of the cropped screenshot, pixels.

    Raises:
        FileNotFoundError: no Chromium found.
        RuntimeError: Chromium failed or wrote no picture.
    """
    exe = find_chromium(chromium)
    if exe is None:
        raise FileNotFoundError("chromium not found on PATH (apt-get install chromium)")
    png_path = Path(png_path).resolve()
    png_path.unlink(missing_ok=True)
    with tempfile.TemporaryDirectory() as profile:
        cmd = [
            exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run",
            "--hide-scrollbars", f"--user-data-dir={profile}", f"--screenshot={png_path}",
            f"--window-size={width},{MAX_HEIGHT_PX}", Path(html_path).resolve().as_uri(),
        ]  # fmt: skip
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    if not png_path.exists():
        raise RuntimeError(f"chromium wrote no screenshot (exit {proc.returncode}): "
                           f"{proc.stderr.strip()[-500:]}")  # fmt: skip
    return crop_blank_bottom(png_path)


def save_for_docs(png: Path, out: Path, max_bytes: int = 400_000) -> int:
    """A smaller copy for the README: the top of the page, cropped to the content column.

    The copy is scaled down (and, only if still too big, reduced to a 256-colour palette)
    until it is under ``max_bytes``.

    Args:
        png: The full screenshot.
        out: Where to write the copy.
        max_bytes: Size limit of the file.

    Returns:
        The file size, bytes.
    """
    from PIL import Image

    with Image.open(png) as im:
        rgb = np.asarray(im.convert("RGB"))
    ink = np.abs(rgb.astype(int) - rgb[0, 0]).sum(-1) > 30
    cols = np.flatnonzero(ink.any(axis=0))
    left, right = max(0, int(cols[0]) - 24), min(rgb.shape[1], int(cols[-1]) + 25)
    im = Image.fromarray(rgb[:, left:right])
    # The summary, the parameter table and the correlations: what a reader sees first.
    im = im.crop((0, 0, im.width, min(im.height, int(im.width * 2.0))))
    scale, palette = 0.75, False
    while True:
        small = im.resize((int(im.width * scale), int(im.height * scale)), Image.LANCZOS)
        if palette:
            small = small.quantize(colors=256, method=Image.Quantize.MEDIANCUT)
        small.save(out, optimize=True)
        size = out.stat().st_size
        if size < max_bytes or scale < 0.3:
            return size
        if not palette:
            palette = True
        else:
            scale *= 0.85


def main(
    result_json: str | None = None,
    output: str = "report_screenshot.png",
    html_out: str | None = None,
    width: int = 1280,
    docs: str | None = None,
    chromium: str | None = None,
) -> Path:
    """Build the report of ``result_json`` (or of a demo result) and screenshot it.

    Args:
        result_json: A result.json; None builds :func:`demo_result`.
        output: The screenshot PNG.
        html_out: Where to keep the HTML (default: a temporary file, removed afterwards).
        width: Browser window width, CSS pixels.
        docs: Also write a small copy (< 400 KB) here, e.g. ``docs/report_screenshot.png``.
        chromium: The browser executable (default: found on PATH).

    Returns:
        The screenshot's path.
    """
    from spherical_calib.io.result_json import read_result
    from spherical_calib.report.html import write_report

    result = read_result(result_json).data if result_json else demo_result()
    with tempfile.TemporaryDirectory() as tmp:
        html_path = Path(html_out) if html_out else Path(tmp) / "report.html"
        write_report(result, html_path)
        size = screenshot(html_path, Path(output), width=width, chromium=chromium)
    print(f"wrote {output} ({size[0]} x {size[1]} px)")
    if docs:
        n = save_for_docs(Path(output), Path(docs))
        print(f"wrote {docs} ({n / 1e3:.0f} KB)")
    return Path(output)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("result", nargs="?", help="result.json (default: a simulated demo)")
    parser.add_argument("-o", "--output", default="report_screenshot.png")
    parser.add_argument("--html", dest="html_out", help="also keep the HTML here")
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--docs", help="also write a small copy for the README here")
    parser.add_argument("--chromium", help="the browser executable")
    a = parser.parse_args()
    main(a.result, a.output, a.html_out, a.width, a.docs, a.chromium)
    sys.exit(0)
