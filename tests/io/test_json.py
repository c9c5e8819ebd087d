"""Configs written by ``jsonable`` come back as the same frozen dataclasses."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from kltnet_jax.io import dataclass_from_record, jsonable


@dataclasses.dataclass(frozen=True)
class _Inner:
    channels: tuple[int, int] = (8, 16)
    name: str = "a"


@dataclasses.dataclass(frozen=True)
class _Outer:
    data: Path = Path("data/x")
    weights: Path | None = None
    inner: _Inner = _Inner()
    sizes: tuple[int, ...] = (1, 2, 3)
    rate: float = 0.5


def test_a_record_read_back_from_json_rebuilds_the_config():
    cfg = _Outer(data=Path("/tmp/d"), weights=Path("w.msgpack"), inner=_Inner((3, 4), "b"), sizes=(5,), rate=2.0)
    back = dataclass_from_record(_Outer, json.loads(json.dumps(jsonable(cfg))))
    assert back == cfg  # types too: Path, tuples, the nested dataclass
    assert isinstance(back.data, Path) and isinstance(back.inner.channels, tuple)


def test_missing_fields_take_their_defaults_and_unknown_ones_are_refused():
    assert dataclass_from_record(_Outer, {"rate": 1.0, "inner": {"name": "c"}}) == _Outer(
        rate=1.0, inner=_Inner(name="c")
    )
    with pytest.raises(ValueError, match="inner.*no field colour"):
        dataclass_from_record(_Outer, {"inner": {"colour": 1}})
    with pytest.raises(ValueError, match="expected a record of _Inner"):
        dataclass_from_record(_Outer, {"inner": 3})


def test_the_real_training_configs_round_trip():
    from kltnet_jax.train.flow import FlowTrainConfig
    from kltnet_jax.train.refiner import RefinerTrainConfig

    for cfg in (RefinerTrainConfig(data=Path("d"), seq_len=8), FlowTrainConfig()):
        assert dataclass_from_record(type(cfg), json.loads(json.dumps(jsonable(cfg)))) == cfg


def test_a_record_without_a_field_stands_for_its_default_or_its_unrecorded_value():
    """``config_differences`` with ``field_defaults``: a missing key is the field's default, unless
    the field's ``UNRECORDED`` metadata says older records ran at another value."""
    from kltnet_jax.io import UNRECORDED, config_differences, field_defaults

    @dataclasses.dataclass(frozen=True)
    class Cfg:
        added: int = 3
        changed: float = dataclasses.field(default=0.1, metadata={UNRECORDED: 1e-5})

    assert field_defaults(Cfg()) == {"added": 3, "changed": 1e-5}
    old = {}  # written before either field existed
    assert config_differences(old, jsonable(Cfg(changed=1e-5)), field_defaults(Cfg())) == []
    assert config_differences(old, jsonable(Cfg()), field_defaults(Cfg())) == ["changed: (not recorded) -> 0.1"]
    assert config_differences(old, jsonable(Cfg(added=4, changed=1e-5)), field_defaults(Cfg())) == [
        "added: (not recorded) -> 4"
    ]
