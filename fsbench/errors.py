"""Exceptions raised for bad input. Each message names the file, the record and the field."""

from __future__ import annotations


class FsbenchError(Exception):
    """Base class of every error that fsbench raises for bad input or bad configuration.

    The CLI turns it into a one-line message and a non-zero exit, without a traceback.
    """


class ConfigError(FsbenchError, ValueError):
    """A configuration value is out of range; the message says how to fix it."""


class DataError(FsbenchError):
    """An input file is missing, malformed or inconsistent."""
