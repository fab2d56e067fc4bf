"""Load YOLOv8-seg / FastSAM weights WITHOUT ultralytics and without running checkpoint code.

``.pt`` (torch zip format, e.g. the official FastSAM-s.pt / FastSAM-x.pt, which pickle a whole
ultralytics ``SegmentationModel`` object in fp16): read by our own zip reader and a restricted
unpickler.  It rebuilds only tensors (from the archive's raw storages), plain containers and
safe scalars.  Class references of ultralytics / torch.nn / numpy become inert placeholders that
only record the state pickle gives them (their code is never imported nor called); every other
global (``os.system``, ``builtins.eval``, ``getattr`` ...) is refused with a clear error before
anything runs.  ``.safetensors``: a flat state dict.  Result: a flat ``{name: float32 tensor}``
in the ultralytics layout (``model.0.conv.weight`` ... ``model.22.proto.cv3.bn.*``).
"""

from __future__ import annotations

import collections
import io
import pickle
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


class _StorageType:
    def __init__(self, dtype: torch.dtype):
        self.dtype = dtype


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    if not isinstance(storage, torch.Tensor):
        raise pickle.UnpicklingError("tensor without a storage")
    return torch.as_strided(storage, tuple(size), tuple(stride), int(storage_offset)).clone()


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, state=None):
    return data


class RestrictedUnpickler(pickle.Unpickler):
    """Only tensors, plain containers, dtypes and inert placeholders.  ``records`` maps storage keys to bytes."""

    def __init__(self, file, records: dict[str, bytes] | None = None):
        super().__init__(file)
        self.records = records or {}
        self.placeholders: dict[str, type] = {}

    def find_class(self, module: str, name: str):
        full = f"{module}.{name}"
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_tensor_v2
        if module == "torch._utils" and name in ("_rebuild_parameter", "_rebuild_parameter_with_state"):
            return _rebuild_parameter
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(_STORAGE_DTYPES[name])
        if module == "torch" and isinstance(getattr(torch, name, None), torch.dtype):
            return getattr(torch, name)
        if module == "torch" and name in ("Size", "device"):
            return tuple if name == "Size" else str
        if module in ("builtins", "__builtin__") and name in _SAFE_BUILTINS:
            return _SAFE_BUILTINS[name]
        if any(module == m or module.startswith(m + ".") for m in _PLACEHOLDER_MODULES) and name.isidentifier():
            cls = self.placeholders.get(full)
            if cls is None:
                cls = self.placeholders[full] = type(name, (Placeholder,), {"_qualname": full})
            return cls
        raise pickle.UnpicklingError(f"refused global {full!r}: a weights file may hold only tensors and plain data")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage" and isinstance(pid[1], _StorageType)):
            raise pickle.UnpicklingError(f"unsupported persistent id {pid!r:.80}")
        _, st, key, _location, numel = pid[:5]
        data = self.records.get(str(key))
        if data is None:
            raise pickle.UnpicklingError(f"storage {key!r} missing from the archive")
        itemsize = torch.empty((), dtype=st.dtype).element_size()
        if len(data) < int(numel) * itemsize:
            raise pickle.UnpicklingError(f"storage {key!r} truncated ({len(data)} bytes < {numel} x {itemsize})")
        return torch.frombuffer(bytearray(data[: int(numel) * itemsize]), dtype=st.dtype) if numel else \
            torch.empty((0,), dtype=st.dtype)


def read_torch_zip(path: Path):
    """Unpickle a torch zip checkpoint with :class:`RestrictedUnpickler` (no torch.load involved)."""
    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile as e:
        raise PerceptionError(f"{path}: not a torch zip checkpoint (legacy or corrupt file): {e}") from e
    with zf:
        names = zf.namelist()
        pkl = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
        if len(pkl) != 1:
            raise PerceptionError(f"{path}: no single data.pkl in the archive")
        prefix = pkl[0][: -len("data.pkl")]
        bo = prefix + "byteorder"
        if bo in names and zf.read(bo).strip() not in (b"little", b""):
            raise PerceptionError(f"{path}: big-endian checkpoints are not supported")
        records = {n[len(prefix) + 5:]: zf.read(n) for n in names if n.startswith(prefix + "data/")}
        try:
            return RestrictedUnpickler(io.BytesIO(zf.read(pkl[0])), records).load()
        except (pickle.UnpicklingError, EOFError, TypeError, ValueError, RuntimeError, AttributeError, KeyError) as e:
            raise PerceptionError(f"{path}: refused or corrupt checkpoint: {e}") from e


def _module_state(obj, prefix: str, out: dict) -> None:
    """Flatten a placeholder nn.Module tree (its pickled __dict__) into ``out``."""
    state = obj.__dict__.get("_state") if isinstance(obj, Placeholder) else None
    if isinstance(state, tuple) and state and isinstance(state[0], dict):  # (dict state, slot state)
        state = state[0]
    if not isinstance(state, dict):
        return
    skip = state.get("_non_persistent_buffers_set") or set()
    for group in ("_parameters", "_buffers"):
        for k, v in (state.get(group) or {}).items():
            if isinstance(v, torch.Tensor) and not (group == "_buffers" and k in skip):
                out[prefix + k] = v
    for k, child in (state.get("_modules") or {}).items():
        if child is not None:
            _module_state(child, f"{prefix}{k}.", out)


def state_dict_from_checkpoint(obj) -> dict[str, torch.Tensor]:
    """Accepts a plain state dict, {'model'|'ema'|'state_dict': state dict or pickled module}, or a module."""
    if isinstance(obj, dict) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return dict(obj)
    if isinstance(obj, Placeholder):
        out: dict[str, torch.Tensor] = {}
        _module_state(obj, "", out)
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
