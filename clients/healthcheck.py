"""`python -m clients.healthcheck ENDPOINT`: exit 0 when the service answers `ping` within 2 s (docker's
healthcheck uses it)."""

from __future__ import annotations

import sys

from protocol.client import Client
from protocol.errors import RemoteError, ServiceTimeout


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m clients.healthcheck ENDPOINT", file=sys.stderr)
        return 2
    try:
        with Client(args[0], retries=1) as c:
            pong = c.ping(timeout_s=2.0)
    except (ServiceTimeout, RemoteError) as e:
        print(f"unhealthy: {e}", file=sys.stderr)
        return 1
    print(f"healthy: {pong['service']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
