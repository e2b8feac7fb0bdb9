from .pointpillars import BEVBackbone, PillarVFE, PointPillars, scatter_to_bev

__all__ = ["BEVBackbone", "PillarVFE", "PointPillars", "scatter_to_bev"]
