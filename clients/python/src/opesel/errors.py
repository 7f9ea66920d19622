"""The exceptions of the client: one base class, and one subclass per way a call can fail.

A refusal by the coordinator is an :class:`ApiError` carrying the coordinator's JSON error body
(``code``, ``message`` and, when one input is to blame, ``field``), the HTTP status and the
request id, so a notebook shows what to fix and a program can match on ``code``.
"""

from __future__ import annotations

from typing import Optional


class OpeselError(Exception):
    """Base class of every error raised by this package."""


class CoordinatorUnreachable(OpeselError):
    """The coordinator could not be reached (connection refused, DNS, timeout)."""

    def __init__(self, url: str, reason: str):
        self.url = url
        self.reason = reason
        super().__init__(f"cannot reach the coordinator at {url}: {reason}")


class DecodeError(OpeselError):
    """A 2xx answer whose body is not what the protocol says (client and server disagree)."""


class DataError(OpeselError, ValueError):
    """Local input (a DataFrame, arrays, a policy) that cannot become what the server accepts;
    ``field`` names the column, row or argument."""

    def __init__(self, message: str, field: Optional[str] = None):
        self.field = field
        self.message = message
        super().__init__(f"{message} (field {field})" if field else message)


class ApiError(OpeselError):
    """An error status from the coordinator, with its JSON error body."""

    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        field: Optional[str] = None,
        request_id: Optional[str] = None,
    ):
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.request_id = request_id
        text = f"coordinator answered {status} {code}: {message}"
        if field:
            text += f" (field {field})"
        super().__init__(text)


class Unauthorized(ApiError):
    """401: the token was refused."""


class NotFound(ApiError):
    """404: no such study, dataset, job or artifact."""


class InvalidInput(ApiError):
    """400 or 422: the request was refused because of its content; ``field`` says where."""


class Conflict(ApiError):
    """409: the request conflicts with stored state."""


class Unavailable(ApiError):
    """503: the coordinator is shutting down or its database is busy; retry later."""


def error_class(status: int) -> type:
    """The ApiError subclass for an HTTP status."""
    if status == 401:
        return Unauthorized
    if status == 404:
        return NotFound
    if status in (400, 413, 422):
        return InvalidInput
    if status == 409:
        return Conflict
    if status == 503:
        return Unavailable
    return ApiError
