"""The project's small error hierarchy."""

from __future__ import annotations


class FormationError(Exception):
    """Base of every error this project raises on purpose."""


class ScenarioError(FormationError, ValueError):
    """A scenario file or flag is invalid; the message is one line naming file and key."""


class ConfigError(FormationError, ValueError):
    """A configuration value outside its documented range."""


class PayloadError(FormationError, ValueError):
    """A wire payload (zenoh plan, MAVLink extension) could not be decoded."""
