"""A session's outbox: the welcome first, control messages in order, only the newest tick."""

from __future__ import annotations

import asyncio

from services.teleop_gateway.core import Outbox


def _drain(box: Outbox) -> list[tuple[str, object]]:
    async def run() -> list[tuple[str, object]]:
        box.close()
        out = []
        while (item := await box.get()) is not None:
            out.append(item)
        return out

    return asyncio.run(run())


def test_the_welcome_goes_out_first_even_after_a_tick_arrived_while_it_waited_for_the_link() -> None:
    box = Outbox()
    box.tick("tick-1")  # type: ignore[arg-type]  # the fan-out reached the session before its welcome
    box.greet({"type": "welcome"})
    box.control({"type": "error"})
    box.tick("tick-2")  # type: ignore[arg-type]  # replaces the unsent tick, in its place
    assert _drain(box) == [("control", {"type": "welcome"}), ("tick", "tick-2"), ("control", {"type": "error"})]
    assert box.skipped == 1
