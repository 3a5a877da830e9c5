"""Training data and loops for MoDE-VLA (the demo checkpoint: scripted tabletop episodes)."""
