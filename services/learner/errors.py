"""The learner's domain exceptions and the request checks its parts share.

Each exception names the offending request field; ``servicer.py`` maps them to gRPC status
codes (``LearnerHandler``'s module re-exports them).
"""

from __future__ import annotations

from a2pr_core.config import short_name

MAX_PAGE_SIZE = 1000


class LearnerError(Exception):
    """A request the learner refuses; ``field`` names the offending request field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{short_name(field)}: {message}")  # a field name echoed from a request, cut
        self.field = field


class InvalidArgument(LearnerError):
    """A malformed request (gRPC INVALID_ARGUMENT)."""


class NotFound(LearnerError):
    """An unknown run or dataset (gRPC NOT_FOUND)."""


class ResourceExhausted(LearnerError):
    """Too many active runs (gRPC RESOURCE_EXHAUSTED)."""


def check_int(field: str, value: object, minimum: int, maximum: int) -> None:
    """None passes (the default applies); otherwise an int within [minimum, maximum]."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidArgument(field, f"expected an integer, got {short(value)}")
    if value < minimum or value > maximum:
        raise InvalidArgument(field, f"expected a value in [{minimum}, {maximum}], got {value}")


def page_bounds(page_size: int, page_token: str, rpc: str) -> tuple[int, int]:
    """(limit, offset) of a paged request: page_size 0..MAX_PAGE_SIZE (0: 100), and the token
    an earlier page of ``rpc`` returned (an offset)."""
    if page_size < 0 or page_size > MAX_PAGE_SIZE:
        raise InvalidArgument("page_size", f"expected 0..{MAX_PAGE_SIZE}, got {page_size}")
    if page_token and (not (page_token.isascii() and page_token.isdigit()) or len(page_token) > 12):
        raise InvalidArgument("page_token", f"expected a next_page_token from {rpc}, got {short(page_token)}")
    return page_size or 100, int(page_token) if page_token else 0


def short(value: object, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters (it may echo a request)."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"
