"""Recordings in: a ROS bag, or a video with a joint log, becomes a DATASET (SPEC §10).

- :mod:`.still`: the still periods of a joint stream (numpy);
- :mod:`.timing`: motion in the pictures, and the offset between the camera's and the joints'
  clocks (numpy);
- :mod:`.importer`: what both front ends share: scan the frames, find the still periods, choose
  and check one picture per period, write the DATASET atomically, the summary;
- :mod:`.bag` (``import-bag``, the optional ``rosbags`` library) and :mod:`.video`
  (``import-video``): the front ends;
- :mod:`.simulated`: simulated recordings of a device, written as bags or videos (tests,
  benchmarks).

Decoding pictures and reading videos is :mod:`spherical_calib.vision.frames` (cv2).
"""

from spherical_calib.recordings.importer import ImportOptions, ImportResult, import_recording

__all__ = ["ImportOptions", "ImportResult", "import_recording"]
