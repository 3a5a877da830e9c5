"""Episode-log records: validation with clear errors, and a bit-exact msgpack form."""

from __future__ import annotations

import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.episode_log import Event, Frame, ImageRecord, schema
from services.common.episode_log.synthetic import random_frame
from services.common.errors import ValidationError


def _kw(**over: object) -> dict[str, object]:
    kw: dict[str, object] = dict(
        step=3,
        state=np.zeros(emb.STATE_DIM, np.float32),
        action=np.zeros(emb.ACTION_DIM, np.float32),
        force=np.zeros(emb.FORCE_DIM, np.float32),
        tactile=np.zeros(emb.TACTILE_DIM, np.float32),
    )
    return kw | over


def test_frame_round_trip_is_bit_exact_including_nan() -> None:
    rng = np.random.default_rng(1)
    f = random_frame(7, rng)
    g = Frame.from_msgpack(f.to_msgpack())
    for name in ("state", "action", "vla_action", "force", "tactile"):
        assert getattr(g, name).tobytes() == getattr(f, name).tobytes()
        assert getattr(g, name).dtype == np.float32
    assert (g.step, g.hand_source, g.trigger, g.sim_time, g.wall_time) == (
        f.step,
        f.hand_source,
        f.trigger,
        f.sim_time,
        f.wall_time,
    )
    nochunk = Frame(**_kw())  # type: ignore[arg-type]
    assert np.isnan(nochunk.vla_action).all() and nochunk.equals(Frame.from_msgpack(nochunk.to_msgpack()))


def test_frame_copies_and_freezes_its_arrays() -> None:
    state = np.zeros(emb.STATE_DIM, np.float32)
    f = Frame(**_kw(state=state))  # type: ignore[arg-type]
    state[0] = 1.0
    assert f.state[0] == 0.0 and not f.state.flags.writeable


@pytest.mark.parametrize(
    ("override", "field", "words"),
    [
        ({"state": np.zeros(62, np.float32)}, "state", "shape [63]"),
        ({"action": np.zeros((64, 1), np.float32)}, "action", "shape [64]"),
        ({"force": np.zeros(emb.FORCE_DIM, np.int32)}, "force", "floating-point"),
        ({"tactile": np.zeros(emb.TACTILE_DIM, np.complex64)}, "tactile", "floating-point"),
        ({"state": np.full(emb.STATE_DIM, np.nan, np.float32)}, "state", "NaN"),
        ({"action": np.r_[np.zeros(63), np.inf].astype(np.float32)}, "action", "NaN or Inf"),
        ({"vla_action": np.full(emb.ACTION_DIM, np.inf, np.float32)}, "vla_action", "Inf"),
        ({"force": np.full(emb.FORCE_DIM, 1e39)}, "force", "NaN or Inf"),  # float64 overflowing float32
        ({"hand_source": ("vla", "autopilot")}, "hand_source", "vla"),
        ({"trigger": 1.5}, "trigger", "[0, 1]"),
        ({"trigger": float("nan")}, "trigger", "finite"),
        ({"step": -1}, "step", "0 <= step"),
        ({"step": True}, "step", "int"),
        ({"wall_time": float("inf")}, "wall_time", "finite"),
    ],
)
def test_bad_frames_are_rejected_with_the_field_named(override: dict[str, object], field: str, words: str) -> None:
    with pytest.raises(ValidationError) as err:
        Frame(**_kw(**override))  # type: ignore[arg-type]
    assert err.value.field == field and words in str(err.value)


def test_vla_action_may_be_partly_nan_and_float64_is_stored_as_float32() -> None:
    vla = np.zeros(emb.ACTION_DIM)
    vla[5] = np.nan
    f = Frame(**_kw(vla_action=vla, state=np.full(emb.STATE_DIM, 0.1)))  # type: ignore[arg-type]
    assert np.isnan(f.vla_action[5]) and f.vla_action.dtype == np.float32
    assert f.state[0] == np.float32(0.1)


def test_event_validation_and_round_trip() -> None:
    ev = Event("pedal", 12, {"pedal": "left", "pressed": True, "levels": [0.1, 0.2]}, wall_time=1.5)
    back = Event.from_msgpack(ev.to_msgpack(), seq=2)
    assert (back.kind, back.step, dict(back.payload), back.wall_time, back.seq) == (
        "pedal",
        12,
        dict(ev.payload),
        1.5,
        2,
    )
    with pytest.raises(ValidationError, match="unknown event kind 'explode'"):
        Event("explode", 0)
    with pytest.raises(ValidationError, match="msgpack"):
        Event("fault", 0, {"q": np.zeros(3)})
    with pytest.raises(ValidationError, match="str keys"):
        Event("fault", 0, {1: "x"})  # type: ignore[dict-item]


def test_image_record_validation_alias_and_round_trip() -> None:
    rgb = np.zeros((24, 32, 3), np.uint8)
    rgb[:, :16] = 200
    im = ImageRecord.from_rgb("base", 4, rgb)
    assert im.camera == "head_left"
    back = ImageRecord.from_msgpack(im.to_msgpack())
    assert back == im and back.rgb().shape == (24, 32, 3)
    with pytest.raises(ValidationError, match="unknown camera"):
        ImageRecord("belly", 0, im.jpeg)
    with pytest.raises(ValidationError, match="not a JPEG"):
        ImageRecord("head_left", 0, b"\x89PNG....")
    with pytest.raises(ValidationError, match="uint8"):
        ImageRecord.from_rgb("head_left", 0, rgb.astype(np.float32))


def test_entry_ids_are_derived_from_the_step() -> None:
    assert schema.entry_id(0) == "1-0" and schema.entry_id(41, 2) == "42-2"
    assert schema.parse_entry_id(b"42-2") == (41, 2)
    assert schema.frames_key("e1") == "dexmode:episode:e1:frames" and schema.meta_key("e1") == "dexmode:episode:e1"
    with pytest.raises(ValidationError):
        schema.check_episode_id("a:b")
