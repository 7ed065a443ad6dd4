"""A fuzzed wire: generated inputs to every decoder a node runs on what it receives (issue 19).

Each property holds for every input hypothesis generates: the decoder returns
a well-formed value or raises its own, counted error (``WireError`` with a
reason, ``ConfigError``, a refusal ``ValueError``), never anything else; and
no command a DM accepts puts anything but a finite value in 0..1 on the
mirror. The runs are derandomised (the same cases every run, so CI cannot
flake) and sized by ``CASES``; ``pytest -s`` prints each property's count.
"""
from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from devices.dm import apply_to_grid, bmc492_layout
from rtc.transport import local_link, wire

CASES = 1000
FUZZ = settings(max_examples=CASES, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
N_ACT = 492
COMMAND = ("<f4", (N_ACT,))


def headers() -> st.SearchStrategy[bytes]:
    """Headers near the real ones: every field drawn, the magic and version mostly right."""
    return st.builds(
        lambda magic, version, code, ndim, dims, stamps: struct.pack(wire.HEADER_FORMAT, magic, version, code, ndim,
                                                                     *dims, *stamps),
        st.sampled_from([wire.MAGIC, wire.MAGIC, b"GHSX", b"\x00\x00\x00\x00"]),
        st.sampled_from([wire.PROTOCOL_VERSION, wire.PROTOCOL_VERSION, 0, 2, 65535]),
        st.integers(0, 255), st.integers(0, 255),
        st.lists(st.sampled_from([0, 1, 2, 3, 492, 36, 2**31, 2**32 - 1]), min_size=4, max_size=4),
        st.lists(st.integers(-2**63, 2**63 - 1), min_size=5, max_size=5).map(
            lambda v: [v[0] % 2**64] + v[1:]))


def payload_for(header: bytes, fill: bytes) -> bytes:
    """A payload of the size the header announces (when that is small), else the fill as it is."""
    _m, _v, code, ndim, *rest = struct.unpack(wire.HEADER_FORMAT, header)
    dt = wire.CODE_DTYPES.get(code)
    size = math.prod(rest[:min(ndim, wire.MAX_NDIM)]) * (dt.itemsize if dt is not None else 1)
    return (fill * (size // max(1, len(fill)) + 1))[:size] if fill and size < 1 << 16 else fill


@FUZZ
@given(header=st.one_of(headers(), st.binary(max_size=80)), fill=st.binary(max_size=64),
       sized=st.booleans())
def test_the_wire_decoder_returns_a_sample_or_a_reason(header: bytes, fill: bytes, sized: bool) -> None:
    payload = payload_for(header, fill) if sized and len(header) == wire.HEADER_SIZE else fill
    try:
        sample = wire.decode(payload, header)
    except wire.WireError as exc:
        assert isinstance(exc.reason, wire.Reason)
        return
    assert sample.array.nbytes == len(payload) and sample.array.dtype in wire.DTYPE_CODES


@FUZZ
@given(header=headers(), values=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32),
                                          min_size=0, max_size=N_ACT + 2), fill=st.binary(max_size=32))
def test_no_bad_command_reaches_the_mirror(header: bytes, values: list[float], fill: bytes) -> None:
    """The DM's checks (``devices.nodes.dm``: the command's dtype and shape, finite values) and its apply:
    whatever arrives, what lands on the mirror is finite and in 0..1."""
    payload = np.asarray(values, "<f4").tobytes() if values else payload_for(header, fill)
    try:
        sample = wire.decode(payload, header, COMMAND)
        if wire.has_nonfinite(sample.array):
            raise wire.WireError(wire.Reason.NONFINITE, "NaN or Inf in array")
    except wire.WireError:
        return
    layout = bmc492_layout()
    cells = np.flatnonzero(layout).astype(np.int64)
    applied, grid = np.empty(N_ACT, np.float32), np.zeros(layout.size, np.float32)
    apply_to_grid(np.asarray(sample.array, np.float32), cells, applied, grid)
    assert np.all(np.isfinite(applied)) and applied.min() >= 0.0 and applied.max() <= 1.0


@FUZZ
@given(datagram=st.one_of(st.binary(max_size=200),
                          st.builds(lambda h, f: h + payload_for(h, f), headers(), st.binary(max_size=64))))
def test_a_local_link_datagram_decodes_or_is_rejected(datagram: bytes) -> None:
    payload, attachment = local_link.split(datagram)
    try:
        sample = wire.decode(payload, attachment, COMMAND)
    except wire.WireError as exc:
        assert isinstance(exc.reason, wire.Reason)
        return
    assert sample.array.shape == (N_ACT,)


@FUZZ
@given(headers_=st.lists(headers(), min_size=0, max_size=4), tail=st.binary(max_size=70),
       fill=st.binary(max_size=64))
def test_a_batch_splits_into_samples_or_is_rejected_whole(headers_: list[bytes], tail: bytes, fill: bytes) -> None:
    attachment = b"".join(headers_) + tail
    payload = b"".join(payload_for(h, fill) for h in headers_)
    try:
        samples = wire.decode_all(payload, attachment or None)
    except wire.WireError as exc:
        assert isinstance(exc.reason, wire.Reason)
        return
    assert sum(s.array.nbytes for s in samples) == len(payload)


JSON = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
                    max_leaves=12)


@FUZZ
@given(data=st.one_of(st.binary(max_size=100), JSON.map(lambda v: json.dumps(v).encode())))
def test_a_json_message_decodes_or_is_rejected(data: bytes) -> None:
    try:
        wire.decode_json(data)
    except wire.WireError as exc:
        assert exc.reason == wire.Reason.BAD_JSON


SETTABLE = st.sampled_from(["gain", "leak", "n_modes", "modal_gains", "reconstructor", "nope"])


@FUZZ
@given(request=st.dictionaries(SETTABLE, JSON, max_size=4))
def test_a_control_request_is_applied_or_refused_with_a_reason(request: dict) -> None:
    """``loop set`` with any JSON: the RTC's handler (``rtc.node.control.Control.set``) prepares through
    ``Pipeline.prepare``; a request either prepares, or is refused with a ValueError (pydantic's included)."""
    from pydantic import ValidationError

    from test_rtc import toy_pipeline

    pipe, _im, _m2c = toy_pipeline()
    unknown = set(request) - {"gain", "leak", "n_modes", "modal_gains", "reconstructor"}
    if unknown or not request:
        return  # refused before prepare, by name (Control.set)
    try:
        control = pipe.prepare(**request)
    except (ValidationError, ValueError):
        return
    config = control.config
    assert 0 <= config.gain and 0 <= config.leak <= 1 and 1 <= config.n_modes


TOML_VALUES = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=False, allow_infinity=False), st.booleans(),
                        st.text(max_size=10), st.lists(st.integers(-5, 500), max_size=3))
SECTIONS = {"loop": ["gain", "leak", "n_modes", "rate_hz", "controller", "modal_gains"],
            "turbulence": ["wind_ms", "seeing_arcsec", "n_pix", "n_act"], "wfs": ["n_pix_prop", "field_stop_lod"],
            "runtime": ["clock", "cube_seconds"], "nonsense": ["x"]}


@settings(max_examples=CASES // 4, derandomize=True, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(doc=st.one_of(
    st.dictionaries(st.sampled_from(sorted(SECTIONS)), st.dictionaries(
        st.sampled_from(sorted({k for v in SECTIONS.values() for k in v})), TOML_VALUES, max_size=3), max_size=3),
    st.binary(max_size=120)))
def test_a_toml_configuration_loads_or_names_what_is_wrong(doc, tmp_path: Path) -> None:
    from tools.assembly.config import BenchConfig, ConfigError, load_config
    from tools.assembly.toml_out import dumps

    path = tmp_path / "fuzz.toml"
    path.write_bytes(doc if isinstance(doc, bytes) else dumps(doc).encode())
    try:
        cfg = load_config(path)
    except ConfigError as exc:
        assert str(exc)
        return
    assert isinstance(cfg, BenchConfig)


def test_non_utf8_toml_is_a_config_error(tmp_path: Path) -> None:
    from tools.assembly.config import ConfigError, load_config

    path = tmp_path / "latin1.toml"
    path.write_bytes(b"[loop]\ngain = 0.5 # caf\xe9\n")
    with pytest.raises(ConfigError, match="UTF-8"):
        load_config(path)
