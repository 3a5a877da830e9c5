"""DexMoDE MuJoCo simulation: the 63-DoF robot, scenes, the simulator API and the in-hand RL env.

Rendering is offscreen; ``MUJOCO_GL`` defaults to ``egl`` (set it before the first mujoco import).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
