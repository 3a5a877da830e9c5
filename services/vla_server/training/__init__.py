"""Training MoDE-VLA.

``dexmode train vla``: ``cli``, ``setup``, ``lerobot_data``, ``recipe``, ``trainer``, ``records``. The demo
checkpoint is made by the user's own pipeline (``scripts/make_demo_checkpoint.py``: collect, export, train).
"""
