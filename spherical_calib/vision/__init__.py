"""The vision measurement system: the targets (ChArUco, chessboard, AprilGrid, behind one
protocol), camera model, detection and PnP with pose covariance, the synthetic renderer,
intrinsic calibration and the accuracy studies.

The only package that imports cv2. This file imports nothing, so that the numpy-only modules
(:mod:`.target`, :mod:`.camera`) can be used without loading OpenCV. Module dependencies run
one way: target, camera -> board -> render, detect -> intrinsics, study, and nothing here
imports the io layer above (``spherical_calib.io.dataset`` reads the files with target and
camera; ``spherical_calib.pipeline`` runs detection over a whole DATASET and writes its files).
"""
