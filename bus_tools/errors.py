"""The project's root exception and the bus-side errors; the CLI turns them into `error: ...`."""

from __future__ import annotations


class MooseHilError(Exception):
    """Root of every error moose-hil raises on purpose (bad input, unusable bus, lost node)."""


class BusConfigError(MooseHilError):
    """The bus configuration names an unknown interface or lacks a channel."""


class BusUnavailableError(MooseHilError):
    """The configured bus cannot be opened or went away."""


class NodeError(MooseHilError):
    """A node could not run its part (no peer, peer lost, protocol violation)."""
