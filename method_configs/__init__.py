"""Method specifications registered with nerfstudio: ipens and ipens-lite."""
