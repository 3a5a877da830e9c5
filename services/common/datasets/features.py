"""The exported dataset's features (DESIGN §13): LeRobot feature specs and the per-episode columns.

Everything is exported at the control rate (``FPS`` = 50): every logged frame becomes one dataset
frame, bit for bit, and each camera holds its latest image until the next one (frames before a
camera's first image show that first image). Collection episodes log the VLA cameras at the control
rate, so nothing is held there; episodes logged with images at ``DATASET_IMAGE_HZ`` keep all their
50 Hz actions and repeat each image.

Hand sources are the ``hand_source`` feature, int64 ``[2]`` (left, right), each the index of the
source in ``embodiment.HAND_SOURCES`` (``HAND_SOURCE_CODES``: vla=0, copilot=1, teleop=2, hold=3). The
key has no ``observation.`` prefix so that policies do not take it as an input.
"""

from __future__ import annotations

from typing import Any, Final

from services.common import embodiment as emb

CODEBASE_VERSION: Final = "v3.0"
FPS: Final = emb.CONTROL_HZ
ROBOT_TYPE: Final = "dexmode_bimanual"
CHUNKS_SIZE: Final = 1000
DATA_FILES_SIZE_IN_MB: Final = 100
VIDEO_FILES_SIZE_IN_MB: Final = 200
EPISODES_PER_META_FILE: Final = 1000
DATA_PATH: Final = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH: Final = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH: Final = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
SOURCE_ID_COLUMN: Final = "source_episode_id"
"""Episodes-metadata column holding the episode-log id (how a later export skips what is already in)."""

HAND_SOURCE_CODES: Final = {name: i for i, name in enumerate(emb.HAND_SOURCES)}
CAMERA_KEYS: Final = {cam: f"observation.images.{cam}" for cam in emb.VLA_CAMERAS}
"""VLA camera -> video feature key, in the VLA's order."""

VECTORS: Final[dict[str, tuple[str, int, tuple[str, ...]]]] = {
    # feature key: (Frame attribute, dim, names)
    "observation.state": ("state", emb.STATE_DIM, emb.JOINT_NAMES),
    "observation.force": ("force", emb.FORCE_DIM, emb.FORCE_NAMES),
    "observation.tactile": ("tactile", emb.TACTILE_DIM, emb.TACTILE_NAMES),
    "action": ("action", emb.ACTION_DIM, emb.ACTION_NAMES),
}
"""The float32 vector features, each a field of ``Frame`` copied exactly."""
HAND_SOURCE_KEY: Final = "hand_source"
INDEX_KEYS: Final = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def features(video_info: dict[str, Any] | None = None) -> dict[str, dict[str, Any]]:
    """The ``features`` of ``meta/info.json``, in data-column order, then the videos.

    Args:
        video_info: the ``info`` block of every video feature (codec, pix_fmt ...), when known.
    """
    out: dict[str, dict[str, Any]] = {
        key: {"dtype": "float32", "shape": [dim], "names": list(names)} for key, (_, dim, names) in VECTORS.items()
    }
    out[HAND_SOURCE_KEY] = {"dtype": "int64", "shape": [2], "names": list(emb.SIDES)}
    out["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for key in INDEX_KEYS[1:]:
        out[key] = {"dtype": "int64", "shape": [1], "names": None}
    for key in CAMERA_KEYS.values():
        spec: dict[str, Any] = {
            "dtype": "video",
            "shape": list(emb.IMAGE_SHAPE),
            "names": ["height", "width", "channels"],
        }
        if video_info is not None:
            spec["info"] = dict(video_info)
        out[key] = spec
    return out


def data_keys() -> list[str]:
    """Columns of ``data/*.parquet``, in order (every feature but the videos)."""
    return [k for k, v in features().items() if v["dtype"] != "video"]
