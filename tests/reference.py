"""Where the tests find the reference data: ../shared/data beside the repository (as CI lays it out)."""

from pathlib import Path

#: thesis_snapshot.json, in ../shared/data relative to the repository root.
SNAPSHOT_FILE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "thesis_snapshot.json"
