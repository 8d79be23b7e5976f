"""GTSAM factors for mechanism calibration (gtsam + numpy).

The factors know a *mechanism model* (parameters and joints -> platform pose and Jacobian, see
:mod:`factors.mechanism`), not any particular mechanism.
"""
