"""Grasp models: built-in architectures and the adapter every audit talks to."""
