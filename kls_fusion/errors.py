"""The package's exceptions: one base class, caught once at the CLI boundary.

Each class carries the exit code the command line ends with (documented in the README):

====  ==========================================================================
0     success (a run that succeeds says how good it is: its ``quality`` section)
1     bad input, bad config, unusable data (:class:`KlsError` and most subclasses)
2     command-line usage error (argparse)
3     quality control failed (:class:`QualityError`: results were written but are not trustworthy), or an
      estimation step could not produce a trustworthy result at all (:class:`EstimationError`)
4     the output folder belongs to another run or holds other results (:class:`OutputError`)
130   interrupted (Ctrl-C / SIGINT); the output folder says ``interrupted``
====  ==========================================================================
"""
from __future__ import annotations

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_QUALITY = 3
EXIT_OUTPUT = 4
EXIT_INTERRUPTED = 130


class KlsError(Exception):
    """Base class of every error kls_fusion raises on purpose (bad input, bad config, ...)."""

    exit_code = EXIT_ERROR


class ConfigError(KlsError):
    """A configuration value is missing, unknown, of the wrong type or shape; names the key."""


class BagError(KlsError):
    """A bag cannot be read or written, or a topic is missing; names the bag and topic."""


class MessageError(KlsError):
    """A message cannot be converted; names the topic, message index and time."""


class DataError(KlsError):
    """Sensor data are unusable for a step (too short, no rotation, no overlap, ...)."""


class EstimationError(KlsError):
    """An estimation step cannot produce a trustworthy result (a singular or diverging problem)."""

    exit_code = EXIT_QUALITY


class QualityError(KlsError):
    """Quality control failed: the results exist but cannot be trusted (the reasons name the checks)."""

    exit_code = EXIT_QUALITY


class OutputError(KlsError):
    """The output folder cannot be used: not writable, locked by another run, or holding other results."""

    exit_code = EXIT_OUTPUT
