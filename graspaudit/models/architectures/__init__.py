"""The built-in grasp-detection architectures (layer names match their reference code)."""
