"""The error an operator command is refused with."""

from __future__ import annotations


class CommandError(Exception):
    """An operator command was refused; nothing changed.  ``code`` is machine-readable."""

    def __init__(self, code: str, message: str):
        super().__init__(code, message)
        self.code = code
        self.message = message

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"

    def as_dict(self) -> dict[str, str]:
        return {"code": self.code, "message": self.message}


__all__ = ["CommandError"]
