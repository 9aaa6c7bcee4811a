"""data-tools: turn recordings into passive datasets, and look at them."""

from vision_mscp import __version__

__all__ = ["__version__"]
