"""The batch manifest: which cameras to calibrate, from what, with which model and options.

YAML or JSON::

    output: models                 # folder of the model files (default "models"), relative
    cameras:
      - id: cam-0001               # unique; names the model file OUTPUT/ID.json
        serial: "SN12345"          # optional
        observations: cam1.json    # a raycal-observations/1 file, or ...
        # images: ["cam2/*.png"]   # ... images (list, globs allowed) + target spec
        # target: chessboard:9x6:0.025
        # stand: stand.json        # ... or a test-stand camera: the stand file + its shot
        # images: [shot.png]       #     (images, or observations of identified stand points)
        model: kannala-brandt
        options: {fixed: [], config: {}, holdout: even-odd}

Paths are relative to the manifest's folder. Structural errors (no camera list, a camera without
an id, duplicate ids) stop the batch with :class:`InputError` before any work; errors inside one
camera's entry (no inputs, images without a target, a missing file) are that camera's failure,
recorded by the run, so they never stop the other cameras.
"""
from __future__ import annotations

import glob
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError

#: options a camera entry may carry (passed to :func:`raycal.calibrate.calibrate` except holdout)
CALIBRATE_OPTIONS = ("fixed", "config", "loss", "loss_scale", "reject", "outlier_p", "max_iter",
                     "search_centre")
OPTIONS = CALIBRATE_OPTIONS + ("holdout",)


@dataclass
class CameraSpec:
    """One camera of a manifest; paths absolute. ``problem`` is a per-camera input error found
    while reading the manifest (recorded as the camera's failure, not raised)."""
    id: str
    model: str = "kannala-brandt"
    observations: Path | None = None
    images: list = field(default_factory=list)
    target: str | None = None
    stand: object = None
    serial: str | None = None
    options: dict = field(default_factory=dict)
    output: Path | None = None
    problem: str | None = None

    @property
    def source(self) -> str:
        if self.stand is not None:
            return "stand"
        return "observations" if self.observations is not None else "images"

    def input_files(self) -> list[Path]:
        files = [self.observations] if self.observations is not None else list(self.images)
        if isinstance(self.stand, (str, Path)):
            files.append(Path(self.stand))
        return files

    def content_hash(self) -> str:
        """sha256 over the inputs' bytes, the model name and the options: a rerun skips a camera
        whose hash is unchanged and whose result is recorded. Raises :class:`InputError` when an
        input file cannot be read."""
        h = hashlib.sha256()
        desc = {"source": self.source, "model": self.model, "options": self.options,
                "target": self.target, "stand": None if isinstance(self.stand, (str, Path))
                else self.stand, "problem": self.problem}
        h.update(json.dumps(desc, sort_keys=True, default=str).encode())
        for p in self.input_files():
            try:
                data = Path(p).read_bytes()
            except OSError as e:
                raise InputError(f"camera {self.id!r}: cannot read input {p} ({e.strerror})") from None
            h.update(hashlib.sha256(data).digest())
        return h.hexdigest()

    def to_task(self) -> dict:
        """Plain data for a worker (no raycal objects cross the wire)."""
        return {"id": self.id, "serial": self.serial, "model": self.model, "source": self.source,
                "observations": None if self.observations is None else str(self.observations),
                "images": [str(p) for p in self.images], "target": self.target,
                "stand": str(self.stand) if isinstance(self.stand, Path) else self.stand,
                "options": dict(self.options), "output": str(self.output), "problem": self.problem}


@dataclass
class Manifest:
    path: Path
    cameras: list[CameraSpec]
    output: Path


def _read(path: Path):
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(f"{path}: cannot read manifest ({e.strerror})") from None
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml
        try:
            return yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise InputError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None


def _images(base: Path, value) -> list[Path]:
    items = [value] if isinstance(value, str) else list(value)
    out = []
    for it in items:
        p = str(base / str(it))
        hits = sorted(glob.glob(p)) if any(c in p for c in "*?[") else [p]
        out += [Path(h) for h in hits]
    return out


def _camera(base: Path, out: Path, k: int, entry, path: Path) -> CameraSpec:
    if not isinstance(entry, dict):
        raise InputError(f"{path}: cameras[{k}] is not a mapping; give id, observations|images, model")
    cid = entry.get("id")
    if not isinstance(cid, (str, int)) or str(cid).strip() == "" or "/" in str(cid):
        raise InputError(f"{path}: cameras[{k}]: 'id' missing or not a plain name (no '/')")
    spec = CameraSpec(str(cid), serial=None if entry.get("serial") is None else str(entry["serial"]),
                      output=out / f"{cid}.json")
    problems = []
    spec.model = str(entry.get("model", "kannala-brandt"))
    opts = entry.get("options") or {}
    if not isinstance(opts, dict):
        problems.append("'options' is not a mapping")
        opts = {}
    unknown = sorted(set(opts) - set(OPTIONS))
    if unknown:
        problems.append(f"unknown options {unknown}; known: {list(OPTIONS)}")
    spec.options = dict(opts)
    given = [key for key in ("observations", "images") if entry.get(key) is not None]
    if entry.get("stand") is not None:            # a test-stand camera: the stand + its shot(s)
        s = entry["stand"]
        spec.stand = base / s if isinstance(s, str) else s
        if len(given) != 1:
            problems.append("a 'stand' camera needs its shot: 'images' (the stand images) or "
                            "'observations' (identified stand points), one of them")
    elif len(given) != 1:
        problems.append("give exactly one of 'observations', 'images' (+ 'target') or 'stand' "
                        "(+ 'images' or 'observations')" + (f" (got {given})" if given else ""))
    if len(given) == 1 and given[0] == "observations":
        spec.observations = base / str(entry["observations"])
    elif len(given) == 1:
        spec.images = _images(base, entry["images"])
        spec.target = entry.get("target")
        if not spec.images:
            problems.append(f"'images' {entry['images']!r} matches no file")
        if not spec.target and spec.stand is None:
            problems.append("'images' given without a 'target' (e.g. target: chessboard:9x6:0.025)")
    spec.problem = "; ".join(problems) or None
    return spec


def load_manifest(path) -> Manifest:
    """Read and check a manifest (see the module docstring)."""
    path = Path(path).resolve()
    data = _read(path)
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), list):
        raise InputError(f"{path}: a manifest is a mapping with a 'cameras' list")
    base = path.parent
    out = base / str(data.get("output", "models"))
    cams = [_camera(base, out, k, e, path) for k, e in enumerate(data["cameras"])]
    seen = set()
    for c in cams:
        if c.id in seen:
            raise InputError(f"{path}: camera id {c.id!r} appears twice; ids must be unique")
        seen.add(c.id)
    return Manifest(path, cams, out)
