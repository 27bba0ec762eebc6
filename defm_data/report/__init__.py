"""Seeing a set: a self-contained HTML report of sets and mixtures, and a Rerun recording of their frames in 3D."""
