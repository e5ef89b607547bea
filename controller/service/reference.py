"""The state directory: the counts-to-lengths reference and the rope calibration, kept across restarts.

``reference.json``: what maps each drive's encoder counts to its cable's length,
``length_i = counts_i * metres_per_count + offset_i`` (controller/loop/cycle.py), with the drives it
was taken on: each drive's identity object 0x1018 (vendor id, product code, serial number). An
absolute multi-turn encoder keeps its count across a power cycle, so as long as the same drives are
there the lengths are known at the next start; whether they really are is then checked against the
load cells (the estimator's consistency test, controller/service/jobs.py). Written at every rest and
at every controlled stop.

``rope.json``: the rope identification's calibration (EA and weight-per-metre scales and their
sigmas), used at every later start.

Every write is atomic: a temporary file in the same directory, written, fsync'ed, renamed over the
old one, and the directory fsync'ed, so a power cut leaves the old file or the new one, never a
torn one. Nothing here runs in the cycle: the control thread writes what the loop hands it.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

REFERENCE_FILE = "reference.json"
ROPE_FILE = "rope.json"
VERSION = 1


@dataclass
class DriveIdentity:
    """A drive's 0x1018: vendor id (sub 1), product code (sub 2), serial number (sub 4); revision (sub 3)
    is kept for the record but not compared (a firmware update keeps the encoder)."""

    node: int
    vendor: int
    product: int
    serial: int
    revision: int = 0

    def same_drive(self, other: "DriveIdentity") -> bool:
        return (self.node, self.vendor, self.product, self.serial) == (other.node, other.vendor, other.product,
                                                                       other.serial)


@dataclass
class Reference:
    """The counts-to-lengths reference (see the module docstring)."""

    offsets_m: list[float]
    counts: list[int]               # the counts when it was written (at rest there)
    pose_m: list[float]             # the estimated pose when it was written (at rest)
    metres_per_count: float
    mass_kg: float
    drives: list[DriveIdentity]
    source: str = "set"             # how it was first set: start-pose, set, parked (persisted at load)
    reason: str = "rest"            # rest | controlled stop
    written_utc: str = ""
    version: int = VERSION
    # the rope the offsets were taken with: (EA scale, weight-per-metre scale) of the identification
    # applied then; None: the model's
    rope: list[float] | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Reference":
        if int(d.get("version", 0)) != VERSION:
            raise ValueError(f"version {d.get('version')!r}, expected {VERSION}")
        drives = [DriveIdentity(**{k: int(v) for k, v in x.items()}) for x in d["drives"]]
        ref = cls(offsets_m=[float(v) for v in d["offsets_m"]], counts=[int(v) for v in d["counts"]],
                  pose_m=[float(v) for v in d["pose_m"]], metres_per_count=float(d["metres_per_count"]),
                  mass_kg=float(d["mass_kg"]), drives=drives, source=str(d.get("source", "set")),
                  reason=str(d.get("reason", "rest")), written_utc=str(d.get("written_utc", "")),
                  rope=None if d.get("rope") is None else [float(v) for v in d["rope"]])
        if ref.rope is not None and not (len(ref.rope) == 2 and all(math.isfinite(v) and v > 0 for v in ref.rope)):
            raise ValueError("rope must be two positive scales")
        n = len(ref.drives)
        if not (len(ref.offsets_m) == len(ref.counts) == n and len(ref.pose_m) == 3):
            raise ValueError("offsets_m, counts and drives differ in length")
        if not all(math.isfinite(v) for v in ref.offsets_m + ref.pose_m + [ref.metres_per_count]):
            raise ValueError("non-finite values")
        return ref

    def mismatch(self, drives: Sequence[DriveIdentity], metres_per_count: float) -> str | None:
        """Why this reference does not belong to these drives (None: it does)."""
        if len(drives) != len(self.drives):
            return f"{len(self.drives)} drives in the reference, {len(drives)} on the bus"
        if abs(metres_per_count - self.metres_per_count) > 1e-12 * max(1.0, abs(metres_per_count)):
            return "the encoder scaling changed"
        for a, b in zip(self.drives, drives):
            if not a.same_drive(b):
                return (f"drive {b.node}: identity vendor 0x{b.vendor:08X} product 0x{b.product:08X} serial {b.serial} "
                        f"is not the referenced one (vendor 0x{a.vendor:08X} product 0x{a.product:08X} "
                        f"serial {a.serial}, node {a.node})")
        return None


def write_atomic(path: Path, obj: Any) -> None:
    """``obj`` as JSON at ``path``: write a temporary file beside it, fsync, rename, fsync the directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    data = (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o640)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def save_reference(state_dir: str | os.PathLike, ref: Reference) -> Path:
    ref.written_utc = _utc()
    path = Path(state_dir) / REFERENCE_FILE
    write_atomic(path, ref.to_dict())
    return path


def load_reference(state_dir: str | os.PathLike) -> tuple[Reference | None, str]:
    """(the persisted reference, "") or (None, why there is none usable)."""
    path = Path(state_dir) / REFERENCE_FILE
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        return None, f"no {REFERENCE_FILE} in {state_dir}"
    except (OSError, ValueError) as exc:
        return None, f"{path}: unreadable: {exc}"
    try:
        return Reference.from_dict(raw), ""
    except (KeyError, TypeError, ValueError) as exc:
        return None, f"{path}: invalid: {exc}"


@dataclass
class RopeCalibration:
    """The rope identification's calibration: scales of EA and of the weight per metre, with sigmas."""

    ea_scale: float
    rope_weight_scale: float
    sigma: list[float] = field(default_factory=lambda: [math.nan, math.nan])
    written_utc: str = ""
    version: int = VERSION


def save_rope(state_dir: str | os.PathLike, cal: RopeCalibration) -> Path:
    cal.written_utc = _utc()
    path = Path(state_dir) / ROPE_FILE
    d = asdict(cal)
    d["sigma"] = [v if math.isfinite(v) else None for v in cal.sigma]
    write_atomic(path, d)
    return path


def load_rope(state_dir: str | os.PathLike) -> RopeCalibration | None:
    try:
        raw = json.loads((Path(state_dir) / ROPE_FILE).read_text())
        cal = RopeCalibration(float(raw["ea_scale"]), float(raw["rope_weight_scale"]),
                              [math.nan if v is None else float(v) for v in raw.get("sigma", [None, None])],
                              str(raw.get("written_utc", "")))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not (cal.ea_scale > 0 and cal.rope_weight_scale > 0 and math.isfinite(cal.ea_scale)
            and math.isfinite(cal.rope_weight_scale)):
        return None
    return cal


def read_identities(network: Any, node_ids: Sequence[int], index: int = 0x1018) -> list[DriveIdentity]:
    """Every drive's 0x1018 over SDO (the configuration phase: blocking is fine, nothing moves).
    ``network``: a canopen Network, or a list of them (one per bus line) holding the drives' nodes."""
    nets = list(network) if isinstance(network, (list, tuple)) else [network]
    out = []
    for nid in node_ids:
        holding = [n for n in nets if nid in n]
        if not holding:
            raise KeyError(f"drive {nid} is on no bus line's network")
        node = holding[0][nid]
        vals = [int.from_bytes(node.sdo.upload(index, s)[:4], "little") for s in (1, 2, 3, 4)]
        out.append(DriveIdentity(node=int(nid), vendor=vals[0], product=vals[1], revision=vals[2], serial=vals[3]))
    return out
