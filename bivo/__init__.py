"""bivo: planning with occluded traffic agents (BiVO) on nuScenes."""

__version__ = "0.1.0"
