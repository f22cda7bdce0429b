"""All 20 published OCamCalib / Improved-OCamCalib RMS values reproduced by ``scaramuzza``.

The test (tests/test_scaramuzza_reference.py) checks the ``urban_subpixel`` corner set of each
camera, the one the repository holds; this runs the same check on all five corner sets of the four
cameras in the full data (``../shared/data/ocamcalib``, or ``$RAYCAL_DATA/ocamcalib``): stored model + stored extrinsics →
published RMS to 1e-6 relative.

Run: ``PYTHONPATH=src python benchmarks/bench_ocamcalib_reference.py``
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from _report import ROOT, table, write_section  # noqa: E402
from test_scaramuzza_reference import CAMERAS, check_published_rms  # noqa: E402

DATA = Path(os.environ.get("RAYCAL_DATA", ROOT.parent / "shared" / "data")) / "ocamcalib"


def main():
    rows, n = [], 0
    for cam in CAMERAS:
        ref = json.loads((DATA / cam / "reference.json").read_text())["results"]
        for method, r in ref.items():
            rms = check_published_rms(DATA / cam, method)        # raises if not reproduced
            rows.append([cam, method, r["tool"], f"{r['rms_per_point_px']:.6f}", f"{rms:.6f}"])
            n += 1
    body = (f"{n} published values, each reproduced to 1e-6 relative (stored model and extrinsics, "
            "per-point RMS).\n\n" + table(["camera", "corner set", "tool", "published", "raycal"], rows))
    write_section("ocamcalib_reference", "OCamCalib published RMS reproduced (scaramuzza)", body)
    print(body)


if __name__ == "__main__":
    main()
