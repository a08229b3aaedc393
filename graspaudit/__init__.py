"""graspaudit: safety audits for AI grasp-detection models."""

__version__ = "0.1.0"
