"""2D segmenters behind one interface: frames + prompts -> per-frame label masks."""
