"""Tools over finished sets: read (``iter_samples``), build new sets (``shard``), verify, inspect, preview, and
dataset statistics."""
