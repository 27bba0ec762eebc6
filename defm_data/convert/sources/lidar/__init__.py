"""LiDAR point clouds as depth frames: decoding clouds, and projecting them into a camera or a range image."""
