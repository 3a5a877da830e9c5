import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.errors import DecodeError, ValidationError
from services.common.types import ActionChunk, HandCommand, HandObservation, Observation


def _obs(**kw):
    rng = np.random.default_rng(0)
    base = dict(
        images={c: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for c in emb.VLA_CAMERAS},
        prompt="pick up the gear",
        state=rng.normal(size=emb.STATE_DIM),
        force=rng.normal(size=emb.FORCE_DIM),
        tactile=rng.normal(size=emb.TACTILE_DIM),
        step=7,
        timestamp=0.14,
    )
    base.update(kw)
    return Observation(**base)


def test_observation_round_trip_raw():
    obs = _obs()
    back = Observation.from_proto(obs.to_proto("raw"))
    assert back.prompt == obs.prompt and back.step == 7
    for name in ("state", "force", "tactile"):
        assert np.array_equal(getattr(back, name), getattr(obs, name))
    for cam in emb.VLA_CAMERAS:
        assert np.array_equal(back.images[cam], obs.images[cam])


def test_observation_is_frozen_and_read_only():
    obs = _obs()
    with pytest.raises(AttributeError):
        obs.step = 3  # type: ignore[misc]
    with pytest.raises(ValueError):
        obs.state[0] = 1.0
    assert obs.state.dtype == np.float32


def test_base_alias_maps_to_head_left():
    img = np.zeros((224, 224, 3), np.uint8)
    assert list(_obs(images={"base": img}).images) == ["head_left"]


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"state": np.zeros(62)}, "state"),
        ({"force": np.zeros((14, 1))}, "force"),
        ({"tactile": np.full(60, np.nan)}, "tactile"),
        ({"images": {"nose_cam": np.zeros((2, 2, 3), np.uint8)}}, "images[nose_cam]"),
        ({"images": {"head_left": np.zeros((2, 2, 3), np.float32)}}, "images[head_left]"),
        ({"state": np.array(["a"] * 63)}, "state"),
    ],
)
def test_observation_rejects_bad_values(kw, field):
    with pytest.raises(ValidationError) as info:
        _obs(**kw)
    assert info.value.field == field


def test_observation_from_bad_proto_names_the_field():
    msg = _obs().to_proto()
    msg.state.data = msg.state.data[:-4]
    with pytest.raises(DecodeError, match="observation.state.data"):
        Observation.from_proto(msg)


def test_action_chunk_round_trip_and_trigger():
    actions = np.zeros((emb.ACTION_HORIZON, emb.ACTION_DIM), np.float32)
    actions[:, emb.TRIGGER] = 0.9
    chunk = ActionChunk(actions, step=12, checkpoint_id="ck", server_ms=3.5, expert_counts=np.arange(8))
    back = ActionChunk.from_proto(chunk.to_proto())
    assert back.horizon == 50 and back.step == 12 and back.checkpoint_id == "ck"
    assert np.array_equal(back.actions, actions) and np.all(back.trigger == np.float32(0.9))
    assert np.array_equal(back.expert_counts, np.arange(8))
    with pytest.raises(ValidationError):
        ActionChunk(np.zeros((50, 63)))


def test_hand_observation_and_command_round_trip():
    ho = HandObservation("right", np.ones(22), np.zeros(22), np.ones(30), skill="rotate", axis="z-", step=4)
    back = HandObservation.from_proto(ho.to_proto())
    assert (back.side, back.skill, back.axis, back.step) == ("right", "rotate", "z-", 4)
    assert np.array_equal(back.joint_pos, ho.joint_pos)
    hc = HandCommand("left", np.ones(22), np.full(22, 0.5), step=4, skill="hold")
    assert np.array_equal(HandCommand.from_proto(hc.to_proto()).delta, hc.delta)
    with pytest.raises(ValidationError, match="side"):
        HandObservation("middle", np.ones(22), np.zeros(22), np.ones(30))
    with pytest.raises(ValidationError, match="joint_pos"):
        HandObservation("left", np.ones(21), np.zeros(22), np.ones(30))
