"""The `keyloc.ckpt` checkpoint (docs/formats.md): torch.save of tensors and plain types only, written atomically
(*.tmp, fsync, os.replace) and read back with torch.load(weights_only=True).

Fields: format, version, model_config, state_dict, optimizer, scheduler, step, keypoints_sha256, input, heatmap,
calibration, rng_state (uint8 tensors), torch_version; keyloc adds train (the TrainConfig), keypoint_names and
metrics (the last validation numbers).
"""

from __future__ import annotations

import json
import os
import random
from pathlib import Path

import numpy as np
import torch

FORMAT = "keyloc.ckpt"
VERSION = 1
REQUIRED = (
    "format",
    "version",
    "model_config",
    "state_dict",
    "step",
    "keypoints_sha256",
    "input",
    "heatmap",
    "calibration",
    "torch_version",
)


class CheckpointError(Exception):
    """A checkpoint file that cannot be used (missing, corrupt, wrong format or version)."""


def save_checkpoint(path: str | Path, ckpt: dict) -> Path:
    """Write ckpt to path atomically: a crash leaves either the old file or the new one, never half of one."""
    path = Path(path)
    missing = [k for k in REQUIRED if k not in ckpt]
    if missing:
        raise ValueError(f"checkpoint lacks fields {missing}")
    _check_plain(ckpt, "ckpt")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(ckpt, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


_PLAIN = (str, int, float, bool, type(None))


def _check_plain(obj: object, where: str) -> None:
    """Only tensors and plain types, so that torch.load(weights_only=True) can read the file back."""
    if isinstance(obj, torch.Tensor) or type(obj) in _PLAIN:
        return
    if type(obj) is dict:
        for k, v in obj.items():
            if type(k) not in _PLAIN:
                raise TypeError(f"{where}: key {k!r} is not a plain type")
            _check_plain(v, f"{where}[{k!r}]")
        return
    if type(obj) in (list, tuple):
        for i, v in enumerate(obj):
            _check_plain(v, f"{where}[{i}]")
        return
    raise TypeError(f"{where}: {type(obj).__name__} is not a tensor or plain type")


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint with torch.load(weights_only=True); CheckpointError says what is wrong and where."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises RuntimeError, UnpicklingError, EOFError, ... for damaged files
        raise CheckpointError(
            f"{path}: not a readable keyloc checkpoint (corrupt or truncated?): {_unreadable_reason(path, e)}"
        ) from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a {FORMAT} file")
    if ckpt.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: {FORMAT} version {ckpt.get('version')} is not supported (want {VERSION})"
        )
    missing = [k for k in REQUIRED if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks fields {missing}")
    return ckpt


# torch.save's archive format is a zip file; a keyloc checkpoint is never anything else.
_ZIP_MAGIC = b"PK\x03\x04"
# Phrases of torch's weights-only refusal: its text advises loading with weights_only=False (running arbitrary
# code from the file). keyloc never loads a checkpoint that way and must never pass that advice on.
_UNSAFE_ADVICE = ("weights_only", "weights only", "trust", "safe_globals")


def _unreadable_reason(path: Path, e: Exception) -> str:
    """One line on why torch.load refused the file, in keyloc's words."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(_ZIP_MAGIC))
    except OSError as oe:
        return f"cannot read it ({oe.strerror})"
    if head != _ZIP_MAGIC:
        return "it is not a torch.save archive (no zip signature)"
    text = " ".join(str(e).split())
    if any(p in text.lower() for p in _UNSAFE_ADVICE):
        return "it holds Python objects other than tensors and plain types, which keyloc never loads"
    # e.g. "PytorchStreamReader failed reading zip archive: failed finding central directory" (a truncated file)
    return text.split(". ")[0][:200] or type(e).__name__


def _json_bytes(obj: object) -> torch.Tensor:
    return torch.frombuffer(bytearray(json.dumps(obj).encode()), dtype=torch.uint8).clone()


def _from_json_bytes(t: torch.Tensor) -> object:
    return json.loads(bytes(t.to(torch.uint8).tolist()).decode())


def capture_rng(np_rng: np.random.Generator) -> dict:
    """Every RNG the training loop draws from, as uint8 tensors: torch (CPU and CUDA), numpy and python."""
    state = {
        "torch": torch.get_rng_state().clone(),
        "numpy": _json_bytes(np_rng.bit_generator.state),
        "python": _json_bytes([random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]]),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = [s.clone() for s in torch.cuda.get_rng_state_all()]
    return state


def restore_rng(state: dict, np_rng: np.random.Generator) -> None:
    torch.set_rng_state(state["torch"].to(torch.uint8))
    np_rng.bit_generator.state = _from_json_bytes(state["numpy"])
    v, internal, gauss = _from_json_bytes(state["python"])
    random.setstate((v, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.to(torch.uint8) for s in state["cuda"]])
