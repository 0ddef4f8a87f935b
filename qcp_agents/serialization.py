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
import zlib
from typing import Any

import numpy as np

from qcp_envs.checks import excerpt

DOCUMENT, ARRAYS = "qcp-bench.json", "arrays.npz"
#: keys that mark an encoded value that JSON has no type for
_MARKERS = ("__array__", "__tuple__", "__set__", "__deque__", "__items__", "__scalar__", "__generator__",
            "__tensor__", "__dataclass__")
#: the dataclasses a model file may hold, by qualified name (:func:`data_class`)
DATA_CLASSES: dict[str, type] = {}

# ---------------------------------------------------------------------- bounds of what is read
# Every file the package loads is read within these bounds, checked against the sizes a zip and a
# .npy header declare before anything is allocated (docs/reliability.md, "Bounded reads", gives
# the real files' sizes and the margins). A file over one is refused with a ModelFileError that
# names it and the bound.
MiB = 2**20
#: a model file (a planner's or a learner's zip, a checkpoint) on disk, and its members: at most
#: this many, each at most MAX_MEMBER_BYTES and all together at most MAX_UNPACKED_BYTES uncompressed
MAX_FILE_BYTES = 4096 * MiB
MAX_MEMBERS = 64
MAX_MEMBER_BYTES = 2048 * MiB
MAX_UNPACKED_BYTES = 4096 * MiB
#: a JSON document (a model file's, a learner's ``data``, experiment.json, claims.json ...)
MAX_JSON_BYTES = 64 * MiB
MAX_JSON_DEPTH = 100
#: one array of a model file: its dimensions; its bytes must be what its member holds
MAX_ARRAY_DIMS = 32


def nesting_depth(value: Any, limit: int) -> int:
    """How deep lists and dicts nest in ``value`` (a parsed document), walked without recursion and
    stopped past ``limit``."""
    deepest, todo = 0, [(value, 1)]
    while todo and deepest <= limit:
        node, depth = todo.pop()
        children = node.values() if isinstance(node, dict) else node if isinstance(node, list) else None
        if children is not None:
            deepest = max(deepest, depth)
            todo.extend((child, depth + 1) for child in children if isinstance(child, (dict, list)))
    return deepest


def parse_json(raw: bytes, name: Any, what: str = "JSON", max_bytes: int = MAX_JSON_BYTES) -> Any:
    """``raw`` parsed as JSON within :data:`MAX_JSON_BYTES` and :data:`MAX_JSON_DEPTH`, or a
    :class:`ModelFileError` naming ``name`` (the file, or the member of one) and what is wrong. The
    size is checked before parsing; the depth while parsing (Python's parser stops at its recursion
    limit, a RecursionError caught here) and after it, before anything recurses into the value."""
    if len(raw) > max_bytes:
        raise ModelFileError(f"cannot load {name!r}: its {what} is {len(raw):,} bytes, over the limit of "
                             f"{max_bytes:,}")
    too_deep = f"cannot load {name!r}: its {what} is nested deeper than the limit of {MAX_JSON_DEPTH}"
    try:
        value = json.loads(raw.decode("utf-8"))
    except RecursionError:
        raise ModelFileError(too_deep) from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise ModelFileError(f"cannot load {name!r}: its {what} is damaged ({excerpt(str(exc))})") from None
    if nesting_depth(value, MAX_JSON_DEPTH) > MAX_JSON_DEPTH:
        raise ModelFileError(too_deep)
    return value


def open_zip(source: str | os.PathLike | io.BufferedIOBase, name: Any, what: str) -> zipfile.ZipFile:
    """A model file's zip, its size and its members' declared sizes within the bounds above (a
    path is opened in place, not read whole); a :class:`ModelFileError` naming the file otherwise."""
    if isinstance(source, (str, os.PathLike)):
        size = os.path.getsize(source)
        if size > MAX_FILE_BYTES:
            raise ModelFileError(f"cannot load {name!r}: it is {size:,} bytes, over the limit of {MAX_FILE_BYTES:,} "
                                 f"for a {what} file")
        handle: Any = source
    else:
        raw = source.read(MAX_FILE_BYTES + 1)
        if len(raw) > MAX_FILE_BYTES:
            raise ModelFileError(f"cannot load {name!r}: it is over the limit of {MAX_FILE_BYTES:,} bytes for a "
                                 f"{what} file")
        handle = io.BytesIO(raw)
    try:
        archive = zipfile.ZipFile(handle)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, OSError, EOFError):
        raise ModelFileError(f"cannot load {name!r}: not a zip file (truncated, or not a {what} file)") from None
    members = archive.infolist()
    problem = None
    if len(members) > MAX_MEMBERS:
        problem = f"it has {len(members):,} members, over the limit of {MAX_MEMBERS}"
    elif any(m.file_size > MAX_MEMBER_BYTES for m in members):
        big = max(members, key=lambda m: m.file_size)
        problem = f"its member {excerpt(big.filename)} unpacks to {big.file_size:,} bytes, over the limit of {MAX_MEMBER_BYTES:,}"
    elif sum(m.file_size for m in members) > MAX_UNPACKED_BYTES:
        problem = f"it unpacks to {sum(m.file_size for m in members):,} bytes, over the limit of {MAX_UNPACKED_BYTES:,}"
    if problem:
        archive.close()
        raise ModelFileError(f"cannot load {name!r}: {problem}")
    return archive


def read_member(archive: zipfile.ZipFile, member: str, name: Any, limit: int = MAX_MEMBER_BYTES) -> bytes:
    """A member's bytes, at most its declared size (zipfile reads no more) and at most ``limit``."""
    info = archive.getinfo(member)
    if info.file_size > limit:
        raise ModelFileError(f"cannot load {name!r}: its {member} unpacks to {info.file_size:,} bytes, over the "
                             f"limit of {limit:,}")
    try:
        return archive.read(info)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError, RuntimeError, zlib.error) as exc:
        raise ModelFileError(f"cannot load {name!r}: its {member} is damaged ({excerpt(str(exc))})") from None


def read_arrays(raw: bytes, name: Any) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz``, each .npy header read first: a dtype that holds no Python objects,
    at most :data:`MAX_ARRAY_DIMS` dimensions, and a declared size that is exactly what the member
    holds (a 14 kB file cannot make numpy allocate the 3 GiB its header claims); read without pickle."""
    try:
        inner = zipfile.ZipFile(io.BytesIO(raw))
    except (zipfile.BadZipFile, ValueError, OSError, EOFError):
        raise ModelFileError(f"cannot load {name!r}: its {ARRAYS} is not an npz archive") from None
    out = {}
    with inner:
        if len(inner.infolist()) > 100_000:
            raise ModelFileError(f"cannot load {name!r}: its {ARRAYS} holds over 100,000 arrays")
        for info in inner.infolist():
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            try:
                with inner.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    reader = {(1, 0): np.lib.format.read_array_header_1_0,
                              (2, 0): np.lib.format.read_array_header_2_0}.get(version)
                    if reader is None:
                        raise ValueError(f"unknown .npy version {version}")
                    shape, fortran, dtype = reader(fh, max_header_size=10_000)
                    offset = fh.tell()
                if dtype.hasobject:
                    raise ValueError("an array of Python objects is not data")
                if len(shape) > MAX_ARRAY_DIMS:
                    raise ValueError(f"{len(shape)} dimensions, over the limit of {MAX_ARRAY_DIMS}")
                declared = dtype.itemsize
                for n in shape:
                    declared *= int(n)
                if declared != info.file_size - offset:
                    raise ValueError(f"its header declares {declared:,} bytes, its member holds "
                                     f"{info.file_size - offset:,}")
                with inner.open(info) as fh:
                    out[key] = np.lib.format.read_array(fh, allow_pickle=False)
            except ModelFileError:
                raise
            except (ValueError, OSError, EOFError, zipfile.BadZipFile, TypeError, SyntaxError, OverflowError,
                    zlib.error) as exc:
                raise ModelFileError(f"cannot load {name!r}: its arrays are damaged or hold Python objects (array "
                                     f"{excerpt(key)}: {excerpt(str(exc), 160)})") from None
    return out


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
        source = path
    with open_zip(source, name, what) as archive:
        names = archive.namelist()
        if DOCUMENT not in names:
            if "data" in names:  # Stable-Baselines3's layout: what qcp-bench wrote up to 2026-12-17
                raise ModelFileError(
                    f"cannot load {name!r}: it is a Stable-Baselines3-style zip (qcp-bench's {what} format 1, "
                    "written until 2026-12-17, or another library's), whose 'data' may hold pickled Python objects, "
                    "and qcp-bench no longer unpickles model files (docs/reliability.md). Train the agent again, or, "
                    "if you trust the file, load it with a qcp-bench from before that date and save it again")
            raise ModelFileError(f"cannot load {name!r}: no {DOCUMENT} in it, so not a qcp-bench {what} file")
        document = parse_json(read_member(archive, DOCUMENT, name, MAX_JSON_BYTES), name, DOCUMENT)
        tag = document.get("format") if isinstance(document, dict) else None
        if not isinstance(tag, str) or tag not in formats:
            raise ModelFileError(f"cannot load {name!r}: its format is {excerpt(tag)}; this version of qcp-bench "
                                 f"reads {', '.join(formats)}")
        arrays = read_arrays(read_member(archive, ARRAYS, name), name) if ARRAYS in names else {}
    return document, arrays


__all__ = ["encode", "decode", "data_class", "DATA_CLASSES", "write_model_file", "read_model_file", "ModelFileError", "DOCUMENT",
           "ARRAYS", "parse_json", "nesting_depth", "open_zip", "read_member", "read_arrays", "excerpt"]
