"""Organ traits from labelled point clouds: preprocessing, meshing, volume, leaf length and width."""
