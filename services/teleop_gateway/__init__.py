"""The teleop gateway (DESIGN §12): operator devices in, robot joint targets out, feedback back to the devices.

Its core libraries are pure and stand on ``services.common`` alone: :mod:`.readings` (the device protocol's
messages, ``PROTOCOL.md``), :mod:`.calibration` (per-operator device-to-robot maps and how to solve them from a
recorded stream), :mod:`.retarget` (readings to ``TeleopTargets`` and back, for virtual operators) and
:mod:`.haptics` (the vibrotactile curve and the feedback overlays).
"""
