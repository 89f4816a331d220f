"""The plant: device physics written once (physics.py) and the FMU generated from it."""
