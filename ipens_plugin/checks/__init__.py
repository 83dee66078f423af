"""Pre-flight checks: find every fault in a dataset, its prompts and masks in seconds, before training."""
