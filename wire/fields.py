"""Field-level codec of the wire format: raw arrays and checked scalars (see wire.py).

Every check raises WireError with a `reason` (one of REASONS) and a message naming the
field and the bad value, so services can count rejections by category.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

REASONS = ("oversize", "malformed", "version", "unknown_type", "unexpected_type", "missing_field",
           "unknown_field", "type", "dtype", "shape", "non_finite", "action_range", "value_range",
           "wrong_run", "superseded")   # (superseded: a valid message of an older learner epoch)
_DTYPES = {"<f4", "<f8", "<i8", "<i4", "|b1", "|u1", "<u2", "<u4"}   # arrays we ever send
_INT64_MAX = 2**63 - 1


class WireError(ValueError):
    """A message failed to decode; `reason` is one of REASONS."""

    def __init__(self, reason: str, message: str):
        super().__init__(f"{reason}: {message}")
        self.reason = reason


def pack_array(arr: np.ndarray) -> list:
    arr = np.asarray(arr)
    if not arr.flags.c_contiguous:      # (np.ascontiguousarray would turn a 0-d array into 1-d)
        arr = arr.copy(order="C")
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    return [arr.dtype.str, list(arr.shape), arr.reshape(-1).data.cast("B") if arr.size else b""]


def read_array(value: Any, name: str, want: np.dtype | None = None,
           shape: tuple[int | None, ...] | None = None, finite: bool = True) -> np.ndarray:
    """Triple -> read-only array view of the message bytes, checked against want/shape."""
    if not (isinstance(value, list) and len(value) == 3 and isinstance(value[0], str)
            and isinstance(value[1], list) and isinstance(value[2], bytes)):
        raise WireError("malformed", f"field {name!r}: expected [dtype, shape, bytes]")
    dstr, dims, buf = value
    if dstr not in _DTYPES:
        raise WireError("dtype", f"field {name!r}: dtype {dstr!r} not allowed")
    dt = np.dtype(dstr)
    if want is not None and dt != want:
        raise WireError("dtype", f"field {name!r}: dtype {dt}, expected {want}")
    if len(dims) > 8 or not all(type(d) is int and 0 <= d <= _INT64_MAX for d in dims):
        raise WireError("shape", f"field {name!r}: bad shape {dims!r}")
    if shape is not None and (len(dims) != len(shape)
                              or any(s is not None and s != d for s, d in zip(shape, dims))):
        raise WireError("shape", f"field {name!r}: shape {tuple(dims)}, expected {shape}")
    if math.prod(dims) * dt.itemsize != len(buf):
        raise WireError("shape", f"field {name!r}: {len(buf)} bytes for shape {tuple(dims)} {dt}")
    arr = np.frombuffer(buf, dtype=dt).reshape(dims)
    if finite and dt.kind == "f" and not np.isfinite(arr).all():
        raise WireError("non_finite", f"field {name!r}: contains NaN or inf")
    if dt.kind == "b" and arr.size and arr.view(np.uint8).max() > 1:
        raise WireError("value_range", f"field {name!r}: bool bytes other than 0/1")
    return arr


def get_field(d: dict, name: str) -> Any:
    if name not in d:
        raise WireError("missing_field", f"field {name!r} missing")
    return d[name]


def get_int(d: dict, name: str, lo: int = 0, hi: int = _INT64_MAX) -> int:
    v = get_field(d, name)
    if type(v) is not int:
        raise WireError("type", f"field {name!r}: expected int, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise WireError("value_range", f"field {name!r}: {v} outside [{lo}, {hi}]")
    return v


def get_float(d: dict, name: str, optional: bool = False) -> float | None:
    v = get_field(d, name)
    if v is None and optional:
        return None
    if type(v) not in (int, float):
        raise WireError("type", f"field {name!r}: expected a number, got {type(v).__name__}")
    if not math.isfinite(v):
        raise WireError("non_finite", f"field {name!r}: {v}")
    return float(v)


def get_typed(d: dict, name: str, tp: type) -> Any:
    v = get_field(d, name)
    if type(v) is not tp:
        raise WireError("type", f"field {name!r}: expected {tp.__name__}, got {type(v).__name__}")
    return v


def get_plain_map(d: dict, name: str) -> dict:
    """A str-keyed map of plain values (status counters, control args), validated."""
    v = get_field(d, name)
    if not isinstance(v, dict):
        raise WireError("malformed", f"field {name!r}: expected a map")
    return plain_value(v, name)


def plain_value(v: Any, name: str, depth: int = 0) -> Any:
    """Status/control values: scalars, lists and str-keyed maps of them, finite, shallow."""
    if depth > 4:
        raise WireError("malformed", f"field {name!r}: nested too deep")
    if v is None or type(v) in (bool, int, str):
        return v
    if type(v) is float:
        if not math.isfinite(v):
            raise WireError("non_finite", f"field {name!r}: {v}")
        return v
    if isinstance(v, list):
        return [plain_value(x, name, depth + 1) for x in v]
    if isinstance(v, dict) and all(isinstance(k, str) for k in v):
        return {k: plain_value(x, f"{name}.{k}", depth + 1) for k, x in v.items()}
    raise WireError("type", f"field {name!r}: unsupported value of type {type(v).__name__}")


def to_python(v: Any) -> Any:
    """numpy scalars/arrays inside plain fields -> Python values msgpack can pack."""
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: to_python(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_python(x) for x in v]
    return v
