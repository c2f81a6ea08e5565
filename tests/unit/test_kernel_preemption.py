"""Reading the kernel's preemption model from the files that say it."""

import gzip
import os
from pathlib import Path

import pytest

from deploy.launch.kernel_preemption import (
    kernel_preemption,
    parse_cmdline,
    parse_config,
    parse_debugfs,
)


def _root(
    tmp_path: Path, debugfs: str | None = None, cmdline: str = "quiet", config: str | None = None
) -> Path:
    (tmp_path / "proc").mkdir()
    (tmp_path / "proc" / "cmdline").write_text(cmdline)
    if debugfs is not None:
        (tmp_path / "sys/kernel/debug/sched").mkdir(parents=True)
        (tmp_path / "sys/kernel/debug/sched/preempt").write_text(debugfs)
    if config is not None:
        with gzip.open(tmp_path / "proc" / "config.gz", "wt") as out:
            out.write(config)
    return tmp_path


@pytest.mark.parametrize(
    ("text", "model"),
    [("none voluntary (full) lazy\n", "full"), ("(none) voluntary full\n", "none"), ("", None)],
)
def test_debugfs_marks_the_current_model(text, model):
    assert parse_debugfs(text) == model


def test_a_boot_parameter_counts_only_before_the_init_arguments():
    assert parse_cmdline("console=ttyS0 preempt=full quiet") == "full"
    assert parse_cmdline("console=ttyS0 -- preempt=full") is None


def test_the_build_config_gives_the_default():
    assert parse_config("CONFIG_PREEMPT_NONE=y\nCONFIG_PREEMPT_DYNAMIC=y\n") == "none"
    assert parse_config("CONFIG_PREEMPT=y\nCONFIG_PREEMPT_DYNAMIC=y\n") == "full"
    assert parse_config("CONFIG_PREEMPT_RT=y\nCONFIG_PREEMPT=y\n") == "rt"
    assert parse_config("# CONFIG_PREEMPT_NONE is not set\n") is None


def test_the_current_model_wins_over_the_boot_parameter_and_the_build(tmp_path):
    root = _root(
        tmp_path,
        debugfs="none (voluntary) full",
        cmdline="preempt=full",
        config="CONFIG_PREEMPT_NONE=y\n",
    )
    found = kernel_preemption(root)
    assert (found.model, found.preempts_for_realtime) == ("voluntary", False)


def test_without_debugfs_the_boot_parameter_then_the_build(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    assert (
        kernel_preemption(
            _root(tmp_path / "a", cmdline="preempt=full", config="CONFIG_PREEMPT_NONE=y\n")
        ).model
        == "full"
    )
    found = kernel_preemption(_root(tmp_path / "b", config="CONFIG_PREEMPT_NONE=y\n"))
    assert found.model == "none" and "build" in found.source
    assert found.as_report() == {
        "model": "none",
        "source": found.source,
        "preempts_for_realtime": False,
    }


def test_nothing_readable_is_unknown_not_a_guess(tmp_path, monkeypatch):
    monkeypatch.setattr(
        os, "uname", lambda: os.uname_result(("Linux", "h", "6.0", "#1 SMP", "x86_64"))
    )
    found = kernel_preemption(_root(tmp_path))
    assert found.model is None and found.preempts_for_realtime is None
