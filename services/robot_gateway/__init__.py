"""The robot gateway (DESIGN §1, §4, §8): control loop, backends, safety, arbitration, episodes, logging.

It is the only writer of robot commands. It imports no torch: it reaches the VLA and copilot
servers only through ``services.common.clients``.
"""
