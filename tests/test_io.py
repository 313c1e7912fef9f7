"""Host utilities: JSON conversion, atomic writes and the machine description."""

import dataclasses
import json
import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asap_jax import io


@dataclasses.dataclass(frozen=True)
class _Inner:
    ranges: tuple[float, float] = (0.0, 1.5)
    dtype: object = np.dtype(np.uint8)


@dataclasses.dataclass(frozen=True)
class _Outer:
    name: str = "run"
    inner: _Inner = _Inner()
    out_dir: Path = Path("/tmp/out")
    seeds: tuple[int, ...] = (1, 2)
    extra: dict = dataclasses.field(default_factory=lambda: {3: np.float32(0.5), "b": None})


class _Pair(NamedTuple):
    a: int
    b: float


def test_config_dataclasses_become_plain_json_values():
    out = io.to_jsonable(_Outer())
    assert out == {
        "name": "run",
        "inner": {"ranges": [0.0, 1.5], "dtype": "uint8"},
        "out_dir": "/tmp/out",
        "seeds": [1, 2],
        "extra": {"3": 0.5, "b": None},
    }
    assert json.loads(json.dumps(out)) == out


def test_numpy_and_jax_values_become_python_scalars_and_lists():
    value = {
        "np_int": np.int64(3),
        "np_bool": np.bool_(True),
        "np_array": np.arange(4).reshape(2, 2),
        "jax_array": jnp.asarray([1.5, 2.5]),
        "jax_scalar": jnp.asarray(7),
        "pair": _Pair(1, 2.0),
        "type": jnp.float32,
        "nan": float("nan"),
    }
    out = io.to_jsonable(value)
    assert out["np_int"] == 3 and type(out["np_int"]) is int
    assert out["np_bool"] is True
    assert out["np_array"] == [[0, 1], [2, 3]]
    assert out["jax_array"] == [1.5, 2.5]
    assert out["jax_scalar"] == 7
    assert out["pair"] == [1, 2.0]
    assert out["type"] == "float32"
    assert np.isnan(out["nan"])
    json.dumps(out)


def test_typed_prng_keys_are_written_as_their_key_data():
    key = jax.random.key(5)
    assert io.to_jsonable(key) == np.asarray(jax.random.key_data(key)).tolist()


def test_unknown_objects_are_written_as_their_repr():
    class Thing:
        def __repr__(self):
            return "Thing()"

    assert io.to_jsonable([Thing()]) == ["Thing()"]


def test_atomic_write_creates_parents_replaces_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "a" / "b" / "file.bin"
    assert io.write_bytes_atomic(path, b"first") == path
    io.write_bytes_atomic(str(path), b"second")
    assert path.read_bytes() == b"second"
    assert sorted(p.name for p in path.parent.iterdir()) == ["file.bin"]


def test_atomic_write_keeps_the_usual_file_permissions(tmp_path):
    plain = tmp_path / "plain"
    plain.write_bytes(b"")
    atomic = io.write_bytes_atomic(tmp_path / "atomic", b"")
    assert atomic.stat().st_mode == plain.stat().st_mode


def test_a_failed_atomic_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "file.json"
    io.write_json_atomic(path, {"v": 1})

    def fail(*args):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        io.write_json_atomic(path, {"v": 2})
    assert json.loads(path.read_text()) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["file.json"]


def test_json_is_written_indented_exactly_as_json_dumps_would(tmp_path):
    payload = {"config": _Inner(), "values": np.arange(3)}
    path = io.write_json_atomic(tmp_path / "x.json", payload)
    assert path.read_bytes() == json.dumps(io.to_jsonable(payload), indent=2).encode()


def test_machine_info_has_the_one_schema_and_is_json_able():
    info = io.machine_info()
    assert set(info) == {
        "cpu",
        "cores",
        "python",
        "jax",
        "backend",
        "devices",
        "platform",
        "load_average",
        "packages",
    }
    assert info["packages"]["numpy"] == np.__version__
    assert set(info["packages"]) == {"jaxlib", "numpy", "scipy"}
    assert info["cores"] >= 1
    assert info["jax"] == jax.__version__
    assert info["backend"] == jax.default_backend()
    assert len(info["devices"]) == len(jax.devices())
    assert isinstance(info["cpu"], str) and info["cpu"]
    assert info["load_average"] is None or len(info["load_average"]) == 3
    assert json.loads(json.dumps(info)) == info


def test_a_new_setting_left_unset_is_not_a_difference():
    from asap_jax.files import config_diff

    saved = {"a": 1, "b": {"c": 2}}
    now = {"a": 1, "b": {"c": 2, "new": None}, "other": 3}
    assert config_diff(saved, now, where="x.json") == [
        "b.new: missing in x.json, now None",
        "other: missing in x.json, now 3",
    ]
    assert config_diff(saved, now, where="x.json", new_unset_ok=True) == [
        "other: missing in x.json, now 3"
    ]
