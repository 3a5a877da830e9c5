"""Key maps: where each embodiment field sits in an openpi observation dict.

A key is looked up literally first (openpi's DROID style, ``"observation/state"``), then as a
``/``-separated path into nested dicts (ALOHA style, ``"images/cam_high"``). Images may be HWC or
CHW uint8. ``KEYMAPS`` holds the named maps; ``get_keymap`` also loads one from JSON.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from services.common import embodiment as emb
from services.common.arrays import frozen_array
from services.common.errors import ValidationError
from services.common.names import lookup
from services.common.types import Observation


@dataclass(frozen=True)
class OpenpiKeyMap:
    """Where each embodiment field sits in an openpi observation dict.

    Attributes:
        images: our camera (``emb.VLA_CAMERAS``) → openpi key.
        state: key of the ``[63]`` joint positions.
        force: key of the ``[14]`` arm torques; None = never sent.
        tactile: key of the ``[60]`` fingertip wrenches; None = never sent.
        prompt: key of the instruction.
        seed: optional key of an integer noise seed (absent: the server draws one).
        num_steps: optional key of the Euler step count.
        missing_sensors: ``zeros`` fills an absent force/tactile with zeros (robots without those
            sensors); ``error`` rejects the observation.
    """

    name: str
    images: Mapping[str, str]
    state: str = "state"
    force: str | None = "force"
    tactile: str | None = "tactile"
    prompt: str = "prompt"
    seed: str = "seed"
    num_steps: str = "num_steps"
    missing_sensors: Literal["zeros", "error"] = "zeros"
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        missing = [c for c in emb.VLA_CAMERAS if c not in self.images]
        if missing:
            raise ValueError(f"key map {self.name!r} has no key for cameras {missing}")
        if self.missing_sensors not in ("zeros", "error"):
            raise ValueError(f"missing_sensors must be 'zeros' or 'error', got {self.missing_sensors!r}")

    @classmethod
    def from_json(cls, path: str | Path) -> OpenpiKeyMap:
        """Load ``{"images": {"head_left": "...", ...}, "state": "...", ...}`` from a JSON file."""
        d = json.loads(Path(path).read_text())
        d.setdefault("name", Path(path).stem)
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "images": dict(self.images),
            "state": self.state,
            "force": self.force,
            "tactile": self.tactile,
            "prompt": self.prompt,
            "seed": self.seed,
            "num_steps": self.num_steps,
            "missing_sensors": self.missing_sensors,
        }

    def observation(self, d: Mapping[str, Any]) -> tuple[Observation, int | None, int]:
        """Map one openpi observation dict to ``(Observation, seed or None, num_steps)``."""
        if not isinstance(d, Mapping):
            raise ValidationError("observation", f"expected a dict, got {type(d).__name__}")
        images = {cam: _image(key, _require(d, key)) for cam, key in self.images.items()}
        prompt = _lookup(d, self.prompt)
        if isinstance(prompt, bytes):
            prompt = prompt.decode("utf-8", errors="replace")
        if not isinstance(prompt, str):
            raise ValidationError(self.prompt, f"expected a string prompt, got {type(prompt).__name__}")
        seed, steps = _lookup(d, self.seed), _lookup(d, self.num_steps)
        obs = Observation(
            images=images,
            prompt=prompt,
            state=frozen_array(self.state, _require(d, self.state), (emb.STATE_DIM,)),
            force=self._sensor(d, self.force, emb.FORCE_DIM),
            tactile=self._sensor(d, self.tactile, emb.TACTILE_DIM),
        )
        return obs, None if seed is None else _int(self.seed, seed), 0 if steps is None else _int(self.num_steps, steps)

    def _sensor(self, d: Mapping[str, Any], key: str | None, dim: int) -> np.ndarray:
        value = None if key is None else _lookup(d, key)
        if value is None:
            if self.missing_sensors == "error":
                raise ValidationError(key or "sensor", "missing")
            return np.zeros(dim, np.float32)
        return frozen_array(key or "sensor", value, (dim,))


def _lookup(d: Mapping[str, Any], key: str) -> Any:
    if key in d:
        return d[key]
    node: Any = d
    for part in key.split("/"):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def _require(d: Mapping[str, Any], key: str) -> Any:
    value = _lookup(d, key)
    if value is None:
        raise ValidationError(key, f"missing (present keys: {sorted(map(str, d))})")
    return value


def _image(key: str, value: Any) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype != np.uint8:
        raise ValidationError(key, f"expected a uint8 image, got dtype {arr.dtype}")
    if arr.ndim == 3 and arr.shape[0] == 3 and arr.shape[2] != 3:
        arr = arr.transpose(1, 2, 0)  # CHW (openpi's ALOHA layout) → HWC
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValidationError(key, f"expected [H, W, 3] or [3, H, W] uint8, got {list(arr.shape)}")
    return np.ascontiguousarray(arr)


def _int(key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValidationError(key, f"expected an integer, got {type(value).__name__}")
    return int(value)


KEYMAPS: dict[str, OpenpiKeyMap] = {
    # openpi's bimanual (ALOHA) convention: nested "images" dict, cam_high is the head view.
    "aloha": OpenpiKeyMap(
        name="aloha",
        images={
            "head_left": "images/cam_high",
            "wrist_left": "images/cam_left_wrist",
            "wrist_right": "images/cam_right_wrist",
        },
    ),  # fmt: skip
    # DROID-style flat keys with our own camera names.
    "dexmode": OpenpiKeyMap(
        name="dexmode",
        images={cam: f"observation/images/{cam}" for cam in emb.VLA_CAMERAS},
        state="observation/state",
        force="observation/force",
        tactile="observation/tactile",
    ),
}
"""Named key maps; ``aloha`` is the default."""


def get_keymap(name_or_path: str) -> OpenpiKeyMap:
    """A named key map, or one loaded from a ``.json`` path.

    Raises:
        UnknownNameError: no key map has that name; the message offers the closest.
    """
    if name_or_path.endswith(".json"):
        return OpenpiKeyMap.from_json(name_or_path)
    return lookup(KEYMAPS, name_or_path, "openpi key map", cutoff=0.3)
