"""The control socket's codec (controller/service/codec.py): the contract's replies, the line limit,
and a fuzz of the parser (any bytes -> a request, an error reply, or a close; never an exception)."""

from __future__ import annotations

import json

from hypothesis import given, settings, strategies as st

from controller.service import codec
from controller.service.codec import (BAD_REQUEST, ERROR_CODES, MAX_LINE, UNKNOWN_COMMAND, Error, LineBuffer,
                                      Request, encode, parse_request)


def test_a_valid_goto_is_parsed_with_floats():
    r = parse_request(b'{"id": 7, "cmd": "goto", "args": {"pose_m": [1, 2.5, 3], "speed_m_s": 0.2}}')
    assert isinstance(r, Request)
    assert r.id == 7 and r.cmd == "goto" and r.args == {"pose_m": [1.0, 2.5, 3.0], "speed_m_s": 0.2}


def test_args_may_be_omitted_and_subscribe_defaults_to_10_hz():
    assert parse_request(b'{"id": "a", "cmd": "status"}') == Request("a", "status", {})
    assert parse_request(b'{"cmd": "subscribe"}').args == {"rate_hz": 10.0}


def test_each_kind_of_bad_request_names_what_is_wrong():
    cases = {
        b"not json": "not JSON",
        b"[1, 2]": "JSON object",
        b'{"id": 1, "cmd": "status", "extra": 1}': "unknown key 'extra'",
        b'{"id": 1, "cmd": 5}': "cmd must be a string",
        b'{"id": 1, "cmd": "goto"}': "missing argument pose_m",
        b'{"id": 1, "cmd": "goto", "args": {"pose_m": [1, 2]}}': "pose_m must be",
        b'{"id": 1, "cmd": "goto", "args": {"pose_m": [1, 2, "x"]}}': "pose_m must be",
        b'{"id": 1, "cmd": "goto", "args": {"pose_m": [1, 2, 3], "fast": true}}': "unknown argument 'fast'",
        b'{"id": 1, "cmd": "goto", "args": {"pose_m": [1, 2, NaN]}}': "pose_m must be",
        b'{"id": 1, "cmd": "subscribe", "args": {"rate_hz": 500}}': "rate_hz",
        b'{"id": 1, "cmd": "path", "args": {}}': "either name or waypoints_m",
        b'{"id": 1, "cmd": "path", "args": {"name": "zigzag"}}': "name must be one of",
        b'{"id": 1, "cmd": "jog", "args": []}': "args must be an object",
        b"\xff\xfe": "not UTF-8",
    }
    for line, why in cases.items():
        e = parse_request(line)
        assert isinstance(e, Error) and e.code == BAD_REQUEST, (line, e)
        assert why in e.message, (line, e.message)
        assert "\n" not in e.message


def test_an_unknown_command_is_its_own_code_and_echoes_the_id():
    e = parse_request(b'{"id": {"n": 3}, "cmd": "dance"}')
    assert isinstance(e, Error) and e.code == UNKNOWN_COMMAND and e.id == {"n": 3}
    out = json.loads(encode(e.reply()))
    assert out == {"id": {"n": 3}, "ok": False, "error": {"code": "unknown-command", "message": e.message}}


def test_replies_are_one_line_and_nan_is_null():
    line = encode(codec.ok_reply(1, {"pose_m": [float("nan"), 1.0, float("inf")]}))
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    assert json.loads(line) == {"id": 1, "ok": True, "result": {"pose_m": [None, 1.0, None]}}


def test_line_buffer_splits_lines_and_keeps_a_partial_one():
    b = LineBuffer()
    assert b.feed(b'{"a":1}\n{"b"') == [b'{"a":1}']
    assert b.pending == 4
    assert b.feed(b':2}\n') == [b'{"b":2}']
    assert b.pending == 0 and not b.overflow


def test_a_line_over_64_kib_overflows_even_without_a_newline():
    b = LineBuffer()
    assert b.feed(b"x" * (MAX_LINE - 1) + b"\n") == [b"x" * (MAX_LINE - 1)]  # exactly the limit: fine
    b = LineBuffer()
    for _ in range(16):
        b.feed(b"y" * 65536)  # a 1 MB line in pieces
    assert b.overflow and b.pending == 0  # nothing kept: the buffer does not grow with the line
    assert b.feed(b"\n{}\n") == []


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=3000))
def test_fuzz_any_bytes_give_a_contract_reply_or_a_close(data):
    b = LineBuffer(limit=1024)
    for line in b.feed(data):
        r = parse_request(line)
        if isinstance(r, Error):
            assert r.code in ERROR_CODES
            out = json.loads(encode(r.reply()))
            assert out["ok"] is False and isinstance(out["error"]["message"], str)
        else:
            assert isinstance(r, Request) and r.cmd in codec.COMMANDS
            encode(codec.ok_reply(r.id, {}))  # the id echoes back as JSON


_json = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                     lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4),
                     max_leaves=20)


@settings(max_examples=400, deadline=None)
@given(st.dictionaries(st.sampled_from(["id", "cmd", "args", "x"]),
                       st.one_of(st.sampled_from(list(codec.COMMANDS)), _json), max_size=4))
def test_fuzz_json_objects_never_raise(obj):
    line = json.dumps(obj).encode()
    r = parse_request(line)
    assert isinstance(r, (Request, Error))
    if isinstance(r, Error):
        json.loads(encode(r.reply()))
