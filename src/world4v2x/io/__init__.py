"""File formats: PCD point clouds, the frame yaml and the simulator's world state (``world_state``)."""

from .pcd import PCDError, read_pcd, write_pcd

__all__ = ["PCDError", "read_pcd", "write_pcd"]
