"""The MoDE-VLA inference server (DESIGN §1, §3): one engine per device, gRPC + openpi websocket adapters.

Heavy modules (torch) load only when imported: ``from services.vla_server.engine import VlaEngine``.
"""
