"""What every section shares: the frozen, unknown-key-refusing base, the unit-range aliases, and
the error every profile failure becomes."""

from __future__ import annotations

import os
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationError

NonNeg = Annotated[float, Field(ge=0.0)]
Pos = Annotated[float, Field(gt=0.0)]
Unit = Annotated[float, Field(ge=0.0, le=1.0)]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class ProfileError(Exception):
    """A profile that cannot be used.  ``errors`` is a list of (dotted.path, reason)."""

    def __init__(self, file: str | os.PathLike, errors: list[tuple[str, str]]):
        self.file = str(file)
        self.errors = errors
        super().__init__("\n".join(self.lines()))

    def lines(self) -> list[str]:
        # An error about the file as a whole (path "") reads "FILE: reason".
        return [f"{self.file}: {p}: {r}" if p else f"{self.file}: {r}" for p, r in self.errors]


def _flatten(e: ValidationError) -> list[tuple[str, str]]:
    out = []
    for err in e.errors():
        path = ".".join(str(x) for x in err["loc"]) or "<root>"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        out.append((path, msg))
    return out
