"""keyloc's wire protocol v1: a versioned JSON header frame, then raw binary frames (see PROTOCOL.md)."""

from .envelope import (
    PROTOCOL_VERSION,
    Image,
    Message,
    decode_reply,
    decode_request,
    encode_reply,
    encode_request,
)
from .errors import OpError, RemoteError, ServiceTimeout

__all__ = [
    "PROTOCOL_VERSION",
    "Image",
    "Message",
    "OpError",
    "RemoteError",
    "ServiceTimeout",
    "decode_reply",
    "decode_request",
    "encode_reply",
    "encode_request",
    "keyloc_version",
]


def keyloc_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("keyloc")
    except PackageNotFoundError:
        return "0.1.0"
