"""Writing benchmark results into BENCHMARKS.md.

Each benchmark owns one section, delimited by ``<!-- begin NAME -->`` / ``<!-- end NAME -->``;
:func:`write_section` replaces it (or appends it) and stamps the date, the machine and the command
that produced it. Timings are reported as ratios against a reference measured in the same run.
"""
from __future__ import annotations

import datetime
import os
import platform
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REPORT = ROOT / "BENCHMARKS.md"
HEADER = ("# raycal benchmarks\n\nEach section is written by the benchmark named in it; rerun its "
          "command to refresh it. Timings are ratios against a reference measured in the same run "
          "(the machines are shared and noisy).\n")


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, {platform.system()}"


def write_section(name: str, title: str, body: str, command: str | None = None) -> None:
    command = command or "python " + " ".join([os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:])
    stamp = (f"*{datetime.date.today().isoformat()} · {machine()} · command: `{command}`*\n\n")
    section = f"<!-- begin {name} -->\n## {title}\n\n{stamp}{body.rstrip()}\n<!-- end {name} -->\n"
    text = REPORT.read_text() if REPORT.exists() else HEADER
    pat = re.compile(rf"<!-- begin {re.escape(name)} -->.*?<!-- end {re.escape(name)} -->\n?", re.S)
    if pat.search(text):
        text = pat.sub(lambda _: section, text)
    else:
        text = text.rstrip() + "\n\n" + section
    tmp = REPORT.with_suffix(".md.tmp")
    tmp.write_text(text)
    os.replace(tmp, REPORT)


def table(header: list[str], rows: list[list]) -> str:
    def fmt(x):
        if isinstance(x, float):
            return f"{x:.4g}"
        return str(x)
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(out) + "\n"
