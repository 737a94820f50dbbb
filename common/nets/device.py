"""A device's matmul precision and the CPU's features (which device a run computes on is
resolved with the rest of the run: `bher.common.config.run.resolve_device`)."""

from __future__ import annotations

import torch


def precision_context(device: torch.device, precision: str) -> torch.autocast:
    """agent.precision: bfloat16 matmuls under autocast; a no-op context for float32."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bfloat16")


def cpu_flags() -> set[str]:
    """The CPU's feature flags as Linux reports them (empty elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.partition(":")[2].split())
    except OSError:
        pass
    return set()
