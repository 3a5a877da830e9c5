"""Typed gRPC clients for every DexMoDE service; torch-free, so gateway images stay small (DESIGN §1)."""

from services.common.clients.vla import AsyncVlaClient, RetryPolicy, VlaClient, VlaMetadata, synthetic_observation

__all__ = ["AsyncVlaClient", "RetryPolicy", "VlaClient", "VlaMetadata", "synthetic_observation"]
