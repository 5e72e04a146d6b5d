"""`python -m nn_server [--bind EP] [--log-level L]`"""

import sys

from protocol.service import run_main
from protocol.threads import configure_threads

if __name__ == "__main__":
    configure_threads(use_torch=True)
    from nn_server.service import DEFAULT_BIND, build_service

    sys.exit(run_main("nn_server", DEFAULT_BIND, build_service))
