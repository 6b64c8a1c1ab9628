"""A secure cell across three "machines": network namespaces joined by veth links on a bridge.

The router and the manager (and the recorder) live in one namespace, the sensor units in a
second and the sim in a third; they meet only over the private 10.77.0.0/24, which exists only
inside these namespaces. Every namespace (and with it every link) is deleted at teardown.
"""

from __future__ import annotations

import shutil
import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from agents.cell.launcher import Processes, netfusion_command
from agents.cell.security import ProfileOptions, cell_commands, write_profile
from protocol.keys import default_unit_id

pytestmark = pytest.mark.cell  # every test here starts processes of a cell

SUBNET = "10.77.0"
CAMERAS = ["cam-xz", "cam-yz", "cam-xy"]
TASK_TIMEOUT_S = 90.0


def ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip()}")


def _skip_without_netns() -> None:
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command on this machine")
    probe = f"nfp-{uuid.uuid4().hex[:6]}"
    try:
        ip("netns", "add", probe)
    except RuntimeError as exc:
        pytest.skip(f"network namespaces are not permitted here: {exc}")
    ip("netns", "del", probe)


@pytest.fixture
def machines() -> Iterator[dict[str, str]]:
    """Namespaces `hub` (bridge, 10.77.0.1), `sensors` (.2) and `world` (.3)."""
    _skip_without_netns()
    tag = uuid.uuid4().hex[:6]
    names = {"hub": f"nfh-{tag}", "sensors": f"nfs-{tag}", "world": f"nfw-{tag}"}
    made: list[str] = []
    try:
        for ns in names.values():
            ip("netns", "add", ns)
            made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        hub = names["hub"]
        ip("-n", hub, "link", "add", "br0", "type", "bridge")
        ip("-n", hub, "addr", "add", f"{SUBNET}.1/24", "dev", "br0")
        ip("-n", hub, "link", "set", "br0", "up")
        for n, machine in enumerate(("sensors", "world"), start=2):
            near, far = f"v{machine[0]}-{tag}", f"v{machine[0]}p-{tag}"
            # both ends are made inside the namespaces: nothing touches the host's links
            ip("-n", hub, "link", "add", near, "type", "veth", "peer", "name", far,
               "netns", names[machine])
            ip("-n", hub, "link", "set", near, "master", "br0", "up")
            ip("-n", names[machine], "addr", "add", f"{SUBNET}.{n}/24", "dev", far)
            ip("-n", names[machine], "link", "set", far, "up")
        yield names
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_secure_cell_across_namespaces(machines: dict[str, str], tmp_path: Path) -> None:
    profile = write_profile(
        tmp_path / "profile",
        ProfileOptions(root="nfx", host=f"{SUBNET}.1", port=7447, tls=True, mutual=True,
                       units=tuple(default_unit_id(c) for c in CAMERAS)),
    )
    commands = cell_commands(profile, "default", CAMERAS, tmp_path / "recording.mcap")
    where = {"router": "hub", "recorder": "hub", "manager": "hub", "sim": "world"}

    def inside(name: str) -> list[str]:
        ns = machines[where.get(name, "sensors")]
        return ["ip", "netns", "exec", ns, *netfusion_command(commands[name])]

    with Processes(log_dir=tmp_path / "logs", grace_s=3.0) as processes:
        for name in commands:
            if name != "manager":
                processes.start_command(name, inside(name))
        t0 = time.monotonic()
        manager = processes.start_command("manager", inside("manager"))
        rc = manager.wait(TASK_TIMEOUT_S)
        elapsed = time.monotonic() - t0
        logs = "".join(processes.log_tail(n) for n in processes.names)
        assert rc == 0, f"manager exited {rc}{logs}"
        for name in processes.names:
            if name != "manager":
                assert processes.process(name).poll() is None, f"{name} died{logs}"
        log = processes.log_path("manager")
        assert log is not None and "success" in log.read_text()
        print(f"cell across namespaces: task in {elapsed:.1f} s")
