"""Error codes of protocol v1 (a closed set) and the exception that carries one to the wire."""

from __future__ import annotations

ERROR_CODES = frozenset(
    {
        "bad_request",
        "unknown_op",
        "version_mismatch",
        "too_large",
        "busy",
        "not_ready",
        "not_enough_keypoints",
        "internal",
    }
)


class OpError(Exception):
    """An error reply: `code` from ERROR_CODES, a readable `message`, and the offending `field` (or None).

    Raise it from decode or from an op handler; the service turns it into
    `{"ok": false, "error": {"code", "message", "field"}}` and keeps serving.
    `extra` adds keys to the error object (for example `retry_after_ms` with `busy`).
    """

    def __init__(self, code: str, message: str, field: str | None = None, **extra: object) -> None:
        if code not in ERROR_CODES:
            raise ValueError(f"unknown error code {code!r}")
        super().__init__(f"{code}: {message}" + (f" (field {field})" if field else ""))
        self.code = code
        self.message = message
        self.field = field
        self.extra = extra

    def to_json(self) -> dict:
        return {"code": self.code, "message": self.message, "field": self.field, **self.extra}


def bad_request(message: str, field: str | None = None) -> OpError:
    return OpError("bad_request", message, field)


class RemoteError(Exception):
    """Raised by the client when a reply carries `ok: false`."""

    def __init__(self, op: str, error: dict) -> None:
        self.op = op
        self.code = error.get("code", "internal")
        self.message = error.get("message", "")
        self.field = error.get("field")
        self.error = error
        field = f" (field {self.field})" if self.field else ""
        super().__init__(f"{op}: {self.code}: {self.message}{field}")


class ServiceTimeout(Exception):
    """Raised by the client when a service did not answer within the deadline, after all retries."""
