"""Loading a profile: names and paths, ``extends`` chains, TOML, and writing one back."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from companion.config._base import ProfileError, _flatten
from companion.config.profile import Profile

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def shipped_profiles_dir() -> Path:
    env = os.environ.get("COMPANION_PROFILES_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "profiles"


def resolve_profile_path(name_or_path: str | os.PathLike, relative_to: Path | None = None) -> Path:
    s = str(name_or_path)
    p = Path(s)
    if p.suffix == ".toml" or os.sep in s or "/" in s:
        if not p.is_absolute() and relative_to is not None:
            p = relative_to / p
        return p
    return shipped_profiles_dir() / f"{s}.toml"


def _merge(base: dict, child: dict) -> dict:
    out = dict(base)
    for k, v in child.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _says_something(path: Path, data: dict) -> None:
    """Refuse a file that names nothing: a 0-byte file (a failed write, a full disk) or stray tables
    would otherwise validate and fly on defaults (hover thrust, a guessed camera)."""
    if not data:
        raise ProfileError(path, [("", "empty profile: it must set name or extends (a failed write leaves such a file)")])
    if "name" not in data and "extends" not in data:
        raise ProfileError(path, [("", "neither name nor extends: say which profile this is (name = ...) or what it builds on (extends = \"indoor\")")])
    if "name" in data and not (isinstance(data["name"], str) and data["name"].strip()):
        raise ProfileError(path, [("name", "must be a non-empty string")])


def _load_raw(path: Path, chain: tuple[Path, ...]) -> dict:
    rp = path.resolve()
    if rp in chain:
        cycle = " -> ".join(str(c) for c in (*chain, rp))
        raise ProfileError(chain[0], [("extends", f"extends cycle: {cycle}")])
    if not path.is_file():
        where = chain[-1] if chain else path
        field = "extends" if chain else "<file>"
        raise ProfileError(where, [(field, f"profile file not found: {path}")])
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ProfileError(path, [("<toml>", f"TOML syntax error: {e}")]) from None
    except UnicodeDecodeError as e:
        raise ProfileError(path, [("<file>", f"not UTF-8 text: {e}")]) from None
    _says_something(path, data)
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str) or not parent:
        raise ProfileError(path, [("extends", "must be a profile name or a path string")])
    base = _load_raw(resolve_profile_path(parent, path.parent), (*chain, rp))
    return _merge(base, data)


def load_profile(name_or_path: str | os.PathLike) -> Profile:
    """Load, merge ``extends`` chains and validate a profile.  Raises :class:`ProfileError`."""
    path = resolve_profile_path(name_or_path)
    data = _load_raw(path, ())
    try:
        prof = Profile.model_validate(data)
    except ValidationError as e:
        raise ProfileError(path, _flatten(e)) from None
    return prof.model_copy(update={"source_path": str(path)})


def profile_to_toml(profile: Profile) -> str:
    """The resolved profile as TOML text (for `companion profile show`)."""
    data = profile.model_dump(mode="json")

    def fmt(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return repr(v)

    lines: list[str] = []

    def emit(prefix: str, d: dict) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict) and v is not None}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        if prefix:
            lines.append(f"\n[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {fmt(v)}")
        for k, v in tables.items():
            emit(f"{prefix}.{k}" if prefix else k, v)

    emit("", data)
    return "\n".join(lines).lstrip() + "\n"
