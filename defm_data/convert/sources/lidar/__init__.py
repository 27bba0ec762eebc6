"""LiDAR point clouds as depth frames: decoding clouds, and projecting them into a camera or a range image.

Shared by the three LiDAR sources (``converters/kitti_lidar.py``, ``converters/pointclouds.py`` and the
PointCloud2 topics of ``converters/rosbag.py``):

* :mod:`.cloud` — the decoded cloud (points, optional ``ring``), its errors and the size limit on points;
* :mod:`.pointcloud2` — ``sensor_msgs/PointCloud2`` of any field layout, checked before anything is allocated;
* :mod:`.files` — ``.pcd`` (ascii / binary / binary_compressed), ``.ply``, ``.npy`` and KITTI ``.bin`` readers;
* :mod:`.sensors` — sensor models (rows, vertical field of view, columns) with their sources;
* :mod:`.extrinsics` — rigid LiDAR → camera transforms (checked), from matrices, quaternions or a YAML file;
* :mod:`.camera` — projection into a pinhole camera (planar z, closest point per pixel);
* :mod:`.rangeimage` — the spherical range image (range = ‖p‖, closest point per cell);
* :mod:`.kitti_calib` — KITTI raw calibration files → the dev kit's ``P_rect · R_rect_00 · Tr_velo_to_cam``;
* :mod:`.frames` — the options the three sources share and the one cloud → sample step.

Nothing is imported here, so ``import defm_data.convert.sources.lidar`` stays cheap.
"""
