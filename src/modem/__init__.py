"""MoDem: visual model-based RL accelerated by a handful of demonstrations."""

__version__ = "0.1.0"
