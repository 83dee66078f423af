"""Procedural rice and wheat capture scenes with ground truth (CONTRACTS §6)."""
