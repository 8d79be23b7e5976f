"""The camera's motion and its clock against the joints' (numpy): SPEC §10's time offset.

**Motion in the pictures.** c_k is the change between frames k - 1 and k (the mean absolute
difference of their block means, :func:`spherical_calib.vision.frames.image_change`). Still
frames differ by their noise only, so the still level is low and nearly constant; a moving
board changes every block on its edges. The pair (k - 1, k) shows motion when c_k exceeds
``MOTION_FACTOR`` times the 10th percentile of all c (the still level: a calibration
recording stands still far more than a tenth of the time) plus ``MIN_CHANGE`` grey levels (for
noise-free pictures, whose still level is 0).

**The offset.** The cameras's header stamps t_c and the joints' t_j may disagree by a constant:
the corrected camera time is t_c + o (``--time-offset`` gives o; SPEC §10). A motion seen in
both streams gives o twice over: in the joints it runs from the last steady reading of one
still period to the first of the next, (a, b); in the pictures from the first moving pair to
the last. Motion began between the first moving pair's two frames, so its start is taken as
their mean time, and likewise its end: (c, d). Each end is late or early by a detection lag
that is the same at a motion's start and at its end when the motion accelerates as it
decelerates (the joints' steadiness window widens (a, b) by half a window at both ends; the
image threshold narrows (c, d) by the same lag at both ends), so the *midpoints* agree up to o:
o_m = (a + b) / 2 - (c + d) / 2 for motion m. The estimate is the median of the o_m, its
standard error 1.25 sd / sqrt(M) (the median's, for normal scatter). A frame period T
quantises c and d by T / 2 each, so one motion's o_m scatters by about T / sqrt(24) and M
motions bring the estimate well within one frame period. (Eight simulated 8-stop recordings
at 10 Hz: errors within 15 ms, error / stated standard error of rms 1.3: the standard error
is a guide, a little optimistic, not a calibrated sigma.)

Matching: the camera's motions that overlap a joint motion widened by ``MAX_OFFSET_S`` on each
side are that motion's (merged into one interval); a camera motion claimed by two joint
motions is ambiguous and both are left out. Offsets larger than ``MAX_OFFSET_S`` are not
estimated: give them with ``--time-offset``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Still level -> motion threshold factor.
MOTION_FACTOR = 3.0
#: Added to the threshold, grey levels.
MIN_CHANGE = 0.5
#: Largest offset between the two clocks that is estimated, s.
MAX_OFFSET_S = 0.5
#: Fewest matched motions for an estimate.
MIN_MOTIONS = 3


@dataclass(frozen=True)
class FrameMotion:
    """Which frames show motion.

    Attributes:
        t: Frame times on the camera's clock, s. Shape (F,).
        change: Change from the previous frame, grey levels (NaN for the first). Shape (F,).
        threshold: Change above which a pair of frames shows motion, grey levels.
    """

    t: np.ndarray
    change: np.ndarray
    threshold: float

    @property
    def moving(self) -> np.ndarray:
        """Whether frame k differs from frame k - 1 by motion (False for the first). (F,)."""
        with np.errstate(invalid="ignore"):
            return np.nan_to_num(self.change, nan=0.0) > self.threshold

    @property
    def frame_period_s(self) -> float:
        """The median interval between frames, s (NaN for fewer than two frames)."""
        return float(np.median(np.diff(self.t))) if len(self.t) > 1 else float("nan")

    def still_frame(self, k: int) -> bool:
        """Whether frame k differs from neither neighbour by motion."""
        moving = self.moving
        return not moving[k] and not (k + 1 < len(moving) and moving[k + 1])

    def intervals(self) -> list[tuple[float, float]]:
        """The camera's motions: (start s, end s) on its clock, each end the mean time of the
        two frames it falls between."""
        m = self.moving
        edges = np.flatnonzero(np.diff(np.concatenate([[0], m.astype(np.int8), [0]])))
        out = []
        for k0, stop in zip(edges[::2], edges[1::2], strict=True):
            k1 = stop - 1
            out.append((0.5 * (self.t[k0 - 1] + self.t[k0]), 0.5 * (self.t[k1 - 1] + self.t[k1])))
        return out


def frame_motion(t: np.ndarray, change: np.ndarray) -> FrameMotion:
    """The motion threshold of a stream of frame changes (module docstring)."""
    t = np.asarray(t, float)
    change = np.asarray(change, float)
    finite = change[np.isfinite(change)]
    floor = float(np.percentile(finite, 10.0)) if finite.size else 0.0
    return FrameMotion(t, change, MOTION_FACTOR * floor + MIN_CHANGE)


@dataclass(frozen=True)
class OffsetEstimate:
    """The offset o added to the camera's times (SPEC §10).

    Attributes:
        offset_s: o, s.
        sigma_s: Its standard error, s (NaN when given or not estimated).
        given: Whether ``--time-offset`` gave it.
        motions: Per matched motion: (joint midpoint s, its o_m s).
        note: What was done, for the log (e.g. too few motions: 0 used).
    """

    offset_s: float
    sigma_s: float
    given: bool
    motions: tuple[tuple[float, float], ...] = ()
    note: str = ""

    def as_json(self) -> dict:
        """A JSON-ready record."""
        finite = np.isfinite(self.sigma_s)
        return {
            "offset_s": self.offset_s,
            "sigma_s": float(self.sigma_s) if finite else None,
            "given": self.given,
            "n_motions": len(self.motions),
            "per_motion_s": [round(o, 6) for _, o in self.motions],
            "note": self.note,
        }


def estimate_offset(
    joint_motions: list[tuple[float, float]], camera: FrameMotion
) -> OffsetEstimate:
    """Estimate o from the motions of both streams (module docstring).

    Args:
        joint_motions: (start, end) of each motion between the joints' periods, s.
        camera: The frames' motion.
    """
    cam = camera.intervals()
    claims: dict[int, list[int]] = {}
    for m, (a, b) in enumerate(joint_motions):
        for i, (c, d) in enumerate(cam):
            if c < b + MAX_OFFSET_S and d > a - MAX_OFFSET_S:
                claims.setdefault(i, []).append(m)
    ambiguous = {m for ms in claims.values() if len(ms) > 1 for m in ms}
    motions = []
    for m, (a, b) in enumerate(joint_motions):
        mine = [cam[i] for i, ms in claims.items() if ms == [m]]
        if m in ambiguous or not mine:
            continue
        c, d = min(x[0] for x in mine), max(x[1] for x in mine)
        motions.append((0.5 * (a + b), 0.5 * (a + b) - 0.5 * (c + d)))
    if len(motions) < MIN_MOTIONS:
        return OffsetEstimate(
            0.0,
            float("nan"),
            False,
            tuple(motions),
            f"only {len(motions)} motion(s) seen in both streams (at least {MIN_MOTIONS} "
            f"needed): no offset estimated, 0 used; give --time-offset if the clocks differ",
        )
    o = np.array([x[1] for x in motions])
    sigma = 1.2533 * float(np.std(o, ddof=1)) / np.sqrt(len(o))
    return OffsetEstimate(float(np.median(o)), sigma, False, tuple(motions))
