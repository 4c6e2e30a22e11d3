"""exo-mj: MuJoCo testbed for adaptive robust cascade force control of a hydraulic knee exoskeleton."""

__version__ = "0.1.0"
