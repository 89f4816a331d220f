"""Calibration: a recording's wire parameters by least squares on the controllers' model, and the
excitation plan that makes every one of them show (``twin calibrate``, docs/calibration.md).

The package by idea: ``data`` (the measured steps of a recording), ``fit`` (the least squares,
standard errors, diffusion), ``report`` (identifiability, the table, the calibrated scenario),
``plan`` (the excitation run's scenario) and ``command`` (the command line)."""
