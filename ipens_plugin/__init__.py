"""IPENS: interactive, annotation-free 3D organ segmentation and trait extraction for rice and wheat."""

from ipens_plugin import runtime

runtime.apply()

__version__ = "0.1.0"
