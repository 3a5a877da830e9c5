"""Redis writes of the episode log as plain, idempotent ops, and their pipelined application.

An op is a tuple, so that it queues cheaply and spills as msgpack:

- ``("x", key, entry_id, payload)``: ``XADD key entry_id m payload`` (never trimmed);
- ``("h", key, {field: value})``: ``HSET``;
- ``("hnx", key, field, value)``: ``HSETNX`` (keeps the first value, e.g. ``started_at``);
- ``("znx", key, score, member)``: ``ZADD NX``.

Every op is idempotent: ``HSET``/``HSETNX``/``ZADD NX`` trivially, and ``XADD`` because ids are
explicit. Redis refuses an ``XADD`` whose id is not above the stream's last id; when that entry is
present (``XRANGE id id``), the retry is counted as written. When it is absent, the write could only
land out of order; it is *rejected* and handed back so the writer can keep it in a dead-letter file.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack
import redis

from services.common.episode_log.schema import FIELD

Op = tuple[Any, ...]
_DUPLICATE = "equal or smaller"


def pack_op(op: Op) -> bytes:
    """The spill form of an op."""
    return msgpack.packb(op)


def unpack_op(body: bytes) -> Op:
    """Inverse of :func:`pack_op`."""
    return tuple(msgpack.unpackb(body))


@dataclass
class Applied:
    """Outcome of :func:`apply_ops`.

    Attributes:
        done: ops ``[:done]`` are settled (written, already present, or rejected); ``[done:]`` must be retried.
        duplicates: how many of them were already in Redis (retried writes).
        rejected: ops that can never be written in order (their id is below the stream top, entry absent).
        error: the Redis error that stopped at ``done``, if any (OOM, READONLY, ...).
    """

    done: int
    duplicates: int = 0
    rejected: list[Op] = field(default_factory=list)
    error: Exception | None = None


def _args(op: Op) -> tuple[Any, ...]:
    """The Redis command of an op."""
    kind = op[0]
    if kind == "x":
        return ("XADD", op[1], op[2], FIELD, op[3])
    if kind == "h":
        return ("HSET", op[1], *(x for kv in op[2].items() for x in kv))
    if kind == "hnx":
        return ("HSETNX", op[1], op[2], op[3])
    if kind == "znx":
        return ("ZADD", op[1], "NX", op[2], op[3])
    raise ValueError(f"unknown episode-log op {kind!r}")


_FIELD_RESP = b"$%d\r\n%b\r\n" % (len(FIELD), FIELD)


def _resp(conn: Any, op: Op) -> bytes:
    """RESP bytes of an op. XADD, the hot one, is packed here directly: an array of 5 bulk strings."""
    if op[0] != "x":
        return b"".join(conn.pack_command(*_args(op)))
    key, eid, payload = op[1].encode(), op[2].encode(), op[3]
    head = b"*5\r\n$4\r\nXADD\r\n$%d\r\n%b\r\n$%d\r\n%b\r\n" % (len(key), key, len(eid), eid)
    return b"%b%b$%d\r\n%b\r\n" % (head, _FIELD_RESP, len(payload), payload)


def _send(client: redis.Redis, ops: Sequence[Op]) -> list[Any]:
    """One write of all ops, then one reply each (a ``ResponseError`` in place of an error reply).

    A non-transactional pipeline, without redis-py's generic per-argument packing: twice the throughput.
    """
    pool = client.connection_pool
    conn = pool.get_connection()
    try:
        conn.send_packed_command([b"".join([_resp(conn, op) for op in ops])])
        out: list[Any] = []
        for _ in ops:
            try:
                out.append(conn.read_response())
            except redis.ResponseError as exc:  # an error reply; the stream of replies stays in step
                out.append(exc)
        return out
    except BaseException:
        conn.disconnect()  # replies may be left on the socket: never hand this connection out again
        raise
    finally:
        pool.release(conn)


def apply_ops(client: redis.Redis, ops: Sequence[Op]) -> Applied:
    """Send ``ops`` in one non-transactional pipeline, in order.

    Raises:
        redis.ConnectionError, redis.TimeoutError: Redis unreachable; nothing is settled, retry all
            (idempotent, so ops that did land are not duplicated).
    """
    if not ops:
        return Applied(0)
    results = _send(client, ops)
    done, dup_idx, error = len(ops), [], None
    for i, res in enumerate(results):
        if isinstance(res, redis.ResponseError):
            if ops[i][0] == "x" and _DUPLICATE in str(res):
                dup_idx.append(i)
            else:
                done, error = i, res
                break
    dup_idx = [i for i in dup_idx if i < done]
    if not dup_idx:
        return Applied(done, error=error)
    check = client.pipeline(transaction=False)
    for i in dup_idx:
        check.xrange(ops[i][1], ops[i][2], ops[i][2], count=1)
    present = check.execute()
    rejected = [ops[i] for i, hit in zip(dup_idx, present, strict=True) if not hit]
    return Applied(done, duplicates=len(dup_idx) - len(rejected), rejected=rejected, error=error)
