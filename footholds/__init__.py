"""The ``footholds`` command: dispatches to each package's ``cli`` module."""

__version__ = "0.1.0"
