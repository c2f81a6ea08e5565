"""Whether the kernel preempts its own code for a real-time thread.

Why it matters: with preemption ``none`` (or ``voluntary``) a real-time thread that
wakes while another process is inside the kernel on its CPU (a system call, a page
fault, writeback, freeing memory) runs only when that kernel path returns or reaches
one of its explicit rescheduling points. SCHED_FIFO does not help: priority decides who
runs next, not when the kernel lets go. On this project's VM (``Dynamic Preempt: none``)
the soaks' rare 10-125 ms stalls were seen at the same moments by an idle real-time
witness above every stage (``deploy.launch.host_witness``), with no steal time: the CPU was
held by the kernel. ``full`` (``preempt=full`` on the kernel command line of a
PREEMPT_DYNAMIC kernel) or a PREEMPT_RT kernel bounds that wait (docs/torque.md, "Host
setup").

The model is read, in order, from the scheduler's debugfs file (the current one of a
PREEMPT_DYNAMIC kernel, in parentheses), the ``preempt=`` boot parameter, and the
kernel's build config (the default a PREEMPT_DYNAMIC kernel starts with).
"""

from __future__ import annotations

import gzip
import os
import re
from dataclasses import dataclass
from pathlib import Path

# Models under which a waking real-time thread may wait for another task's kernel work.
NOT_PREEMPTIBLE = ("none", "voluntary")
_CONFIG_MODELS = (
    ("CONFIG_PREEMPT_RT", "rt"),
    ("CONFIG_PREEMPT_LAZY", "lazy"),
    ("CONFIG_PREEMPT", "full"),
    ("CONFIG_PREEMPT_VOLUNTARY", "voluntary"),
    ("CONFIG_PREEMPT_NONE", "none"),
)


@dataclass(frozen=True)
class KernelPreemption:
    model: str | None  # none, voluntary, full, lazy, rt; None if nothing says
    source: str  # where it was read

    @property
    def preempts_for_realtime(self) -> bool | None:
        return None if self.model is None else self.model not in NOT_PREEMPTIBLE

    def as_report(self) -> dict[str, object]:
        return {
            "model": self.model,
            "source": self.source,
            "preempts_for_realtime": self.preempts_for_realtime,
        }


def parse_debugfs(text: str) -> str | None:
    """``none voluntary (full) lazy`` → ``full``."""
    match = re.search(r"\((\w+)\)", text)
    return match.group(1) if match else None


def parse_cmdline(text: str) -> str | None:
    match = re.search(r"(?:^|\s)preempt=(\w+)", text.split(" -- ")[0])
    return match.group(1) if match else None


def parse_config(text: str) -> str | None:
    enabled = {line.split("=", 1)[0] for line in text.splitlines() if line.endswith("=y")}
    for option, model in _CONFIG_MODELS:
        if option in enabled:
            return model
    return None


def _read(path: Path) -> str | None:
    try:
        if path.suffix == ".gz":
            with gzip.open(path, "rt") as handle:
                return handle.read()
        return path.read_text()
    except (OSError, EOFError, UnicodeDecodeError):
        return None


def kernel_preemption(root: Path = Path("/")) -> KernelPreemption:
    debugfs = _read(root / "sys/kernel/debug/sched/preempt")
    if debugfs and (model := parse_debugfs(debugfs)):
        return KernelPreemption(model, "/sys/kernel/debug/sched/preempt")
    cmdline = _read(root / "proc/cmdline")
    if cmdline and (model := parse_cmdline(cmdline)):
        return KernelPreemption(model, "/proc/cmdline preempt=")
    release = os.uname().release
    for path in (root / "proc/config.gz", root / f"boot/config-{release}"):
        config = _read(path)
        if config and (model := parse_config(config)):
            return KernelPreemption(model, f"{path} (the build's default)")
    if "PREEMPT_RT" in os.uname().version:
        return KernelPreemption("rt", "uname -v")
    return KernelPreemption(None, "nothing readable says")
