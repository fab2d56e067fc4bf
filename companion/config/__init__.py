"""Profiles: every parameter of the paper plus what a product needs, validated by Pydantic.

A profile is a TOML file under ``profiles/`` (``indoor``, ``outdoor``) or anywhere else.  It may
``extends = "indoor"`` (a name or a path relative to the file); the child's tables are merged
into the parent's recursively, keys in the child win.  Unknown keys are rejected everywhere.
Units are in the field names; ranges are checked.  Sources of the paper's values are in
``../shared/design/method.md`` (section numbers in the comments of the shipped profiles).

Loading raises :class:`ProfileError` whose ``errors`` list holds ``(dotted.field.path, reason)``.

The schema is split by role (one module per group of sections; the defaults live there and only
there): :mod:`~companion.config.sensing` (link, camera, perception), :mod:`~companion.config.tracker`,
:mod:`~companion.config.controller`, :mod:`~companion.config.profile` (safety, prompt, record, sim and
the whole :class:`Profile`), and :mod:`~companion.config.loading` (files, ``extends``, TOML out).
Import from ``companion.config``.
"""

from __future__ import annotations

from companion.config._base import NonNeg, Pos, ProfileError, Unit
from companion.config.controller import (
    STANDOFF_FIELDS_PAPER_READS,
    AltitudeGuardConfig,
    ControllerConfig,
    StandoffConfig,
    TimingConfig,
)
from companion.config.loading import load_profile, profile_to_toml, resolve_profile_path, shipped_profiles_dir
from companion.config.profile import Profile, PromptConfig, RecordConfig, SafetyConfig, SimConfig
from companion.config.sensing import CameraConfig, LinkConfig, PerceptionConfig
from companion.config.tracker import EkfConfig, TrackerConfig

__all__ = [
    "AltitudeGuardConfig", "CameraConfig", "ControllerConfig", "EkfConfig", "LinkConfig", "NonNeg",
    "PerceptionConfig", "Pos", "Profile", "ProfileError", "PromptConfig", "RecordConfig",
    "STANDOFF_FIELDS_PAPER_READS", "SafetyConfig", "SimConfig", "StandoffConfig", "TimingConfig",
    "TrackerConfig", "Unit", "load_profile", "profile_to_toml", "resolve_profile_path",
    "shipped_profiles_dir",
]
