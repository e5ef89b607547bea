"""The persisted reference (controller/service/reference.py): atomic writes, identities, bad files."""

from __future__ import annotations

import json
import os

from controller.service import reference as R


def _ref(serial=7):
    drives = [R.DriveIdentity(node=n, vendor=0x1234, product=0x402001, serial=serial + n) for n in (1, 2, 3, 4)]
    return R.Reference(offsets_m=[1.5, 2.5, 3.5, 4.5], counts=[10, 20, 30, 40], pose_m=[1.0, 2.0, 3.0],
                       metres_per_count=2.4e-5, mass_kg=258.6, drives=drives, source="set")


def test_a_reference_round_trips_and_leaves_no_temporary_file(tmp_path):
    R.save_reference(tmp_path, _ref())
    assert sorted(os.listdir(tmp_path)) == ["reference.json"]
    back, why = R.load_reference(tmp_path)
    assert why == "" and back is not None
    assert back.offsets_m == [1.5, 2.5, 3.5, 4.5] and back.drives[2].serial == 10 and back.written_utc


def test_a_write_replaces_the_old_file_whole(tmp_path):
    R.save_reference(tmp_path, _ref())
    r = _ref()
    r.offsets_m = [9.0] * 4
    R.save_reference(tmp_path, r)
    assert json.loads((tmp_path / "reference.json").read_text())["offsets_m"] == [9.0] * 4


def test_other_drives_or_another_scaling_do_not_match():
    ref = _ref()
    same = [R.DriveIdentity(d.node, d.vendor, d.product, d.serial, revision=5) for d in ref.drives]
    assert ref.mismatch(same, 2.4e-5) is None   # a new firmware revision keeps the encoder
    swapped = list(same)
    swapped[1] = R.DriveIdentity(2, 0x1234, 0x402001, 999)
    assert "drive 2" in ref.mismatch(swapped, 2.4e-5) and "serial 999" in ref.mismatch(swapped, 2.4e-5)
    assert "scaling" in ref.mismatch(same, 2.5e-5)
    assert "3 drives" in ref.mismatch(same[:3], 2.4e-5) or "4 drives" in ref.mismatch(same[:3], 2.4e-5)


def test_a_missing_torn_or_invalid_file_is_no_reference_with_the_reason(tmp_path):
    assert R.load_reference(tmp_path)[0] is None and "no reference.json" in R.load_reference(tmp_path)[1]
    (tmp_path / "reference.json").write_text('{"offsets_m": [1, 2')
    ref, why = R.load_reference(tmp_path)
    assert ref is None and "unreadable" in why
    d = _ref().to_dict()
    d["offsets_m"] = [1.0, float("nan"), 2.0, 3.0]
    (tmp_path / "reference.json").write_text(json.dumps(d))
    assert "invalid" in R.load_reference(tmp_path)[1]


def test_the_rope_calibration_round_trips(tmp_path):
    assert R.load_rope(tmp_path) is None
    R.save_rope(tmp_path, R.RopeCalibration(0.81, 1.09, [0.01, float("nan")]))
    cal = R.load_rope(tmp_path)
    assert cal.ea_scale == 0.81 and cal.rope_weight_scale == 1.09 and cal.sigma[0] == 0.01
