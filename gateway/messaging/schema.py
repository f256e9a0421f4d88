"""Message schemas: every payload is a JSON object with `stamp` and `seq`, validated on receipt.

Each message type is a pydantic model derived from `Message`, defined beside the service that
publishes it (see the `gateway.messaging.*` modules) and listed in docs/zenoh.md.
A payload that fails validation raises MessageError (one line naming the field); receivers count
and log it and never act on it.
"""

from __future__ import annotations

import json
from typing import Annotated, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from gateway.config.loader import describe_validation_error
from gateway.errors import CellgateError


class MessageError(CellgateError, ValueError):
    """A Zenoh payload that is not a valid message of the expected type."""


class Message(BaseModel):
    """Base of every payload.

    stamp: time of measurement (not of sending), seconds on the publisher's clock
      (time.time() unless a message type says otherwise).
    seq: publisher's sequence number, increasing by one per message.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    stamp: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    seq: Annotated[int, Field(ge=0)]


M = TypeVar("M", bound=BaseModel)


def decode(model: type[M], payload: bytes | bytearray | memoryview | str, name: str | None = None) -> M:
    """Parse and validate a JSON payload as `model`; MessageError (prefixed `name`, default the
    model's name) on anything else."""
    name = name or model.__name__
    try:
        data = json.loads(bytes(payload) if not isinstance(payload, str) else payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MessageError(f"{name}: payload is not JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise MessageError(f"{name}: payload must be a JSON object, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise MessageError(f"{name}: {describe_validation_error(exc, model)}") from exc


def encode(message: Message) -> bytes:
    """Serialize a message as compact JSON (NaN is refused, never sent)."""
    return json.dumps(message.model_dump(mode="json"), allow_nan=False, separators=(",", ":")).encode()
