"""Training MoDE-VLA.

``dexmode train vla``: ``cli``, ``setup``, ``lerobot_data``, ``recipe``, ``trainer``, ``records``. The demo
checkpoint: ``demo_checkpoint``, ``scripted``.
"""
