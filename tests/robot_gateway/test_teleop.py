"""The teleop inbox: freshness, the command version lockstep waits on, and a lost link."""

from __future__ import annotations

import threading
import time

import numpy as np

from services.common import embodiment as emb
from services.common.teleop import Pedals
from services.robot_gateway.teleop import TeleopInbox

ARM = np.full(2 * emb.ARM_DOF, 0.3, np.float32)
HAND = np.full(2 * emb.HAND_DOF, 0.7, np.float32)


def test_wait_newer_returns_on_the_next_command_or_after_the_timeout() -> None:
    inbox = TeleopInbox()
    t0 = time.monotonic()
    assert inbox.wait_newer(0, 0.05) == (0, None, Pedals()) and time.monotonic() - t0 >= 0.04  # the timeout
    threading.Timer(0.05, inbox.update, (1, ARM, None, None, Pedals(left=True))).start()
    t0 = time.monotonic()
    version, targets, pedals = inbox.wait_newer(0, 5.0)
    assert time.monotonic() - t0 < 2.0  # woken by the command, with its targets
    assert version == 1 and targets is not None and targets.arm is ARM and pedals.left
    assert inbox.wait_newer(0, 5.0)[0] == 1  # already newer: no wait
    inbox.update(7, None, HAND, None, None)
    assert (inbox.version, inbox.seq) == (2, 7)


def test_a_lost_link_holds_at_once_and_a_new_stream_starts_from_its_own_commands() -> None:
    inbox = TeleopInbox()
    inbox.update(1, ARM, HAND, None, Pedals(right=True))
    targets, pedals = inbox.fresh(10.0)
    assert targets is not None and targets.arm is ARM and pedals.right
    waiter = threading.Thread(target=inbox.wait_newer, args=(inbox.version, 30.0))
    waiter.start()
    inbox.mark_stale()  # the stream ended: well within the 10 s timeout
    waiter.join(2.0)
    assert not waiter.is_alive()  # a lockstep tick waiting for the operator holds at once
    assert inbox.link_down and inbox.fresh(10.0) == (None, Pedals())
    assert inbox.wait_newer(inbox.version, 5.0) == (1, None, Pedals())  # no waiting while the link is down
    version, targets, _ = inbox.wait_newer(0, 5.0)  # a command sent just before the stream ended still counts
    assert version == 1 and targets is not None and targets.arm is ARM
    inbox.mark_live()  # a new stream
    assert not inbox.link_down
    inbox.update(2, None, HAND * 0.5, None, None)
    targets, pedals = inbox.fresh(10.0)
    assert targets is not None and targets.arm is None  # the old stream's arm target is gone: the arm holds
    assert np.array_equal(targets.hand, HAND * 0.5) and not pedals.right
