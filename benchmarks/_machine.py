"""What this machine charges for a thread hop: loopback TCP round trips, back to back and after an idle gap.

Shared by the serving benchmarks, so each prints the floor its RPC figures sit on.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import numpy as np


def loopback_wakeup(port: int) -> dict[str, float]:
    """Loopback TCP round trip between two processes, back to back and after a 50 ms idle gap.

    On a VM a halted vCPU takes a while to wake, and every thread hop of an RPC pays it after an idle gap;
    this separates what the machine charges from what the server does.
    """
    code = (
        "import socket,sys\n"
        f"s=socket.socket();s.setsockopt(socket.SOL_SOCKET,socket.SO_REUSEADDR,1);s.bind(('127.0.0.1',{port}))\n"
        "s.listen(1);c,_=s.accept();c.setsockopt(socket.IPPROTO_TCP,socket.TCP_NODELAY,1)\n"
        "while True:\n d=c.recv(65536)\n if not d: break\n if d.endswith(b'!'): c.sendall(b'y')\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        for _ in range(100):
            try:
                sock = socket.create_connection(("127.0.0.1", port))
                break
            except OSError:
                time.sleep(0.05)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        res: dict[str, float] = {}
        for label, gap in (("tcp_rtt_back_to_back_us", 0.0), ("tcp_rtt_after_50ms_idle_us", 0.05)):
            rtts = []
            for _ in range(40):
                time.sleep(gap)
                t0 = time.perf_counter()
                sock.sendall(b"x" * 999 + b"!")
                sock.recv(1)
                rtts.append(1e6 * (time.perf_counter() - t0))
            res[label] = float(np.percentile(np.asarray(rtts), 50))
        sock.close()
    finally:
        proc.wait(5)
    return res
