"""The simulated autopilot's parameter table: ArduCopter names, types and ranges.

Pure. `ParamTable` keeps the order (PARAM_VALUE's `param_index`) and the
count, and refuses a set outside the range or to an unknown name, as
ArduPilot does (by not answering with a changed value). Values are floats on
the wire (MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT), typed by `param_type`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass


class ParamType(enum.IntEnum):
    """MAV_PARAM_TYPE values used here."""

    INT8 = 2
    INT16 = 4
    INT32 = 6
    REAL32 = 9


@dataclass(frozen=True, slots=True)
class ParamDef:
    name: str
    default: float
    type: ParamType = ParamType.REAL32
    lo: float = -math.inf
    hi: float = math.inf


def copter_params(sysid: int) -> tuple[ParamDef, ...]:
    """What a GCS and a companion read of ArduCopter (a subset, with its defaults)."""
    i8, i16, i32 = ParamType.INT8, ParamType.INT16, ParamType.INT32
    return (
        ParamDef("SYSID_THISMAV", sysid, i16, 1, 255),
        ParamDef("SYSID_MYGCS", 255, i16, 1, 255),
        ParamDef("FRAME_CLASS", 1, i8, 0, 15),
        ParamDef("FRAME_TYPE", 1, i8, 0, 19),
        ParamDef("ARMING_CHECK", 1, i32, 0, 2**20),
        ParamDef("WPNAV_SPEED", 1000, ParamType.REAL32, 10, 2000),
        ParamDef("WPNAV_SPEED_UP", 250, ParamType.REAL32, 10, 1000),
        ParamDef("WPNAV_SPEED_DN", 150, ParamType.REAL32, 10, 500),
        ParamDef("WPNAV_ACCEL", 250, ParamType.REAL32, 50, 500),
        ParamDef("WPNAV_RADIUS", 200, ParamType.REAL32, 5, 1000),
        ParamDef("LOIT_SPEED", 1250, ParamType.REAL32, 20, 3500),
        ParamDef("RTL_ALT", 1500, ParamType.REAL32, 200, 300000),
        ParamDef("RTL_SPEED", 0, ParamType.REAL32, 0, 2000),
        ParamDef("RTL_LOIT_TIME", 5000, i32, 0, 60000),
        ParamDef("LAND_SPEED", 50, i16, 30, 200),
        ParamDef("PILOT_TKOFF_ALT", 0, ParamType.REAL32, 0, 1000),
        ParamDef("FOLL_ENABLE", 0, i8, 0, 1),
        ParamDef("FOLL_SYSID", 0, i16, 0, 255),
        ParamDef("FOLL_DIST_MAX", 100, ParamType.REAL32, 1, 1000),
        ParamDef("FOLL_OFS_TYPE", 0, i8, 0, 1),
        ParamDef("FOLL_OFS_X", 0, ParamType.REAL32, -100, 100),
        ParamDef("FOLL_OFS_Y", 0, ParamType.REAL32, -100, 100),
        ParamDef("FOLL_OFS_Z", 0, ParamType.REAL32, -100, 100),
        ParamDef("FOLL_YAW_BEHAVE", 1, i8, 0, 3),
        ParamDef("FOLL_ALT_TYPE", 1, i8, 0, 1),
        ParamDef("FOLL_POS_P", 0.1, ParamType.REAL32, 0.01, 1),
        ParamDef("FOLL_ACCEL_NE", 2.5, ParamType.REAL32, 0, 20),
        ParamDef("FOLL_JERK_NE", 5.0, ParamType.REAL32, 0, 50),
        ParamDef("FENCE_ENABLE", 0, i8, 0, 1),
        ParamDef("FENCE_TYPE", 7, i8, 0, 15),
        ParamDef("FENCE_ALT_MAX", 100, ParamType.REAL32, 10, 1000),
        ParamDef("FENCE_RADIUS", 300, ParamType.REAL32, 30, 10000),
        ParamDef("FENCE_ACTION", 1, i8, 0, 6),
        ParamDef("BATT_MONITOR", 4, i8, 0, 30),
        ParamDef("BATT_CAPACITY", 5000, i32, 0, 100000),
        ParamDef("BATT_LOW_VOLT", 10.5, ParamType.REAL32, 0, 100),
        ParamDef("BATT_FS_LOW_ACT", 0, i8, 0, 5),
        ParamDef("GPS_TYPE", 1, i8, 0, 30),
        ParamDef("EK3_ENABLE", 1, i8, 0, 1),
        ParamDef("AHRS_EKF_TYPE", 3, i8, 0, 11),
        ParamDef("FS_GCS_ENABLE", 0, i8, 0, 7),
        ParamDef("FS_THR_ENABLE", 1, i8, 0, 7),
        ParamDef("DISARM_DELAY", 10, i8, 0, 127),
        ParamDef("GUID_OPTIONS", 0, i32, 0, 2**16),
        ParamDef("GUID_TIMEOUT", 3, ParamType.REAL32, 0.1, 5),
        ParamDef("SR0_POSITION", 4, i16, 0, 50),
        ParamDef("SR0_EXTRA1", 4, i16, 0, 50),
        ParamDef("SR0_EXT_STAT", 2, i16, 0, 50),
        ParamDef("SIM_SPEEDUP", 1, ParamType.REAL32, 0, 100),
    )


class ParamError(KeyError):
    """An unknown parameter, or a value it cannot take."""


class ParamTable:
    def __init__(self, defs: tuple[ParamDef, ...]):
        names = [d.name for d in defs]
        if len(set(names)) != len(names):
            raise ValueError("parameter names must be unique")
        for d in defs:
            if len(d.name) > 16:
                raise ValueError(f"parameter name {d.name!r} longer than 16 characters")
        self._defs = defs
        self._index = {d.name: k for k, d in enumerate(defs)}
        self._values = [float(d.default) for d in defs]

    def __len__(self) -> int:
        return len(self._defs)

    def index(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            raise ParamError(f"no parameter {name!r}") from None

    def get(self, name: str) -> float:
        return self._values[self.index(name)]

    def entry(self, index: int) -> tuple[str, float, ParamType]:
        """(name, value, type) of the parameter at `index` (0-based), IndexError past the end."""
        if not 0 <= index < len(self._defs):
            raise IndexError(f"parameter index {index} out of 0..{len(self._defs) - 1}")
        d = self._defs[index]
        return d.name, self._values[index], d.type

    def set(self, name: str, value: float) -> float:
        """Set and return the stored value (integer types rounded); ParamError out of range."""
        k = self.index(name)
        d = self._defs[k]
        if not math.isfinite(value) or not d.lo <= value <= d.hi:
            raise ParamError(f"{name}: {value} outside {d.lo}..{d.hi}")
        self._values[k] = float(round(value)) if d.type is not ParamType.REAL32 else float(value)
        return self._values[k]
