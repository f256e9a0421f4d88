"""The Zenoh face of cellgate: sessions (loopback, no multicast), the key space, message schemas.

Measurement services and the gateway share only this package: the gateway never sees pixels or
laser readings, only the published, validated results.
"""

from .keys import KeySpace
from .schema import Message, MessageError, decode, encode
from .session import open_session

__all__ = ["KeySpace", "Message", "MessageError", "decode", "encode", "open_session"]
