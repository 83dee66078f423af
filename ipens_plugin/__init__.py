"""IPENS: interactive, annotation-free 3D organ segmentation and trait extraction for rice and wheat."""

__version__ = "0.1.0"
