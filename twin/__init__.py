"""nanowire-twin: co-simulation digital twin for ensemble control of nanowires."""

__version__ = "0.1.0"
