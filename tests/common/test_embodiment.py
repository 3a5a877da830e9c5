import pytest

from services.common import embodiment as emb
from services.common.names import UnknownNameError


def test_dims_and_slices_follow_design():
    assert emb.STATE_DIM == 63 and emb.ACTION_DIM == 64
    assert (slice(0, 14), slice(14, 58), slice(58, 63), 63) == (emb.ARM, emb.HAND, emb.BODY, emb.TRIGGER)
    assert emb.FORCE_DIM == 14 and emb.TACTILE_DIM == 60
    assert emb.ACTION_NAMES[emb.TRIGGER] == emb.TRIGGER_NAME


def test_groups_cover_state_exactly_once():
    covered = sorted(i for s in emb.GROUPS.values() for i in range(s.start, s.stop))
    assert covered == list(range(emb.STATE_DIM))
    assert len(set(emb.JOINT_NAMES)) == emb.STATE_DIM


def test_hand_joint_order():
    assert emb.HAND_JOINT_SUFFIXES[:5] == ("thumb_cmc_fe", "thumb_cmc_aa", "thumb_mcp_fe", "thumb_mcp_aa", "thumb_ip")
    assert emb.HAND_JOINT_SUFFIXES[5:9] == ("index_mcp_fe", "index_mcp_aa", "index_pip", "index_dip")
    assert emb.HAND_JOINT_SUFFIXES[17:] == ("pinky_cmc", "pinky_mcp_fe", "pinky_mcp_aa", "pinky_pip", "pinky_dip")
    assert emb.JOINT_NAMES[emb.RIGHT_HAND][0] == "right_thumb_cmc_fe"
    assert emb.JOINT_NAMES[emb.LEFT_ARM][3] == "left_elbow"
    assert emb.JOINT_NAMES[emb.NECK] == ("neck_yaw", "neck_pitch")


def test_tactile_layout():
    assert emb.tactile_slice("left", "thumb") == slice(0, 6)
    assert emb.tactile_slice("right", "pinky") == slice(54, 60)
    assert emb.TACTILE_NAMES[emb.tactile_slice("right", "index").start + 2] == "right_index_fz"


def test_joint_index_suggests_closest():
    assert emb.joint_index("left_elbow") == 3
    with pytest.raises(UnknownNameError, match="did you mean 'left_elbow'"):
        emb.joint_index("left_elbw")
