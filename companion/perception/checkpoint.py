"""Load YOLOv8-seg / FastSAM weights WITHOUT ultralytics and without running checkpoint code.

``.pt`` (torch zip format, e.g. the released FastSAM-s.pt / FastSAM-x.pt, which pickle a whole
ultralytics 8.0.x ``SegmentationModel`` object in fp16): read by our own zip reader and a restricted
unpickler.  It rebuilds only tensors (from the archive's raw storages), plain containers and safe
scalars.  Class references of ultralytics / torch.nn / numpy become inert placeholders that only
record the state pickle gives them (their code is never imported nor called).  The one callable a
genuine ultralytics 8.0.x checkpoint holds, ``getattr(ultralytics.nn.modules.head.Detect,
"forward")`` (its Segment head keeps ``Detect.forward`` as an attribute; protocol 2 pickles that as
a ``getattr`` call), is answered with an inert :class:`PlaceholderAttribute` record: no attribute
of anything is read, and calling or mutating the record is refused.  Every other global
(``os.system``, ``builtins.eval``, ``getattr`` on anything but a placeholder class ...) is refused
with a clear error by a scan of the pickle's opcodes before a single object is built, and again
by ``find_class`` while loading.  ``.safetensors``: a flat state dict.  Result: a flat
``{name: float32 tensor}`` in the ultralytics layout (``model.0.conv.weight`` ...
``model.22.proto.cv3.bn.*``).
"""

from __future__ import annotations

import collections
import io
import pickle
import pickletools
import zipfile
from pathlib import Path

import torch

from companion.perception.errors import PerceptionError

_STORAGE_DTYPES = {
    "FloatStorage": torch.float32, "HalfStorage": torch.float16, "DoubleStorage": torch.float64,
    "BFloat16Storage": torch.bfloat16, "LongStorage": torch.int64, "IntStorage": torch.int32,
    "ShortStorage": torch.int16, "CharStorage": torch.int8, "ByteStorage": torch.uint8, "BoolStorage": torch.bool,
}
_PLACEHOLDER_MODULES = ("ultralytics", "torch.nn.modules", "numpy", "models", "utils", "argparse", "types",
                        "pathlib", "_codecs")
_SAFE_BUILTINS = {"set": set, "frozenset": frozenset, "slice": slice, "tuple": tuple, "list": list,
                  "dict": dict, "int": int, "float": float, "complex": complex, "bool": bool, "str": str,
                  "bytes": bytes, "bytearray": bytearray}
_BUILTIN_MODULES = ("builtins", "__builtin__")
# from the module's own dict: ``getattr(torch, name)`` on an unknown name would run torch's lazy
# submodule import (torch._dynamo, torch.onnx ...) for whatever name a file gives
_TORCH_DTYPES = {k: v for k, v in vars(torch).items() if isinstance(v, torch.dtype)}
_MAX_ARCHIVE_BYTES = 4 << 30  # FastSAM-x.pt is 145 MB; a larger declared size is a zip bomb, not weights


def _refuse(what: str) -> pickle.UnpicklingError:
    return pickle.UnpicklingError(f"refused {what}: a weights file may hold only tensors and plain data")


def _is_placeholder_module(module: str) -> bool:
    return any(module == m or module.startswith(m + ".") for m in _PLACEHOLDER_MODULES)


def _public_name(name) -> bool:
    """An attribute a checkpoint may name: a plain identifier, no dunder / private (``__globals__``, ``_args``)."""
    return isinstance(name, str) and name.isidentifier() and not name.startswith("_")


def _global_allowed(module: str, name: str) -> bool:
    """The globals the unpickler answers (the same rule for the opcode scan and ``find_class``)."""
    if module == "torch._utils":
        return name in ("_rebuild_tensor_v2", "_rebuild_parameter", "_rebuild_parameter_with_state")
    if module == "collections":
        return name == "OrderedDict"
    if module == "torch":
        return name in _STORAGE_DTYPES or name in ("Size", "device") or name in _TORCH_DTYPES
    if module in _BUILTIN_MODULES:
        return name in _SAFE_BUILTINS or name == "getattr"
    if _is_placeholder_module(module):  # a class, or (protocol >= 4) ``Class.attr`` for what 2 pickles as getattr
        head, *attrs = name.split(".")
        return head.isidentifier() and len(attrs) <= 1 and all(_public_name(a) for a in attrs)
    return False


class Placeholder:
    """Stands in for a class of the checkpoint's author: records constructor args and pickled state."""

    _qualname = "?"

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        obj.__dict__["_args"] = args
        obj.__dict__["_items"] = []
        return obj

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        self.__dict__["_state"] = state

    def __setitem__(self, k, v):
        self.__dict__["_items"].append((k, v))

    def append(self, v):
        self.__dict__["_items"].append(v)

    def extend(self, vs):
        self.__dict__["_items"].extend(vs)

    def __repr__(self):
        return f"<placeholder {self._qualname}>"


class _Sealed:
    """Objects the pickle may hold but never change: BUILD (``__setstate__``) and setattr are refused."""

    __slots__ = ()

    def __setattr__(self, k, v):
        raise _refuse(f"setting {k!r} on {self!r}")

    def __setstate__(self, state):
        raise _refuse(f"BUILD on {self!r}")


class PlaceholderAttribute(_Sealed):
    """What ``getattr(placeholder class, name)`` gives: the two names, nothing to call."""

    __slots__ = ("owner", "name")

    def __init__(self, owner: str, name: str):
        object.__setattr__(self, "owner", owner)
        object.__setattr__(self, "name", name)

    def __call__(self, *args, **kwargs):
        raise _refuse(f"call of {self!r} (an attribute reference is a name here, never code to run)")

    def __repr__(self):
        return f"<placeholder attribute {self.owner}.{self.name}>"


class _StorageType(_Sealed):
    __slots__ = ("dtype",)

    def __init__(self, dtype: torch.dtype):
        object.__setattr__(self, "dtype", dtype)

    def __repr__(self):
        return f"<storage type {self.dtype}>"


class _Rebuild(_Sealed):
    """One of torch's rebuild functions, sealed (a BUILD could otherwise set a plain function's ``__defaults__``)."""

    __slots__ = ("fn",)

    def __init__(self, fn):
        object.__setattr__(self, "fn", fn)

    def __call__(self, *args):
        return self.fn(*args)

    def __repr__(self):
        return f"<rebuild {self.fn.__name__}>"


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    if not isinstance(storage, torch.Tensor):
        raise pickle.UnpicklingError("tensor without a storage")
    size, stride = tuple(size), tuple(stride)
    if not all(type(v) is int for v in (*size, *stride, storage_offset)):
        raise pickle.UnpicklingError(f"tensor size / stride / offset not integers: {size!r:.60} {stride!r:.60}")
    view = torch.as_strided(storage, size, stride, storage_offset)  # torch checks the storage's bounds
    if view.numel() > max(storage.numel(), 1):  # stride-0 views: a few bytes that clone to terabytes
        raise pickle.UnpicklingError(f"tensor of {view.numel()} elements on a storage of {storage.numel()}")
    return view.clone()


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, state=None):
    if not isinstance(data, torch.Tensor):
        raise pickle.UnpicklingError("parameter without a tensor")
    return data


_REBUILD = {"_rebuild_tensor_v2": _Rebuild(_rebuild_tensor_v2), "_rebuild_parameter": _Rebuild(_rebuild_parameter),
            "_rebuild_parameter_with_state": _Rebuild(_rebuild_parameter)}
_STRING_OPS = {"SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "STRING", "BINSTRING", "SHORT_BINSTRING"}


def scan_globals(data: bytes) -> None:
    """Refuse the pickle before anything is built if it names a global :func:`_global_allowed` refuses.

    GLOBAL / INST name theirs inline; STACK_GLOBAL (protocol >= 4) takes two strings from the stack,
    followed here through the memo; one whose names are computed is refused.  Extension-registry
    opcodes (EXT1/2/4) are refused outright: torch never writes them.
    """
    memo: dict[int, str | None] = {}
    stack: list[str | None] = []  # string literals pushed, None for anything else (only the top matters)
    for op, arg, _pos in pickletools.genops(data):
        name = op.name
        if name in ("GLOBAL", "INST"):
            module, _, attr = str(arg).partition(" ")
            if not _global_allowed(module, attr):
                raise _refuse(f"global {module}.{attr!s}")
        elif name == "STACK_GLOBAL":
            module, attr = (stack[-2], stack[-1]) if len(stack) >= 2 else (None, None)
            if not (isinstance(module, str) and isinstance(attr, str)):
                raise _refuse("STACK_GLOBAL with computed names")
            if not _global_allowed(module, attr):
                raise _refuse(f"global {module}.{attr}")
        elif name.startswith("EXT"):
            raise _refuse(f"extension-registry opcode {name}")
        if name in ("MEMOIZE", "PUT", "BINPUT", "LONG_BINPUT"):
            memo[len(memo) if name == "MEMOIZE" else int(arg)] = stack[-1] if stack else None
            continue
        if name == "FRAME":  # protocol 4 framing: no stack effect
            continue
        if name in ("GET", "BINGET", "LONG_BINGET"):
            stack.append(memo.get(int(arg)))
        else:
            stack.append(arg if name in _STRING_OPS and isinstance(arg, str) else None)
        del stack[:-2]


class RestrictedUnpickler(pickle.Unpickler):
    """Only tensors, plain containers, dtypes and inert placeholders.  ``records`` maps storage keys to bytes."""

    def __init__(self, file, records: dict[str, bytes] | None = None):
        super().__init__(file)
        self.records = records or {}
        self.placeholders: dict[str, type] = {}

    def _placeholder_class(self, module: str, name: str) -> type:
        full = f"{module}.{name}"
        cls = self.placeholders.get(full)
        if cls is None:
            cls = self.placeholders[full] = type(name, (Placeholder,), {"_qualname": full,
                                                                        "__module__": f"<placeholder {module}>"})
        return cls

    def _getattr(self, *args):
        """``getattr`` as pickle calls it: only (placeholder class, public name) -> an inert record."""
        if len(args) != 2:
            raise _refuse(f"getattr with {len(args)} arguments")
        owner, name = args
        if not any(owner is c for c in self.placeholders.values()):
            raise _refuse(f"getattr on {type(owner).__name__} {owner!r:.60} (only on placeholder classes)")
        if not _public_name(name):
            raise _refuse(f"getattr of {name!r:.60} on {owner!r}")
        return PlaceholderAttribute(owner._qualname, name)

    def find_class(self, module: str, name: str):
        if not _global_allowed(module, name):
            raise _refuse(f"global {module}.{name}")
        if module == "torch._utils":
            return _REBUILD[name]
        if module == "collections":
            return collections.OrderedDict
        if module == "torch":
            if name in _STORAGE_DTYPES:
                return _StorageType(_STORAGE_DTYPES[name])
            return tuple if name == "Size" else str if name == "device" else _TORCH_DTYPES[name]
        if module in _BUILTIN_MODULES:
            return self._getattr if name == "getattr" else _SAFE_BUILTINS[name]
        head, _, attr = name.partition(".")
        cls = self._placeholder_class(module, head)
        return PlaceholderAttribute(cls._qualname, attr) if attr else cls

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage" and isinstance(pid[1], _StorageType)):
            raise pickle.UnpicklingError(f"unsupported persistent id {pid!r:.80}")
        _, st, key, _location, numel = pid[:5]
        if type(numel) is not int or numel < 0 or not isinstance(key, str):
            raise pickle.UnpicklingError(f"malformed storage reference {pid!r:.80}")
        data = self.records.get(key)
        if data is None:
            raise pickle.UnpicklingError(f"storage {key!r:.40} missing from the archive")
        itemsize = torch.empty((), dtype=st.dtype).element_size()
        if len(data) < numel * itemsize:
            raise pickle.UnpicklingError(f"storage {key!r} truncated ({len(data)} bytes < {numel} x {itemsize})")
        return torch.frombuffer(bytearray(data[: numel * itemsize]), dtype=st.dtype) if numel else \
            torch.empty((0,), dtype=st.dtype)


def read_torch_zip(path: Path):
    """Unpickle a torch zip checkpoint with :class:`RestrictedUnpickler` (no torch.load involved)."""
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise PerceptionError(f"{path}: not a torch zip checkpoint (legacy or corrupt file): {e}") from e
    with zf:
        names = zf.namelist()
        pkl = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
        if len(pkl) != 1:
            raise PerceptionError(f"{path}: no single data.pkl in the archive")
        declared = sum(i.file_size for i in zf.infolist())
        if declared > _MAX_ARCHIVE_BYTES:
            raise PerceptionError(f"{path}: archive declares {declared / 2**30:.1f} GiB unpacked (a zip bomb, not weights)")
        prefix = pkl[0][: -len("data.pkl")]
        bo = prefix + "byteorder"
        try:
            if bo in names and zf.read(bo).strip() not in (b"little", b""):
                raise PerceptionError(f"{path}: big-endian checkpoints are not supported")
            data = zf.read(pkl[0])
            scan_globals(data)  # refuse before anything is built
            records = {n[len(prefix) + 5:]: zf.read(n) for n in names if n.startswith(prefix + "data/")}
            return RestrictedUnpickler(io.BytesIO(data), records).load()
        except PerceptionError:
            raise
        except Exception as e:  # untrusted bytes: every failure is a clear start-up error
            raise PerceptionError(f"{path}: refused or corrupt checkpoint: {type(e).__name__}: {e}") from e


def _module_state(obj, prefix: str, out: dict, path: list, budget: list[int]) -> None:
    """Flatten a placeholder nn.Module tree (its pickled __dict__) into ``out``.

    Modules may be shared (ultralytics' one SiLU instance sits in every Conv), so this is a DAG walk;
    a module inside itself (a cycle) and more than 100,000 module visits are refused.
    """
    state = obj.__dict__.get("_state") if isinstance(obj, Placeholder) else None
    if isinstance(state, tuple) and state and isinstance(state[0], dict):  # (dict state, slot state)
        state = state[0]
    if not isinstance(state, dict):
        return
    budget[0] -= 1
    if budget[0] < 0 or any(obj is o for o in path):
        raise PerceptionError(f"checkpoint module tree loops or is too large at {prefix[:80]!r}")
    skip = state.get("_non_persistent_buffers_set")
    skip = skip if isinstance(skip, (set, frozenset)) else set()
    for group in ("_parameters", "_buffers"):
        entries = state.get(group)
        for k, v in (entries.items() if isinstance(entries, dict) else ()):
            if isinstance(k, str) and isinstance(v, torch.Tensor) and not (group == "_buffers" and k in skip):
                out[prefix + k] = v
    children = state.get("_modules")
    path.append(obj)
    for k, child in (children.items() if isinstance(children, dict) else ()):
        if isinstance(k, str) and child is not None:
            _module_state(child, f"{prefix}{k}.", out, path, budget)
    path.pop()


def state_dict_from_checkpoint(obj) -> dict[str, torch.Tensor]:
    """Accepts a plain state dict, {'model'|'ema'|'state_dict': state dict or pickled module}, or a module."""
    if isinstance(obj, dict) and obj and all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items()):
        return dict(obj)
    if isinstance(obj, Placeholder):
        out: dict[str, torch.Tensor] = {}
        _module_state(obj, "", out, [], [100_000])
        return out
    if isinstance(obj, dict):
        for key in ("ema", "model", "state_dict"):
            if obj.get(key) is not None:
                return state_dict_from_checkpoint(obj[key])
    raise PerceptionError("checkpoint holds no state dict (expected a dict of tensors or ckpt['model'])")


def load_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A .pt / .pth (torch zip) or .safetensors file -> flat float32 state dict.  PerceptionError if bad."""
    path = Path(path)
    if not path.is_file():
        raise PerceptionError(f"{path}: weights file does not exist")
    if path.suffix == ".safetensors":
        try:
            from safetensors.torch import load_file

            sd = load_file(str(path))
        except Exception as e:
            raise PerceptionError(f"{path}: not a readable safetensors file ({type(e).__name__}: {e})") from e
    else:
        sd = state_dict_from_checkpoint(read_torch_zip(path))
    if not sd:
        raise PerceptionError(f"{path}: no tensors found")
    return {k: (v.float() if v.is_floating_point() else v) for k, v in sd.items()}


def infer_size(sd: dict[str, torch.Tensor]) -> tuple[str, int]:
    """(model size 's' | 'x', number of classes) from the shapes of a YOLOv8-seg state dict."""
    try:
        c0 = int(sd["model.0.conv.weight"].shape[0])
        nc = int(sd["model.22.cv3.0.2.weight"].shape[0])
    except KeyError as e:
        raise PerceptionError(f"not a YOLOv8-seg state dict: key {e} missing") from e
    sizes = {32: "s", 80: "x"}
    if c0 not in sizes:
        raise PerceptionError(f"YOLOv8-seg stem width {c0}: only FastSAM-s (32) and -x (80) are supported")
    return sizes[c0], nc
