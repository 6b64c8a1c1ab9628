"""A router listens beyond loopback only on a secure profile, or when told --insecure."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import zenoh

from agents.cell.launcher import netfusion_command
from agents.cell.security import ProfileOptions, write_profile
from agents.io.exposure import is_loopback, refusal, secured


@pytest.mark.parametrize(
    ("endpoint", "local"),
    [
        ("tcp/127.0.0.1:7447", True),
        ("tls/127.0.0.5:7447", True),
        ("tcp/[::1]:7447", True),
        ("tcp/localhost:7447", True),
        ("unixsock-stream//tmp/z.sock", True),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/[::]:7447", False),
        ("tcp/10.0.0.5:7447", False),
        ("tls/router.example:7447", False),
    ],
)
def test_loopback(endpoint: str, local: bool) -> None:
    assert is_loopback(endpoint) is local


def test_refusal_only_beyond_loopback_on_the_open_profile() -> None:
    assert refusal(["tcp/127.0.0.1:7447"], secured=False, insecure=False) == ""
    assert "--insecure" in refusal(["tcp/0.0.0.0:7447"], secured=False, insecure=False)
    assert refusal(["tcp/0.0.0.0:7447"], secured=True, insecure=False) == ""
    assert refusal(["tcp/0.0.0.0:7447"], secured=False, insecure=True) == ""


def test_a_profile_router_is_secured_an_empty_config_is_not(tmp_path: Path) -> None:
    for tls in (False, True):
        profile = write_profile(tmp_path / str(tls), ProfileOptions(host="10.0.0.5", tls=tls, mutual=tls))
        assert secured(zenoh.Config.from_file(str(profile.router)))
    assert not secured(zenoh.Config())


def test_the_router_verb_refuses_an_open_listener_beyond_loopback() -> None:
    done = subprocess.run(
        netfusion_command(["router", "--listen", "tcp/0.0.0.0:7", "--no-register"]),
        capture_output=True, text=True, timeout=60,
    )
    assert done.returncode == 2 and "--insecure" in done.stderr, done.stderr
