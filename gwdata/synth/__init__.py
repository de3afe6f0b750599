"""Synthetic ground-truth driving world: the exact truth behind the converter tests and the demo.

``World`` (world.py) defines the scene and all motion; ``raycast`` intersects rays with the ground plane and
oriented boxes; ``render`` shades hits into camera images and LiDAR sweeps.
"""

from gwdata.synth.world import (AgentState, PinholeCamera, SceneBox, World, camera_rotation, make_camera,
                                nuscenes_cameras, nuscenes_lidar_extrinsics, openscene_cameras,
                                paralleldomain_cameras, realdrivesim_camera)

__all__ = ["AgentState", "PinholeCamera", "SceneBox", "World", "camera_rotation", "make_camera",
           "nuscenes_cameras", "nuscenes_lidar_extrinsics", "openscene_cameras", "paralleldomain_cameras",
           "realdrivesim_camera"]
