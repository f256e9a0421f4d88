"""The one base of cellgate's own errors.

`except CellgateError` catches every refusal of the library and the CLI: a bad config, path,
pose, message or command, a drive or daemon that does not answer. Each specific class keeps its
built-in base too (ValueError for bad input, RuntimeError for the CANopen master), so code that
catches those keeps working. Messages are one line naming what is wrong; the cause, when there is
one, is chained (`raise ... from exc`).
"""

from __future__ import annotations


class CellgateError(Exception):
    """Something cellgate refuses or cannot do; str() is one line naming what is wrong."""
