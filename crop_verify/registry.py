"""The names every part of crop-verify agrees on, defined once and importable without torch (the CLI's options,
config validation and results documents use them; the modules named beside each implement them)."""

BOUNDS = ("ibp", "crown")  # bound rules: crop_verify.bounds.RULES
BRANCHINGS = ("smart", "influence", "widest")  # split-dimension rules: crop_verify.branching.split_dims
