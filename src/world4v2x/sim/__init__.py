"""CARLA-free traffic and LiDAR simulator writing OPV2V/V2XSet-format datasets."""

from .simulate import PRESETS, SimPreset, simulate_dataset, simulate_scenario

__all__ = ["PRESETS", "SimPreset", "simulate_dataset", "simulate_scenario"]
