"""Calibration: a recording's wire parameters by least squares on the controllers' model, and the
excitation plan that makes every one of them show (``twin calibrate``, docs/calibration.md)."""
