"""world4v2x: V2X cooperative 3D detection with the World4V2X world model."""

__version__ = "0.1.0"
