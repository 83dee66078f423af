"""Radiance fields of IPENS (the CPU-practical lite field; nerfacto stays nerfstudio's)."""
