"""Model files that are data, never code: a zip of one JSON document and one ``.npz`` of arrays.

Unpickling a file runs whatever the file says, so qcp-bench's planners do not pickle: a model file
(``UCTPlanner.save``) is a zip holding

* ``qcp-bench.json``: the format tag, checked before anything else is read, and the model's
  state as JSON (numbers, strings, lists, mappings, and references to arrays);
* ``arrays.npz``: every array, read with ``allow_pickle=False`` (an object array is refused).

:func:`encode` turns a tree of plain data (``None``, bools, numbers, strings, lists, tuples,
dicts, sets, ``deque``, numpy arrays and scalars, numpy ``Generator`` s, torch tensors, and the
dataclasses registered with :func:`data_class`) into JSON and arrays; anything else (a class, a
function, an arbitrary object) is refused at save time with its path in the tree, so a file can
only ever hold data. :func:`decode` rebuilds the tree, and builds no class but those registered.
"""

from __future__ import annotations

import collections
import dataclasses
import io
import json
import os
import pathlib
import zipfile
from typing import Any

import numpy as np

DOCUMENT, ARRAYS = "qcp-bench.json", "arrays.npz"
#: keys that mark an encoded value that JSON has no type for
_MARKERS = ("__array__", "__tuple__", "__set__", "__deque__", "__items__", "__scalar__", "__generator__",
            "__tensor__", "__dataclass__")
#: the dataclasses a model file may hold, by qualified name (:func:`data_class`)
DATA_CLASSES: dict[str, type] = {}


def data_class(cls: type) -> type:
    """Register a dataclass of plain fields as data a model file may hold (a class decorator)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    DATA_CLASSES[f"{cls.__module__}.{cls.__qualname__}"] = cls
    return cls


class ModelFileError(ValueError):
    """A file that is not a model this package can load: the message names the file and why."""


def encode(obj: Any, arrays: dict[str, np.ndarray], path: str = "model") -> Any:
    """``obj`` as JSON-able data; its arrays are added to ``arrays`` (under ``"a<N>"``) and
    referenced by name. A TypeError names the first value that is not data."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, float)) and not isinstance(obj, np.generic):
        return obj
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise TypeError(f"cannot save {path}: an array of Python objects is not data")
        key = f"a{len(arrays)}"
        arrays[key] = obj
        return {"__array__": key}
    if isinstance(obj, np.generic):
        if obj.dtype.hasobject:
            raise TypeError(f"cannot save {path}: a numpy object scalar is not data")
        return {"__scalar__": obj.dtype.str, "value": obj.item()}
    if isinstance(obj, np.random.Generator):
        return {"__generator__": obj.bit_generator.state}
    if type(obj).__module__.startswith("torch") and type(obj).__name__ in ("Tensor", "Parameter"):
        key = f"a{len(arrays)}"
        arrays[key] = obj.detach().cpu().numpy()
        return {"__tensor__": key}
    name = f"{type(obj).__module__}.{type(obj).__qualname__}"
    if DATA_CLASSES.get(name) is type(obj):
        return {"__dataclass__": name, "fields": {f.name: encode(getattr(obj, f.name), arrays, f"{path}.{f.name}")
                                                   for f in dataclasses.fields(obj)}}
    if isinstance(obj, tuple):
        return {"__tuple__": [encode(v, arrays, f"{path}[{i}]") for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [encode(v, arrays, f"{path}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, collections.deque):
        return {"__deque__": [encode(v, arrays, f"{path}[{i}]") for i, v in enumerate(obj)], "maxlen": obj.maxlen}
    if isinstance(obj, (set, frozenset)):
        items = [encode(v, arrays, f"{path}{{}}") for v in obj]
        return {"__set__": sorted(items, key=lambda v: json.dumps(v, sort_keys=True))}
    if isinstance(obj, dict):
        if all(isinstance(k, str) and not k.startswith("__") for k in obj):
            return {k: encode(v, arrays, f"{path}.{k}") for k, v in obj.items()}
        return {"__items__": [[encode(k, arrays, f"{path} key"), encode(v, arrays, f"{path}[{k!r}]")]
                              for k, v in obj.items()]}
    raise TypeError(f"cannot save {path}: {type(obj).__module__}.{type(obj).__qualname__} is not plain data "
                    "(model files hold numbers, strings, lists, mappings and arrays, never objects)")


def decode(data: Any, arrays: Any) -> Any:
    """The tree :func:`encode` described (``arrays``: the ``.npz`` it wrote, or a mapping)."""
    if isinstance(data, list):
        return [decode(v, arrays) for v in data]
    if not isinstance(data, dict):
        return data
    marker = next((m for m in _MARKERS if m in data), None)
    if marker is None:
        return {k: decode(v, arrays) for k, v in data.items()}
    if marker == "__array__":
        return np.array(arrays[data["__array__"]])
    if marker == "__tensor__":
        import torch

        return torch.from_numpy(np.array(arrays[data["__tensor__"]]))
    if marker == "__scalar__":
        return np.dtype(data["__scalar__"]).type(data["value"])
    if marker == "__generator__":
        state = data["__generator__"]
        name = state.get("bit_generator") if isinstance(state, dict) else None
        if name not in ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64"):
            raise ModelFileError(f"unknown bit generator {name!r} in a saved numpy Generator")
        bit_generator = getattr(np.random, name)()
        bit_generator.state = state
        return np.random.Generator(bit_generator)
    if marker == "__dataclass__":
        cls = DATA_CLASSES.get(data["__dataclass__"])
        if cls is None:
            raise ModelFileError(f"a model file names the class {data['__dataclass__']!r}, which is not data "
                                 "qcp-bench loads")
        return cls(**{k: decode(v, arrays) for k, v in data["fields"].items()})
    if marker == "__tuple__":
        return tuple(decode(v, arrays) for v in data["__tuple__"])
    if marker == "__set__":
        return {_hashable(decode(v, arrays)) for v in data["__set__"]}
    if marker == "__deque__":
        return collections.deque((decode(v, arrays) for v in data["__deque__"]), maxlen=data.get("maxlen"))
    return {_hashable(decode(k, arrays)): decode(v, arrays) for k, v in data["__items__"]}


def _hashable(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def write_model_file(target: str | os.PathLike | io.BufferedIOBase, document: dict[str, Any],
                     arrays: dict[str, np.ndarray]) -> None:
    """Write ``document`` (JSON-able, with its ``"format"`` tag) and ``arrays`` as a model file
    (a path gets the ``.zip`` suffix when it has none, as SB3's ``save`` does)."""
    if "format" not in document:
        raise ValueError("a model document needs a 'format' tag")
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    payload = json.dumps(document, indent=1, allow_nan=True).encode("utf-8")
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(DOCUMENT, payload)
        archive.writestr(ARRAYS, buffer.getvalue())
    if hasattr(target, "write"):
        target.write(out.getvalue())
        return
    path = pathlib.Path(target)
    if path.suffix != ".zip":
        path = path.with_name(path.name + ".zip")
    path.write_bytes(out.getvalue())


def read_model_file(source: str | os.PathLike | io.BufferedIOBase, formats: tuple[str, ...],
                    what: str = "model") -> tuple[dict[str, Any], Any]:
    """``(document, arrays)`` of a model file whose format tag is one of ``formats``; a
    :class:`ModelFileError` naming the file otherwise. The tag is checked before the arrays are
    opened, and the arrays are read without pickle."""
    name = os.fspath(source) if isinstance(source, (str, os.PathLike)) else getattr(source, "name", "<buffer>")
    if isinstance(source, (str, os.PathLike)):
        path = pathlib.Path(source)
        if not path.is_file() and pathlib.Path(f"{path}.zip").is_file():
            path = pathlib.Path(f"{path}.zip")
        if not path.is_file():
            raise ModelFileError(f"cannot load {name!r}: no such file")
        raw = path.read_bytes()
    else:
        raw = source.read()
    try:
        archive = zipfile.ZipFile(io.BytesIO(raw))
    except zipfile.BadZipFile:
        raise ModelFileError(f"cannot load {name!r}: not a zip file (truncated, or not a {what} file)") from None
    with archive:
        names = archive.namelist()
        if DOCUMENT not in names:
            if "data" in names:  # Stable-Baselines3's layout: what qcp-bench wrote up to 2026-12-17
                raise ModelFileError(
                    f"cannot load {name!r}: it is a Stable-Baselines3-style zip (qcp-bench's {what} format 1, "
                    "written until 2026-12-17, or another library's), whose 'data' may hold pickled Python objects, "
                    "and qcp-bench no longer unpickles model files (docs/reliability.md). Train the agent again, or, "
                    "if you trust the file, load it with a qcp-bench from before that date and save it again")
            raise ModelFileError(f"cannot load {name!r}: no {DOCUMENT} in it, so not a qcp-bench {what} file")
        try:
            document = json.loads(archive.read(DOCUMENT).decode("utf-8"))
        except (ValueError, UnicodeDecodeError, zipfile.BadZipFile, OSError) as exc:
            raise ModelFileError(f"cannot load {name!r}: its {DOCUMENT} is damaged ({exc})") from None
        tag = document.get("format") if isinstance(document, dict) else None
        if tag not in formats:
            raise ModelFileError(f"cannot load {name!r}: its format is {tag!r}; this version of qcp-bench reads "
                                 f"{', '.join(formats)}")
        try:
            arrays = dict(np.load(io.BytesIO(archive.read(ARRAYS)), allow_pickle=False)) if ARRAYS in names else {}
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
            raise ModelFileError(f"cannot load {name!r}: its arrays are damaged or hold Python objects ({exc})") from None
    return document, arrays


__all__ = ["encode", "decode", "data_class", "DATA_CLASSES", "write_model_file", "read_model_file", "ModelFileError", "DOCUMENT", "ARRAYS"]
