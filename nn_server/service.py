"""The NN service: keypoint networks, training from a stream or a dataset, MC-dropout prediction, checkpoints.
The trainer knows nothing of sockets; nn_server/ops.py adapts it to the protocol."""

from __future__ import annotations

import importlib
import importlib.util

from protocol import keyloc_version
from protocol.service import Service

DEFAULT_BIND = "tcp://127.0.0.1:5556"


def build_service() -> Service:
    """The service and its state: one ops.NNOps (the served model and the stream bookkeeping), made here and
    reachable as `svc.nn` (absent where nn_server.ops is not installed)."""
    svc = Service("nn_server", keyloc_version())
    if importlib.util.find_spec("nn_server.ops") is not None:
        ops = importlib.import_module("nn_server.ops")
        svc.nn = ops.NNOps()
        svc.nn.register(svc)  # the ops and info_extra
    return svc
