"""Conversion: the converter API and registry, the engine (inputs → work units → shards + records → manifest),
its executors and curation. ``sources/`` holds the helpers only converters use (publishers' file formats, ray
geometry, the synthetic renderer, monocular depth, ROS bags)."""
