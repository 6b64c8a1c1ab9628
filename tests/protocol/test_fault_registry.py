"""The one fault registry and the confirmed `inject`: typed parameters checked before anything is
sent, the target's FaultAck (applied with the parameters in force, or refused with a code), a
fault nobody takes, and the fault's effect on the unit in a real kinematic cell."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from agents.cell.launcher import Processes, netfusion_command
from agents.cli import EXIT_UNTAKEN, EXIT_USAGE
from agents.io.zenoh_session import NetworkConfig, open_session, wait_connected
from protocol import (
    FAULTS,
    FaultCode,
    FaultError,
    FaultKind,
    FaultLevel,
    Keys,
    UnitDescription,
    decode_as,
    describe_params,
    fault_params,
)
from recordings import read_json
from sim.feature_faults import FeatureFault, apply_fault
from sim.image_faults import FaultInjector, ImageFault
from sim.scenario import ScriptedFault
from tests.conftest import wait_until

CAMERA = "cam-xz"
UNIT = f"unit-{CAMERA}"


# --- the registry, pure ---------------------------------------------------------------------------
def test_every_kind_has_typed_params_and_levels() -> None:
    assert set(FAULTS) == set(FaultKind)
    for kind, spec in FAULTS.items():
        assert spec.levels, kind
        defaults = fault_params(kind, {})  # every parameter has a default
        assert set(defaults.model_dump()) == set(spec.params.model_fields)
    assert fault_params("noisy", {"sigma_px": 20}).sigma_px == 20.0


@pytest.mark.parametrize(
    ("kind", "params", "level", "code"),
    [
        ("noisy", {"bogus": 1.0}, None, FaultCode.BAD_PARAMS),
        ("noisy", {"sigma": 1.0}, None, FaultCode.BAD_PARAMS),  # the old image name is gone
        ("noisy", {"sigma_px": -1.0}, None, FaultCode.BAD_PARAMS),
        ("intermittent", {"drop_probability": 2.0}, None, FaultCode.BAD_PARAMS),
        ("melted", {}, None, FaultCode.UNKNOWN_KIND),
        ("dead", {}, FaultLevel.IMAGE, FaultCode.NOT_AT_LEVEL),
    ],
)
def test_bad_faults_are_refused_with_a_code(kind, params, level, code) -> None:
    with pytest.raises(FaultError) as refused:
        fault_params(kind, params, level)
    assert refused.value.code is code


def test_every_level_takes_the_same_names() -> None:
    """The kinematic features, the unit and the rendered images accept one set of names."""
    for kind, spec in FAULTS.items():
        params = {name: float(info.default) for name, info in spec.params.model_fields.items()}
        for level in spec.levels:
            if level is FaultLevel.IMAGE:
                assert ImageFault(kind, params).settings == fault_params(kind, params)
            else:
                assert FeatureFault(kind, params, level).settings == fault_params(kind, params)
    with pytest.raises(FaultError):
        ImageFault("blurred", {"kernel": 15})
    with pytest.raises(FaultError):
        FeatureFault("offset", {"du": 3})
    with pytest.raises(ValueError, match="sigma_px"):
        ScriptedFault(camera=CAMERA, fault="noisy", params={"sigma": 3.0})


def test_noisy_spreads_features_and_jitters_images() -> None:
    rng = np.random.default_rng(0)
    fault = FeatureFault("noisy", {"sigma_px": 20.0})
    points = np.array([apply_fault(fault, np.zeros(2), np.zeros(2), rng)[1] for _ in range(400)])
    assert 17.0 < points.std() < 23.0
    image = np.zeros((60, 80, 3), np.uint8)
    image[25:35, 35:45] = 255
    injector = FaultInjector(seed=0)
    injector.set(ImageFault("noisy", {"sigma_px": 5.0}))
    centres = []
    for _ in range(100):
        out = injector.apply(image)
        ys, xs = np.nonzero(out[..., 0] > 127)
        centres.append((xs.mean(), ys.mean()))
    assert 3.5 < np.std(centres, axis=0).mean() < 6.5


def test_describe_names_units_ranges_and_defaults() -> None:
    text = describe_params("noisy")
    assert "sigma_px" in text and "[0, 500]" in text and "default 22.4" in text


# --- the CLI checks before it sends -------------------------------------------------------------
def test_inject_bad_parameter_exits_2_naming_the_valid_ones_without_a_router() -> None:
    # Nothing listens on this endpoint: had inject tried to connect it would fail differently.
    t0 = time.monotonic()
    done = subprocess.run(
        netfusion_command(["inject", CAMERA, "noisy", "bogus=1", "--connect", "tcp/127.0.0.1:9"]),
        capture_output=True, text=True, timeout=60,
    )
    assert done.returncode == EXIT_USAGE, done
    assert "sigma_px" in done.stderr and "bogus" in done.stderr and "[0, 500]" in done.stderr
    assert "router" not in done.stderr + done.stdout
    print(f"bad parameter refused in {time.monotonic() - t0:.1f} s: {done.stderr.strip()}")


# --- a real kinematic cell: sim, one unit, recorder ----------------------------------------------
def noise_px(session: zenoh.Session, keys: Keys) -> float | None:
    """The unit's measured noise, from its describe service (None before it has one)."""
    for reply in session.get(keys.sensor_describe(UNIT), timeout=2.0):
        if reply.ok is not None:
            return decode_as(reply.ok.payload.to_bytes(), UnitDescription).noise_px
    return None


def inject(processes: Processes, name: str, argv: list[str]) -> tuple[int, str, float]:
    t0 = time.monotonic()
    process = processes.start(name, ["inject", *argv])
    rc = process.wait(60)
    return rc, processes.log_tail(name, 20), time.monotonic() - t0


@pytest.mark.cell
def test_inject_is_confirmed_and_its_effect_recorded(
    agents: Processes, net: NetworkConfig, tmp_path: Path
) -> None:
    recording = tmp_path / "faults.mcap"
    agents.start("record", ["record", "--out", str(recording)])
    agents.start("sim", ["sim"])
    agents.start("sensor", ["sensor", CAMERA])
    with open_session(net) as session:
        assert wait_connected(session, 10.0)
        keys = net.keys
        wait_until(lambda: noise_px(session, keys) is not None, 60.0, "the unit's first noise figure")
        before = noise_px(session, keys)
        assert before is not None

        rc, out, took = inject(agents, "inject-noisy", [CAMERA, "noisy", "sigma_px=20"])
        assert rc == 0, out
        assert "applied noisy {'sigma_px': 20.0} at cam-xz (features level)" in out, out
        wait_until(lambda: (noise_px(session, keys) or 0.0) > max(5.0, 4 * before), 60.0,
                   "the unit's measured noise to rise")
        print(f"inject applied in {took:.1f} s; unit noise {before:.2f} -> "
              f"{noise_px(session, keys):.2f} px")

        rc, out, _ = inject(agents, "inject-sensor", [UNIT, "noisy", "bogus=1", "--level", "sensor"])
        assert rc == EXIT_USAGE and "sigma_px" in out, out

        rc, out, took = inject(agents, "inject-nobody", ["nosuchcam", "dead", "--wait", "3"])
        assert rc == EXIT_UNTAKEN and "no process took" in out, out
        assert took < 3.0 + 30.0, took  # its deadline plus a loaded machine's start-up
        print(f"nosuchcam: exit {rc} in {took:.1f} s")

        rc, out, _ = inject(agents, "inject-unit", [UNIT, "offset", "du_px=3", "--level", "sensor"])
        assert rc == 0 and "applied offset {'du_px': 3.0, 'dv_px': 0.0}" in out, out
    agents.stop("record")

    messages = list(read_json(recording))
    logs = [m for topic, m in messages if topic.endswith("/log/inject/fault")]
    targets = [log["key"].split("/")[-2] for log in logs]
    # inject asks again while nobody answers (a target may still be starting): the camera and
    # the unit answered at once, the missing camera never, however often it was asked.
    assert [t for i, t in enumerate(targets) if i == 0 or targets[i - 1] != t] == [
        CAMERA, "nosuchcam", UNIT], targets
    nobody = [log for log in logs if log["key"].endswith("/nosuchcam/fault")]
    assert len(nobody) >= 2 and all(not log["replies"] for log in nobody), nobody
    asked = [log for log in logs if log["replies"]]
    answers = [[r["payload"] for r in log["replies"]] for log in asked]
    assert [[a["code"] for a in got] for got in answers] == [["applied"], ["applied"]], answers
    assert answers[0][0]["params"] == {"sigma_px": 20.0}
    # The effect in the recorded frames: the target's spread before and after the fault.
    applied_ns = asked[0]["request"]["stamp_ns"]
    frames = [(m["stamp_ns"], m["target_px"]) for topic, m in messages
              if topic.endswith(f"/cam/{CAMERA}/features") and m["target_px"] is not None]
    spread = [np.std([p for t, p in frames if (t > applied_ns) == late], axis=0).mean()
              for late in (False, True)]
    print(f"recorded target spread {spread[0]:.2f} -> {spread[1]:.2f} px")
    assert spread[1] > 10.0 > 4 * spread[0], spread
