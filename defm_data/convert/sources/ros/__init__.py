"""Depth from ROS recordings; used by the ``rosbag`` converter (``converters/rosbag.py``).

* :mod:`.bagreader` — one streaming, damage-tolerant reader over ROS 1 bags, rosbag2 directories (sqlite3, MCAP)
  and bare MCAP files;
* :mod:`.image_decode` — ``sensor_msgs/Image`` depth (16UC1, 32FC1, mono16; byte order and row padding);
* :mod:`.compressed_depth` — ``sensor_msgs/CompressedImage`` depth (plain PNG, compressedDepth PNG/RVL, 32FC1
  inverse-depth quantisation), plus encoders for tests and benchmarks;
* :mod:`.rvl` — the RVL codec (vectorised decoder and encoder);
* :mod:`.camera_info` — intrinsics from ``sensor_msgs/CameraInfo`` and the stamp matching rules.

Nothing is imported here, so ``import defm_data.convert.sources.ros`` stays cheap.
"""
