"""The VR view in a real headless browser (Debian's chromium through chromedriver, driven by selenium).

A MuJoCo robot gateway renders the stereo head cameras; a device streams arm, glove and pedal readings through a
teleop gateway; the page must show both eyes' video, the torque and fingertip overlays, the pedal state and the
link. ``DEXMODE_VIEW_SCREENSHOT=path`` also saves the page's screenshot there (how ``docs/teleop/vr_view.png`` is
made).
"""

from __future__ import annotations

import os
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from services.common import embodiment as emb
from services.common.clients.robot import RobotGatewayClient
from services.common.net import free_port
from tests.robot_gateway import procs
from tests.teleop_gateway.test_gateway import ARM, GLOVE, Device

CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")
pytestmark = [
    pytest.mark.timeout(240),
    pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER), reason="chromium/chromedriver not installed (make tools)"),
]


def _browser() -> Any:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1280,760"):
        opts.add_argument(arg)
    return webdriver.Chrome(options=opts, service=Service(executable_path=str(CHROMEDRIVER)))


def test_the_vr_view_shows_stereo_video_overlays_pedals_and_link(tmp_path: Path, redis_url: str) -> None:
    rest, grpc_port, http, dev_grpc = free_port(), free_port(), free_port(), free_port()
    robot = procs.Proc("robot", [*procs.DEXMODE, "serve", "robot", "--backend", "mujoco", "--scene", "tabletop",
                                 "--port", str(rest), "--grpc-port", str(grpc_port), "--host", "127.0.0.1",
                                 "--vla-target", "", "--copilot-target", "", "--redis-url", redis_url],
                       tmp_path, {"MUJOCO_GL": "egl"}).start()  # fmt: skip
    teleop = None
    stop = threading.Event()
    try:
        procs.wait_http_ready(f"http://127.0.0.1:{rest}/readyz", robot, timeout=120)
        teleop = procs.Proc("teleop", [*procs.DEXMODE, "serve", "teleop", "--port", str(http), "--grpc-port",
                                       str(dev_grpc), "--host", "127.0.0.1", "--robot-url", f"http://127.0.0.1:{rest}",
                                       "--robot-grpc", f"127.0.0.1:{grpc_port}"], tmp_path).start()  # fmt: skip
        procs.wait_http_ready(f"http://127.0.0.1:{http}/readyz", teleop)
        with RobotGatewayClient(f"http://127.0.0.1:{rest}", None) as gw:
            eid = gw.create_episode({"task": "tabletop_pick", "mode": "teleop", "max_steps": 100_000})["id"]
            dev = Device(f"ws://127.0.0.1:{http}/v1/devices", station="lab-1", device="exo")

            def stream() -> None:
                while not stop.is_set():
                    dev.reading(arm=ARM, glove=GLOVE, pedals={"left": True, "right": False, "skill": "rotate"})
                    time.sleep(1 / emb.CONTROL_HZ)

            sender = threading.Thread(target=stream, daemon=True)
            sender.start()
            browser = _browser()
            try:
                browser.get(f"http://127.0.0.1:{http}/")
                t_end = time.monotonic() + 60
                stats: dict[str, Any] = {}
                while time.monotonic() < t_end:
                    stats = browser.execute_script("return window.dexmodeView")
                    if min(stats["frames"]) >= 10 and stats["telemetry"] >= 10:
                        break
                    time.sleep(0.2)
                assert min(stats["frames"]) >= 10 and stats["telemetry"] >= 10, stats
                widths = browser.execute_script(
                    "return ['head_left','head_right'].map(c => document.getElementById('img-' + c).naturalWidth)"
                )
                assert widths == [224, 224]
                assert browser.find_element("id", "link").text == "up"
                assert browser.find_element("id", "station").text == "lab-1"
                assert browser.find_element("id", "episode").text == eid
                assert "on" in browser.find_element("id", "pedal-left").get_attribute("class")
                assert "on" not in browser.find_element("id", "pedal-right").get_attribute("class")
                assert len(browser.find_elements("css selector", "#torque-left .bar, #torque-right .bar")) == 14
                assert len(browser.find_elements("css selector", "#tactile-left .bar, #tactile-right .bar")) == 10
                heights = browser.execute_script(
                    "return [...document.querySelectorAll('#torque-left .bar > i')].map(i => i.style.height)"
                )
                assert any(h not in ("", "0%") for h in heights), heights  # gravity loads the arm's joints
                shot = tmp_path / "vr_view.png"
                browser.save_screenshot(str(shot))
                assert shot.stat().st_size > 10_000
                if os.environ.get("DEXMODE_VIEW_SCREENSHOT"):
                    dst = Path(os.environ["DEXMODE_VIEW_SCREENSHOT"])
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(shot, dst)
            finally:
                browser.quit()
                stop.set()
                sender.join(5)
                dev.close()
                gw.stop_episode(eid)
    finally:
        stop.set()
        if teleop is not None:
            teleop.stop()
        robot.stop()
