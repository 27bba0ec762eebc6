"""Helpers that only converters use: reading the publishers' depth files and side files, ray geometry, the
procedural renderer of the synthetic source, monocular depth estimation, and ROS / MCAP bags."""
