"""Where the network runs: one rule for the extractor and the trainer."""

from __future__ import annotations

import torch

from .errors import InvalidArgumentError

#: Device types the network is tested on; others (mps, xpu, ...) are refused here, not deep in torch.
SUPPORTED_DEVICE_TYPES = ("cpu", "cuda")


def resolve_device(device: str | torch.device) -> torch.device:
    """``"auto"`` (a CUDA GPU when present, else the CPU), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.

    Raises:
        InvalidArgumentError: an unparsable or unsupported device (e.g. ``"mps"``), or CUDA asked
            for where it is not available.
    """
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    usage = "use 'cpu', 'cuda', 'cuda:N' or 'auto'"
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise InvalidArgumentError(f"device must be 'cpu', 'cuda', 'cuda:N' or 'auto', got {device!r}") from exc
    if dev.type not in SUPPORTED_DEVICE_TYPES:
        raise InvalidArgumentError(f"device {str(device)!r} is not supported by graphite_features; {usage}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InvalidArgumentError(f"device {str(device)!r} was asked for but CUDA is not available; use device='cpu'")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise InvalidArgumentError(f"device {str(device)!r} does not exist: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return dev
