from spherical_calib.exceptions import ConvergenceError, InputError

__all__ = ["ConvergenceError", "InputError"]
