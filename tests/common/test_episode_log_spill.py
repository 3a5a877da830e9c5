"""The spill file: order across segments, partial commits, recovery of leftovers, torn and corrupt records."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from services.common.episode_log.spill import SpillLog


def _drain(spill: SpillLog, per_peek: int = 3) -> list[bytes]:
    out: list[bytes] = []
    while batch := spill.peek(per_peek):
        out += batch
        spill.commit(len(batch))
    assert spill.drained()
    return out


def test_order_is_prepend_then_appends_across_segments(tmp_path: Path) -> None:
    spill = SpillLog(tmp_path)
    for seq in range(10, 15):
        spill.append(seq, b"new%d" % seq)
    spill.prepend(3, [b"old%d" % i for i in range(3, 10)])  # what memory held when Redis went away
    assert len(spill) == 12 and [p.name for p in spill.segments] == [f"{3:020d}.spill", f"{10:020d}.spill"]
    assert _drain(spill) == [b"old%d" % i for i in range(3, 10)] + [b"new%d" % i for i in range(10, 15)]
    assert len(spill) == 0 and not list(tmp_path.iterdir())
    spill.append(20, b"x")
    with pytest.raises(RuntimeError, match="order"):
        spill.prepend(25, [b"too new"])  # memory is always older than the disk


def test_partial_commit_replays_the_rest(tmp_path: Path) -> None:
    spill = SpillLog(tmp_path)
    for seq in range(6):
        spill.append(seq, b"r%d" % seq)
    assert spill.peek(4) == [b"r0", b"r1", b"r2", b"r3"]
    spill.commit(1)  # Redis took one, then failed
    assert spill.peek(10) == [b"r1", b"r2", b"r3", b"r4", b"r5"] and len(spill) == 5


def test_leftovers_are_recovered_in_order_with_the_next_seq(tmp_path: Path) -> None:
    first = SpillLog(tmp_path)
    for seq in range(100, 104):
        first.append(seq, b"a%d" % seq)
    first.close()  # process "crashed": files stay
    again = SpillLog(tmp_path)
    assert len(again) == 4 and again.next_seq == 104
    again.append(again.next_seq, b"b")  # a new segment, after the leftovers
    assert _drain(again) == [b"a100", b"a101", b"a102", b"a103", b"b"]


@pytest.mark.parametrize("damage", ["torn", "crc"])
def test_a_damaged_leftover_segment_ends_early_and_replay_goes_on(
    tmp_path: Path, damage: str, caplog: pytest.LogCaptureFixture
) -> None:
    first = SpillLog(tmp_path)
    for seq in range(3):
        first.append(seq, b"good%d" % seq)
    first.close()
    seg = first.segments[0]
    data = seg.read_bytes()
    if damage == "torn":
        seg.write_bytes(data[:-3])  # power loss in the middle of the last record
    else:
        seg.write_bytes(data[:-1] + bytes([data[-1] ^ 0xFF]))
    with caplog.at_level(logging.ERROR):
        again = SpillLog(tmp_path)
    assert len(again) == 2 and again.corrupt == 1
    assert "torn record" in caplog.text or "CRC mismatch" in caplog.text
    again.append(again.next_seq, b"later")
    assert _drain(again) == [b"good0", b"good1", b"later"]
