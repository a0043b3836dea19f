"""The engine's one error type (torch-free: the options and the service raise it too)."""

from __future__ import annotations


class SessionError(ValueError):
    """A refused request; ``code`` is machine-readable, the message says what and why."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
