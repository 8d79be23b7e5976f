"""The vision measurement system: ChArUco target, camera model, detection and PnP with pose
covariance, the synthetic renderer, intrinsic calibration and the accuracy study.

The only package that imports cv2. This file imports nothing, so that the numpy-only modules
(:mod:`.target`, :mod:`.camera`) can be used without loading OpenCV. Module dependencies run
one way: target, camera -> board -> render, detect -> pipeline, intrinsics, study (and
``spherical_calib.io.dataset`` reads the files with target and camera only).
"""
