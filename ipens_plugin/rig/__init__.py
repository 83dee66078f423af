"""Capture rig data processor: RealSense or video in, posed metric nerfstudio dataset out."""
