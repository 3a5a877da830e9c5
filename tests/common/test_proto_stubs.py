"""The committed stubs must be exactly what `make proto` generates from proto/."""

import filecmp
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_generated_stubs_are_not_stale(tmp_path):
    env_py = str(Path(sys.executable))
    subprocess.run(
        ["bash", str(ROOT / "scripts/gen_proto.sh"), str(tmp_path)],
        check=True,
        cwd=ROOT,
        env={"PYTHON": env_py, "PATH": "/usr/bin:/bin"},
    )
    committed = ROOT / "services/common/proto_gen/dexmode/v1"
    fresh = tmp_path / "dexmode/v1"
    names = sorted(p.name for p in fresh.iterdir() if p.suffix in (".py", ".pyi"))
    assert names == sorted(p.name for p in committed.iterdir() if p.suffix in (".py", ".pyi"))
    _, mismatch, errors = filecmp.cmpfiles(committed, fresh, names, shallow=False)
    assert not mismatch and not errors, f"stale stubs {mismatch}: run `make proto`"


def test_every_design_rpc_exists():
    from services.common.proto_gen.dexmode.v1 import copilot_pb2, robot_pb2, vla_pb2

    assert set(vla_pb2.DESCRIPTOR.services_by_name["VlaService"].methods_by_name) == {"Infer", "GetMetadata"}
    cop = copilot_pb2.DESCRIPTOR.services_by_name["CopilotService"].methods_by_name
    assert set(cop) == {"ListSkills", "Control", "Act"}
    assert cop["Control"].client_streaming and cop["Control"].server_streaming
    teleop = robot_pb2.DESCRIPTOR.services_by_name["RobotGatewayService"].methods_by_name["Teleop"]
    assert teleop.client_streaming and teleop.server_streaming
