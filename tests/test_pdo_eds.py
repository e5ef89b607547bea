"""PDO layouts (protocol/pdo.py) against the EDS as canopen parses it; decoders fuzzed with hypothesis."""

from importlib import resources

import canopen
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import objects as obj
from protocol import pdo, units

EDS = str(resources.files("protocol").joinpath("winch_drive.eds"))


@pytest.fixture(scope="module")
def node():
    od = canopen.import_od(EDS, 5)
    net = canopen.Network()  # never connected: only parses the mapping
    n = canopen.RemoteNode(5, od)
    net.add_node(n)
    n.tpdo.read(from_od=True)
    n.rpdo.read(from_od=True)
    return n


def test_tpdo1_mapping_equals_packed_layout(node):
    m = node.tpdo[1]
    assert [(v.index, v.subindex, v.length) for v in m.map] == list(pdo.TPDO1_MAPPING)
    assert sum(v.length for v in m.map) // 8 == pdo.TPDO1_LENGTH == pdo.TPDO1_STRUCT.size == 8
    assert m.cob_id == pdo.tpdo1_cob_id(5)
    assert m.trans_type == pdo.TRANSMISSION_TYPE_SYNC


def test_rpdo1_mapping_equals_packed_layout(node):
    m = node.rpdo[1]
    assert [(v.index, v.subindex, v.length) for v in m.map] == list(pdo.RPDO1_MAPPING)
    assert sum(v.length for v in m.map) // 8 == pdo.RPDO1_LENGTH == 6
    assert m.cob_id == pdo.rpdo1_cob_id(5)
    assert m.trans_type == pdo.TRANSMISSION_TYPE_SYNC


def test_canopen_packs_what_our_struct_packs(node):
    m = node.tpdo[1]
    m["Statusword"].raw = 0x1237
    m["Position actual value"].raw = -123456
    m["Load cell tension"].raw = 4321
    assert bytes(m.data) == pdo.encode_tpdo1(0x1237, -123456, 4321)
    r = node.rpdo[1]
    r["Controlword"].raw = 0x010F
    r["Target position"].raw = 987654
    assert bytes(r.data) == pdo.encode_rpdo1(0x010F, 987654)


def test_signedness_of_the_mapped_objects_matches_the_structs():
    od = canopen.import_od(EDS, 5)
    assert od[obj.TARGET_POSITION].data_type == canopen.objectdictionary.INTEGER32
    assert od[obj.POSITION_ACTUAL_VALUE].data_type == canopen.objectdictionary.INTEGER32
    assert od[obj.LOAD_CELL_TENSION].data_type == canopen.objectdictionary.UNSIGNED16
    assert od[obj.CONTROLWORD].data_type == canopen.objectdictionary.UNSIGNED16


def test_every_named_object_is_in_the_eds():
    od = canopen.import_od(EDS, 5)
    names = [n for n in dir(obj) if n.isupper() and isinstance(getattr(obj, n), int)]
    indices = {getattr(obj, n) for n in names if 0x1000 <= getattr(obj, n) <= 0x6FFF
               and not n.startswith(("EMCY_", "ABORT_", "COB_", "ERR_", "NMT_", "HOOK_", "DIAG_", "MODE_"))
               and not n.endswith(("_VALUE", "_OFF", "_SUBS", "_LENGTH", "_CYCLES"))}
    missing = sorted(hex(i) for i in indices if i not in od)
    assert not missing
    assert len(od[obj.TEST_HOOKS]) - 1 == obj.TEST_HOOKS_SUBS
    assert len(od[obj.DIAGNOSTICS]) - 1 == obj.DIAGNOSTICS_SUBS
    assert obj.PRODUCER_HEARTBEAT_TIME in od  # NmtSlave of canopen 2.4.1 needs it


def test_roundtrip_and_errors():
    assert pdo.decode_rpdo1(pdo.encode_rpdo1(0x0F, -5)) == (0x0F, -5)
    assert pdo.decode_tpdo1(pdo.encode_tpdo1(0x0237, 2**31 - 1, 65535)) == (0x0237, 2**31 - 1, 65535)
    for bad in (b"", b"\x00" * 5, b"\x00" * 7, None, 5, "abcdef"):
        assert pdo.decode_rpdo1(bad) is None
    assert pdo.decode_tpdo1(b"\x00" * 6) is None
    with pytest.raises(ValueError):
        pdo.encode_rpdo1(0x10000, 0)
    with pytest.raises(ValueError):
        pdo.encode_rpdo1(0, 2**31)
    assert len(pdo.encode_emcy(0x8611, 0x21)) == 8
    assert pdo.decode_emcy(pdo.encode_emcy(0x8611, 0x21)) == (0x8611, 0x21, b"\x00" * 5)
    assert pdo.decode_sync(b"") == 0 and pdo.decode_sync(b"\x07") == 7 and pdo.decode_sync(b"\x00\x00") is None
    assert pdo.decode_nmt(pdo.encode_nmt(obj.NMT_RESET_NODE, 3)) == (0x81, 3)
    assert pdo.decode_nmt(b"\x55\x01") is None


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=12))
def test_decoders_never_raise(data):
    r = pdo.decode_rpdo1(data)
    t = pdo.decode_tpdo1(data)
    e = pdo.decode_emcy(data)
    assert (r is None) == (len(data) != 6)
    assert (t is None) == (len(data) != 8)
    assert (e is None) == (len(data) != 8)
    if r is not None:
        assert pdo.encode_rpdo1(*r) == data
    if t is not None:
        assert pdo.encode_tpdo1(*t) == data
    pdo.decode_nmt(data), pdo.decode_sync(data), pdo.decode_heartbeat(data)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 0xFFFF), st.integers(-(2**31), 2**31 - 1))
def test_rpdo_roundtrip(cw, target):
    assert pdo.decode_rpdo1(pdo.encode_rpdo1(cw, target)) == (cw, target)


def test_units():
    s = units.Scaling(0.25, 65536, 1.0)
    assert s.counts_per_metre == pytest.approx(65536 / (2 * 3.141592653589793 * 0.25))
    L = 55.123
    assert abs(s.counts_to_metres(s.metres_to_counts(L)) - L) <= 0.5 / s.counts_per_metre
    with pytest.raises(ValueError):
        s.metres_to_counts(1e6)
    with pytest.raises(ValueError):
        s.metres_to_counts(float("nan"))
    assert s.tension_to_units(-3.0) == 0 and s.tension_to_units(1e9) == 0xFFFF
    assert s.tension_to_units(float("nan")) == 0 and s.tension_to_units(2536.6) == 2537
    assert units.interpolation_period_s(*units.period_to_interpolation(0.004)) == pytest.approx(0.004)
    assert units.interpolation_period_s(10, -3) == pytest.approx(0.010)


def test_every_emulated_model_has_its_eds_and_its_power_up_pdos_are_the_eds_defaults():
    """protocol/servo_drive_b.eds and protocol/winch_drive.eds load in canopen, and what the emulator
    powers up with (winch_emulator/models.py) is what each EDS declares: COB-IDs, transmission types,
    event timers, mappings; the identities differ; the analog input is there and 0x2100 is not."""
    import canopen

    from winch_emulator.models import MODELS

    ids = set()
    for model in MODELS.values():
        od = canopen.import_od(model.eds_path, 5)
        ids.add((od[0x1018][1].default, od[0x1018][2].default))
        for base_comm, base_map, pdos in ((0x1400, 0x1600, model.rpdos), (0x1800, 0x1A00, model.tpdos)):
            for k, p in enumerate(pdos):
                comm, mapping = od[base_comm + k], od[base_map + k]
                assert comm[1].default == p.cob_base + 5 and comm[2].default == p.transmission_type
                assert comm[5].default == p.event_timer_ms
                n = mapping[0].default
                assert tuple(mapping[s].default for s in range(1, n + 1)) == p.entries
            assert base_comm + len(pdos) not in od   # no PDO the model does not emulate
        index, sub = model.tension_object
        assert od[index][sub].pdo_mappable if sub else od[index].pdo_mappable
    assert len(ids) == len(MODELS)
    b = canopen.import_od(MODELS["servo_drive_b.eds"].eds_path, 5)
    assert obj.LOAD_CELL_TENSION not in b and b[0x2401][1].data_type == canopen.objectdictionary.INTEGER16


def test_the_cia404_eds_declares_the_process_value_its_tpdo_and_heartbeat():
    import canopen

    from protocol.pdo_layout import AI_INPUT_PV_I32, LOAD_CELL_404_EDS, resolve_eds

    od = canopen.import_od(resolve_eds(LOAD_CELL_404_EDS), 33)
    assert od[0x1000].default & 0xFFFF == 404 and od[obj.PRODUCER_HEARTBEAT_TIME].writable
    pv = od[AI_INPUT_PV_I32][1]
    assert pv.pdo_mappable and pv.data_type == canopen.objectdictionary.INTEGER32 and od[0x6132][1].default == 1
    assert od[0x1800][1].default == 0x180 + 33 and od[0x1A00][1].default == 0x91300120
