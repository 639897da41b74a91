"""Errors raised by the simulator and the environment front ends.

Each names the bad value and what was expected, and subclasses the built-in exception a
caller would catch for that kind of mistake (``ValueError``, ``KeyError``,
``RuntimeError``).
"""

from __future__ import annotations


class ActionError(ValueError):
    """An action that is not a finite yaw rate of the expected shape."""


class AgentKeyError(KeyError):
    """A missing or unknown agent name in a PettingZoo action dict (or a space lookup)."""

    def __str__(self) -> str:  # KeyError would print the message as a quoted repr
        return str(self.args[0]) if self.args else ""


class EpisodeOverError(RuntimeError):
    """``step()`` called before ``reset()`` or after the episode ended."""
