"""Every decoder and parser that takes outside bytes, ~1 000 hostile inputs each
(deploy/fuzz.py; `exo fuzz --cases 100000` runs the same targets longer), and the
regression tests of what the fuzzer found."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.fuzz import TARGETS, run_target
from deploy.recording.validate import validate
from exolink.config import load_config
from exolink.errors import ConfigError
from exolink.scenario import load_scenario

CASES = 1000


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_no_input_crashes_or_hangs_a_target(name: str) -> None:
    logging.disable(logging.WARNING)
    try:
        result = run_target(TARGETS[name], CASES, seed=20261217)
    finally:
        logging.disable(logging.NOTSET)
    assert result.cases == CASES
    assert result.ok, result.findings[:3]


def test_the_fuzzer_is_deterministic_per_seed() -> None:
    from deploy.fuzz import inputs

    target = TARGETS["messages"]
    assert list(inputs(target, 50, 1)) == list(inputs(target, 50, 1))
    assert list(inputs(target, 50, 1)) != list(inputs(target, 50, 2))


# --- found by exo fuzz ------------------------------------------------------------------
def test_a_config_file_that_is_not_utf8_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "exo.yaml"
    path.write_bytes(b"torque:\n  kp: \xbd\xff\n")
    with pytest.raises(ConfigError, match=r"exo\.yaml is not UTF-8 text"):
        load_config(path)


def test_a_scenario_file_that_is_not_utf8_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "s.yaml"
    path.write_bytes(b"name: s\xc5\n")
    with pytest.raises(ConfigError, match="cannot read scenario"):
        load_scenario(path)


def test_a_recording_with_a_corrupt_compressed_chunk_gets_a_verdict(tmp_path: Path) -> None:
    from deploy.fuzz import inputs

    # The fuzzer's own inputs of this seed held a torn zstd chunk that raised ZstdError
    # out of `exo check`; the first one is the regression case.
    corrupt = None
    for data in inputs(TARGETS["mcap"], 400, 3):
        result = validate(_write(tmp_path / "case.mcap", data))
        if any("ZstdError" in problem for problem in result["problems"]):
            corrupt = data
            break
    assert corrupt is not None, "no torn zstd chunk among this seed's inputs any more"
    assert not result["ok"]
    path = _write(tmp_path / "bad.mcap", corrupt)
    cli = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "check", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert cli.returncode == 1 and "INVALID" in cli.stdout and "Traceback" not in cli.stderr


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def test_exo_fuzz_prints_a_table_and_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "fuzz.json"
    cli = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "fuzz",
            "--cases",
            "30",
            "--target",
            "messages",
            "--target",
            "mit_codec",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert cli.returncode == 0, cli.stdout + cli.stderr
    assert "exo fuzz" in cli.stdout and "messages" in cli.stdout
    import json

    tree = json.loads(out.read_text())
    assert [t["name"] for t in tree["targets"]] == ["messages", "mit_codec"]
    assert all(t["ok"] and t["cases"] == 30 for t in tree["targets"])
    bad = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "fuzz", "--target", "nope"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert bad.returncode == 2 and "unknown fuzz target(s) nope" in bad.stdout + bad.stderr


@pytest.mark.parametrize(
    "case, problem",
    [
        # exo fuzz --cases 100000 (seed 0) found both: a footer whose summary offset sends
        # the reader's seek before the file's start (OSError), and a message on a channel
        # the file never defined (KeyError).
        ("mcap-footer-seeks-before-start.bin", "summary unreadable: OSError"),
        ("mcap-message-on-undefined-channel.bin", "never defined"),
    ],
)
def test_corrupt_recordings_found_by_the_fuzzer_get_a_verdict(case: str, problem: str) -> None:
    path = Path(__file__).resolve().parents[1] / "data" / "fuzz" / case
    result = validate(path)
    assert not result["ok"]
    assert any(problem in p for p in result["problems"]), result["problems"]


def test_recover_keeps_what_precedes_a_message_on_an_undefined_channel(tmp_path: Path) -> None:
    from deploy.recording.recovery import recover

    source = (
        Path(__file__).resolve().parents[1]
        / "data"
        / "fuzz"
        / ("mcap-message-on-undefined-channel.bin")
    )
    result = recover(source, tmp_path / "out.mcap")
    assert result.stopped_at is not None and "never defined" in result.stopped_at
    # Nothing came before it here; what recover wrote is a complete, finished file.
    from exolink.recording.reading import ReadState, iter_records

    state = ReadState()
    list(iter_records(tmp_path / "out.mcap", state=state))
    assert state.complete and result.messages == 0
