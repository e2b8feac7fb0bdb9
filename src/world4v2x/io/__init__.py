"""File formats: PCD point clouds and the frame yaml."""

from .pcd import PCDError, read_pcd, write_pcd

__all__ = ["PCDError", "read_pcd", "write_pcd"]
