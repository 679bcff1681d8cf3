"""The package's exceptions: one base class, caught once at the CLI boundary."""
from __future__ import annotations


class KlsError(Exception):
    """Base class of every error kls_fusion raises on purpose (bad input, bad config, ...)."""


class ConfigError(KlsError):
    """A configuration value is missing, unknown, of the wrong type or shape; names the key."""


class BagError(KlsError):
    """A bag cannot be read or written, or a topic is missing; names the bag and topic."""


class MessageError(KlsError):
    """A message cannot be converted; names the topic, message index and time."""


class DataError(KlsError):
    """Sensor data are unusable for a step (too short, no rotation, no overlap, ...)."""


class EstimationError(KlsError):
    """An estimation step cannot produce a trustworthy result."""
