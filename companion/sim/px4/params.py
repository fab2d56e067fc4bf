"""PX4's parameters that the emulation reads: one table, names and defaults as in PX4 (px4.md).

:class:`ParamTable` is what a parameter protocol serves (the MAVLink peer's PARAM_REQUEST_* ->
PARAM_VALUE, by name or by index in a stable order) and what the emulation reads every time it
needs a value, so a ``PARAM_SET`` (or the mock's control channel) acts at once.  Values are
floats; ``INT32`` parameters hold integral floats.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ParamSpec:
    default: float
    type: str  # "REAL32" | "INT32" (MAV_PARAM_TYPE)
    doc: str
    lo: float = float("-inf")
    hi: float = float("inf")


# COM_OBL_RC_ACT values (PX4 commander_params.yaml) and the emulation's mode for each.
OFFBOARD_LOSS_ACTIONS = {"position": 0, "altitude": 1, "land": 4, "hold": 5}
LOSS_ACTION_MODES = {0: "POSCTL", 1: "ALTCTL", 4: "LAND", 5: "HOLD"}

SPECS: dict[str, ParamSpec] = {
    "COM_OF_LOSS_T": ParamSpec(1.0, "REAL32", "offboard loss timeout, s", 0.0, 60.0),
    "COM_OBL_RC_ACT": ParamSpec(5.0, "INT32", "offboard loss failsafe: 0 position, 1 altitude, 4 land, 5 hold", 0, 7),
    "MPC_THR_HOVER": ParamSpec(0.5, "REAL32", "hover thrust (normalised)", 0.1, 0.8),
    "MC_ROLL_P": ParamSpec(6.5, "REAL32", "roll attitude P gain, 1/s", 0.0, 12.0),
    "MC_PITCH_P": ParamSpec(6.5, "REAL32", "pitch attitude P gain, 1/s", 0.0, 12.0),
    "MC_YAW_P": ParamSpec(2.8, "REAL32", "yaw attitude P gain, 1/s", 0.0, 5.0),
    "MC_YAW_WEIGHT": ParamSpec(0.4, "REAL32", "yaw de-weighting of the attitude error", 0.0, 1.0),
    "MC_ROLLRATE_MAX": ParamSpec(220.0, "REAL32", "roll rate limit, deg/s", 0.0, 1800.0),
    "MC_PITCHRATE_MAX": ParamSpec(220.0, "REAL32", "pitch rate limit, deg/s", 0.0, 1800.0),
    "MC_YAWRATE_MAX": ParamSpec(200.0, "REAL32", "yaw rate limit, deg/s", 0.0, 1800.0),
}


class ParamTable:
    def __init__(self, overrides: dict[str, float] | None = None):
        self._v = {k: float(s.default) for k, s in SPECS.items()}
        for k, v in (overrides or {}).items():
            self.set(k, v)

    def __getitem__(self, name: str) -> float:
        return self._v[name]

    def get(self, name: str, default: float | None = None) -> float | None:
        return self._v.get(name, default)

    def set(self, name: str, value: float) -> float:
        """Set a known parameter (clamped to its range); KeyError for an unknown name."""
        spec = SPECS[name]
        v = min(max(float(value), spec.lo), spec.hi)
        if spec.type == "INT32":
            v = float(round(v))
        self._v[name] = v
        return v

    def names(self) -> list[str]:
        """Stable order: the index a parameter protocol reports."""
        return list(self._v)

    def index(self, name: str) -> int:
        return self.names().index(name)

    def items(self):
        return list(self._v.items())

    def __len__(self) -> int:
        return len(self._v)

    def loss_mode(self) -> str:
        """The mode PX4 switches to on offboard loss (COM_OBL_RC_ACT; unknown values: HOLD)."""
        return LOSS_ACTION_MODES.get(int(self._v["COM_OBL_RC_ACT"]), "HOLD")
