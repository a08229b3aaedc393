"""Simulated tabletop scenes in pybullet: objects, hand proxies, triggers, camera, gripper."""
