"""The restricted unpickler: what a genuine ultralytics 8.0.x checkpoint holds loads, nothing else runs.

Every payload is hand-assembled pickle bytes inside a torch zip archive, loaded through the product's
``load_state_dict``; each must end in a PerceptionError and leave no side effect (the marker file its
code would create never appears, no module gets imported, our own callables stay as they were).
A few payloads are first fed to the plain ``pickle`` module to show that they do run code there.
"""

from __future__ import annotations

import copyreg
import pickle
import struct
import sys
import zipfile
from pathlib import Path

import pytest
import torch

from companion.perception import PerceptionError, checkpoint
from companion.perception.checkpoint import PlaceholderAttribute, RestrictedUnpickler, load_state_dict, scan_globals

HEAD = "ultralytics.nn.modules.head"


# ------------------------------------------------------------------ a tiny pickle assembler (protocol 2 / 4 opcodes)
def g(module: str, name: str) -> bytes:  # GLOBAL
    return b"c" + f"{module}\n{name}\n".encode()


def s(text: str) -> bytes:  # BINUNICODE
    raw = text.encode()
    return b"X" + struct.pack("<I", len(raw)) + raw


def i(n: int) -> bytes:  # BININT, or LONG1 past 32 bits
    if -(1 << 31) <= n < (1 << 31):
        return b"J" + struct.pack("<i", n)
    raw = n.to_bytes((n.bit_length() + 8) // 8, "little", signed=True)
    return b"\x8a" + bytes([len(raw)]) + raw


def call(fn: bytes, *args: bytes) -> bytes:  # fn(*args) through MARK ... TUPLE, REDUCE
    return fn + b"(" + b"".join(args) + b"tR"


def getattr_(owner: bytes, name: bytes) -> bytes:
    return call(g("__builtin__", "getattr"), owner, name)


def stack_global(module: str, name: str) -> bytes:
    return s(module) + s(name) + b"\x93"


def build(obj: bytes, state: bytes) -> bytes:
    return obj + state + b"b"


EMPTY_DICT, NONE, MARK = b"}", b"N", b"("


def checkpoint_pickle(payload: bytes, proto: int = 2) -> bytes:
    """``{"model": payload}`` as a whole pickle."""
    return b"\x80" + bytes([proto]) + EMPTY_DICT + s("model") + payload + b"s."


def write_archive(path: Path, data_pkl: bytes, records: dict[str, bytes] | None = None) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", data_pkl)
        zf.writestr("archive/byteorder", "little")
        for key, raw in (records or {}).items():
            zf.writestr(f"archive/data/{key}", raw)
    return path


def storage(key: str, numel, kind: str = "FloatStorage") -> bytes:  # BINPERSID ('storage', type, key, 'cpu', numel)
    numel_op = numel if isinstance(numel, bytes) else i(numel)
    return MARK + s("storage") + g("torch", kind) + s(key) + s("cpu") + numel_op + b"tQ"


def tensor(stor: bytes, offset: int, size: tuple, stride: tuple) -> bytes:
    tup = lambda xs: MARK + b"".join(i(x) if isinstance(x, int) else x for x in xs) + b"t"  # noqa: E731
    return call(g("torch._utils", "_rebuild_tensor_v2"), stor, i(offset), tup(size), tup(stride), b"\x89", NONE)


# ------------------------------------------------------------------ the payloads
@pytest.fixture()
def marker(tmp_path):
    m = tmp_path / "pwned"
    yield m
    assert not m.exists(), "a payload ran code"


def _payloads(marker: Path) -> dict[str, tuple[bytes, str]]:
    """name -> (data.pkl, a regex the PerceptionError must match)."""
    touch = s(f"touch {marker}")
    detect = g(HEAD, "Detect")
    fwd = getattr_(detect, s("forward"))
    cases = {
        # getattr on real modules / their functions
        "getattr(__import__('os'), 'system')": (getattr_(call(g("__builtin__", "__import__"), s("os")), s("system")),
                                                "refused global '?__builtin__.__import__"),
        "os.system direct": (call(g("os", "system"), touch), "refused global '?os.system"),
        "posix.system direct": (call(g("posix", "system"), touch), "refused global '?posix.system"),
        "getattr(sys.modules, ...)": (getattr_(g("sys", "modules"), s("get")), "refused global '?sys.modules"),
        "getattr(os.path, 'join')": (getattr_(g("os", "path"), s("join")), "refused global '?os.path"),
        "torch.load": (call(g("torch", "load"), s(str(marker))), "refused global '?torch.load"),
        "torch.serialization.load": (call(g("torch.serialization", "load"), s("x")), "refused global"),
        "torch._dynamo (torch's lazy submodule import)": (g("torch", "_dynamo"), "refused global '?torch._dynamo"),
        "subprocess.Popen via OBJ": (MARK + g("subprocess", "Popen") + touch + b"o", "refused global '?subprocess.Popen"),
        "os.system via INST (protocol 0)": (MARK + touch + b"i" + b"os\nsystem\n", "refused global '?os.system"),
        "builtins.eval": (call(g("builtins", "eval"), s(f"open({str(marker)!r}, 'w')")), "refused global '?builtins.eval"),
        "builtins.exec": (call(g("__builtin__", "exec"), s("import os")), "refused global"),
        "builtins.open": (call(g("builtins", "open"), s(str(marker)), s("w")), "refused global '?builtins.open"),
        # getattr on builtins and on our own callables
        "getattr(dict, 'fromkeys')": (getattr_(g("__builtin__", "dict"), s("fromkeys")), "refused getattr on type"),
        "getattr(set, '__class__')": (getattr_(g("__builtin__", "set"), s("__class__")), "refused getattr on type"),
        "getattr(str instance, 'format')": (getattr_(s("{0}"), s("format")), "refused getattr on str"),
        "getattr(getattr, '__self__') (the unpickler)": (getattr_(g("__builtin__", "getattr"), s("__self__")),
                                                         "refused getattr on method"),
        "getattr(OrderedDict, 'fromkeys')": (getattr_(g("collections", "OrderedDict"), s("fromkeys")),
                                             "refused getattr on type"),
        "getattr(_rebuild_tensor_v2, 'fn')": (getattr_(g("torch._utils", "_rebuild_tensor_v2"), s("fn")),
                                              "refused getattr on _Rebuild"),
        "getattr(torch.float32, 'to')": (getattr_(g("torch", "float32"), s("is_signed")), "refused getattr on dtype"),
        # a placeholder's attribute, then called / looked into
        "getattr(Detect, 'forward')(cmd)": (call(fwd, touch), "refused call of <placeholder attribute .*Detect.forward"),
        "getattr(Detect, 'mro')()": (call(getattr_(detect, s("mro"))), "refused call of"),
        "getattr(Detect, '__init__')": (getattr_(detect, s("__init__")), "refused getattr of '__init__'"),
        "getattr(Detect, '__class__')": (getattr_(detect, s("__class__")), "refused getattr of '__class__'"),
        "getattr(Detect, '__subclasses__')": (getattr_(detect, s("__subclasses__")), "refused getattr of"),
        "getattr(Detect, '_qualname')": (getattr_(detect, s("_qualname")), "refused getattr of '_qualname'"),
        "getattr(Detect, 'forward', None)": (call(g("__builtin__", "getattr"), detect, s("forward"), NONE),
                                             "refused getattr with 3 arguments"),
        "getattr(Detect(), 'forward')": (getattr_(call(detect), s("forward")), "refused getattr on Detect"),
        "getattr(Detect, <placeholder>)": (getattr_(detect, call(detect)), "refused getattr of <placeholder"),
        "'ultralytics'-named os.system, called": (call(g("ultralytics", "os.system"), touch), "refused call of"),
        "protocol 4: Detect.forward called": (call(stack_global(HEAD, "Detect.forward"), touch), "refused call of"),
        "protocol 4: Detect.__init__": (stack_global(HEAD, "Detect.__init__"), "refused global"),
        "protocol 4: Detect.forward.__globals__": (stack_global(HEAD, "Detect.forward.__globals__"), "refused global"),
        # nested getattr chains
        "getattr(getattr(Detect, 'forward'), 'globals')": (getattr_(fwd, s("globals")),
                                                           "refused getattr on PlaceholderAttribute"),
        "getattr(getattr(Detect, 'forward'), '__globals__')": (getattr_(fwd, s("__globals__")), "refused getattr on"),
        "getattr(getattr(getattr, '__self__'), 'find_class')": (
            getattr_(getattr_(g("__builtin__", "getattr"), s("__self__")), s("find_class")), "refused getattr on method"),
        # REDUCE / BUILD / OBJ / NEWOBJ tricks
        "BUILD __defaults__ on _rebuild_tensor_v2": (
            build(g("torch._utils", "_rebuild_tensor_v2"), NONE + EMPTY_DICT + s("__defaults__") + MARK + i(1) + b"t"
                  + b"s\x86"), "refused BUILD on <rebuild"),
        "BUILD on the getattr record": (build(fwd, EMPTY_DICT + s("name") + s("system") + b"s"), "refused BUILD"),
        "BUILD slots on the getattr record": (build(fwd, NONE + EMPTY_DICT + s("owner") + s("os") + b"s\x86"),
                                              "refused BUILD"),
        "BUILD on a storage type": (build(g("torch", "FloatStorage"), EMPTY_DICT + s("dtype") + s("x") + b"s"),
                                    "refused BUILD on <storage type"),
        "BUILD on a placeholder class": (build(detect, EMPTY_DICT + s("__setstate__") + s("x") + b"s"),
                                         "missing 1 required positional argument"),
        "BUILD on OrderedDict (the class)": (build(g("collections", "OrderedDict"), NONE + EMPTY_DICT + s("x")
                                                   + i(1) + b"s\x86"), "immutable type"),
        "REDUCE with a placeholder instance as callable": (call(call(detect), touch), "not callable"),
        "OBJ with the getattr record as class": (MARK + fwd + touch + b"o", "refused call of"),
        "NEWOBJ with the getattr record as class": (fwd + MARK + touch + b"t\x81", "must be a type"),
        "NEWOBJ_EX with the getattr record (protocol 4)": (fwd + MARK + touch + b"t" + EMPTY_DICT + b"\x92",
                                                          "must be a type"),
        "NEWOBJ with a storage type": (g("torch", "FloatStorage") + b")\x81", "must be a type"),
        # STACK_GLOBAL / extension registry
        "STACK_GLOBAL os.system": (call(stack_global("os", "system"), touch), "refused global '?os.system"),
        "STACK_GLOBAL with computed names": (
            call(g("__builtin__", "str"), s("ultralytics")) + b"q\x05" + s("Detect") + b"\x93", "computed names"),
        "EXT1 (copyreg registry: os.system)": (b"\x82\xf1" + MARK + touch + b"tR", "extension-registry opcode"),
        # persistent-id tricks
        "PERSID string (protocol 0)": (b"Pos.system\n", "unsupported persistent id"),
        "BINPERSID with a placeholder storage type": (
            MARK + s("storage") + detect + s("0") + s("cpu") + i(4) + b"tQ", "unsupported persistent id"),
        "BINPERSID with a placeholder as the id": (call(detect) + b"Q", "unsupported persistent id"),
        "storage key outside the archive": (storage("../../etc/passwd", 4), "missing from the archive"),
        "storage key not a string": (MARK + s("storage") + g("torch", "FloatStorage") + i(0) + s("cpu") + i(4) + b"tQ",
                                     "malformed storage reference"),
        "negative numel": (storage("0", -4), "malformed storage reference"),
        "numel a placeholder": (storage("0", call(detect)), "malformed storage reference"),
        "numel past the record": (storage("0", 1 << 40), "truncated"),
        "stride-0 view of 10^12 elements": (tensor(storage("0", 4), 0, (10 ** 9, 1000), (0, 0)),
                                            "tensor of 1000000000000 elements on a storage of 4"),
        "view past the storage": (tensor(storage("0", 4), 0, (100,), (1,)), "setStorage"),
        "negative stride": (tensor(storage("0", 4), 3, (4,), (-1,)), "Negative strides"),
        "float size": (tensor(storage("0", 4), 0, (b"G" + struct.pack(">d", 4.0),), (1,)), "not integers"),
    }
    return cases


def _case_names():
    return list(_payloads(Path("/m")))


@pytest.mark.parametrize("name", _case_names())
def test_crafted_checkpoint_refused_without_side_effect(name, tmp_path, marker):
    payload, match = _payloads(marker)[name]
    proto = 4 if ("protocol 4" in name or "STACK_GLOBAL" in name) else 2
    path = write_archive(tmp_path / "evil.pt", checkpoint_pickle(payload, proto), {"0": b"\x00" * 16})
    defaults = checkpoint._rebuild_tensor_v2.__defaults__
    code = 0xF1
    copyreg.add_extension("os", "system", code)  # what an EXT1 payload would reach through the registry
    try:
        with pytest.raises(PerceptionError, match=match):
            load_state_dict(path)
    finally:
        copyreg.remove_extension("os", "system", code)
    assert "ultralytics" not in sys.modules
    assert checkpoint._rebuild_tensor_v2.__defaults__ == defaults


@pytest.mark.parametrize("name", ["getattr(__import__('os'), 'system')", "os.system direct", "STACK_GLOBAL os.system",
                                  "builtins.eval", "os.system via INST (protocol 0)"])
def test_the_payloads_do_run_code_under_plain_pickle(name, tmp_path):
    """The harness is not vacuous: the plain unpickler runs these payloads' code (a ``touch``)."""
    m = tmp_path / "ran"
    payload, _ = _payloads(m)[name]
    if name == "getattr(__import__('os'), 'system')":
        payload = call(payload, s(f"touch {m}"))
    pickle.loads(checkpoint_pickle(payload, 4 if "STACK_GLOBAL" in name else 2))
    assert m.exists()


def test_refused_before_anything_is_built(tmp_path):
    """The opcode scan refuses a late bad global although everything before it would be harmless."""
    harmless = call(g(HEAD, "Detect")) + b"0"  # a placeholder, popped
    data = checkpoint_pickle(harmless + call(g("os", "system"), s("true")))
    with pytest.raises(pickle.UnpicklingError, match="os.system"):
        scan_globals(data)
    with pytest.raises(PerceptionError, match="refused global os.system"):
        load_state_dict(write_archive(tmp_path / "late.pt", data))


def test_placeholder_attribute_is_inert():
    rec = RestrictedUnpickler(__import__("io").BytesIO(checkpoint_pickle(getattr_(g(HEAD, "Detect"), s("forward"))))).load()
    attr = rec["model"]
    assert isinstance(attr, PlaceholderAttribute) and (attr.owner, attr.name) == (f"{HEAD}.Detect", "forward")
    for poke in (lambda: attr(), lambda: setattr(attr, "name", "x"), lambda: attr.__setstate__({})):
        with pytest.raises(pickle.UnpicklingError, match="refused"):
            poke()
    assert not hasattr(attr, "__dict__")


def test_module_tree_cycle_is_a_clear_error(tmp_path):
    # m = Module(); m.__setstate__({"_modules": {"self": m}})
    data = checkpoint_pickle(call(g("torch.nn.modules.module", "Module")) + b"q\x07" + EMPTY_DICT + s("_modules")
                             + EMPTY_DICT + s("self") + b"h\x07" + b"s" + b"s" + b"b")
    with pytest.raises(PerceptionError, match="loops"):
        load_state_dict(write_archive(tmp_path / "cycle.pt", data))


def test_zip_bomb_declared_size_refused(tmp_path):
    path = write_archive(tmp_path / "bomb.pt", checkpoint_pickle(NONE), {"0": b"\x00" * 8, "1": b"\x00" * 8})
    raw = bytearray(path.read_bytes())
    pos = raw.find(b"PK\x01\x02")  # central directory entries: declare 3.75 GiB unpacked per storage
    while pos >= 0:
        n = struct.unpack("<H", raw[pos + 28: pos + 30])[0]
        if raw[pos + 46: pos + 46 + n].startswith(b"archive/data/"):
            raw[pos + 24: pos + 28] = struct.pack("<I", 0xF0000000)
        pos = raw.find(b"PK\x01\x02", pos + 4)
    path.write_bytes(bytes(raw))
    with pytest.raises(PerceptionError, match="zip bomb"):
        load_state_dict(path)


def test_torch_saved_state_dict_still_loads(tmp_path):
    sd = {"a": torch.arange(6, dtype=torch.float16).view(2, 3), "b": torch.tensor(3)}
    sd["view"] = sd["a"][1]  # shares a storage, with an offset
    torch.save(sd, tmp_path / "ok.pt")
    got = load_state_dict(tmp_path / "ok.pt")
    assert got["a"].dtype == torch.float32 and got["a"].tolist() == [[0, 1, 2], [3, 4, 5]]
    assert got["view"].tolist() == [3, 4, 5] and int(got["b"]) == 3
