"""Ask the OS to keep idle CPUs out of sleep states while serving (Linux PM QoS).

On this 2-vCPU VM most of a request's latency is waking up: an idle vCPU halts, and
whatever runs right after a wake-up (Zenoh's receive path, the interpreter, the actor
weights) runs several times slower than in a busy loop. Linux lets a process hold a CPU
latency request through ``/dev/cpu_dma_latency``: while the file stays open with ``0``
written to it, the cpuidle governor only picks the polling idle state, so wake-ups are
immediate. The price: idle CPUs spin instead of halting (power, and on a VM the host's
CPU time). It is the knob tuned's ``latency-performance`` profile sets system-wide;
here it is opt-in per server (``policylib serve --cpu-latency-us 0``).

Writing the file needs root (or a udev rule granting the serving user write access); in a
container, the device must be passed in (``--device /dev/cpu_dma_latency``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
from collections.abc import Iterator

from policylib.errors import ConfigError

logger = logging.getLogger(__name__)

DEVICE = "/dev/cpu_dma_latency"


class LatencyQosError(ConfigError):
    """The CPU latency request could not be made (no such device, or no permission)."""


@contextlib.contextmanager
def cpu_latency_request(max_us: int = 0, device: str = DEVICE) -> Iterator[None]:
    """Hold a PM QoS CPU latency request of ``max_us`` microseconds for the ``with`` block.

    :raises LatencyQosError: ``max_us`` out of range, the device is missing, or not writable.
    """
    if not 0 <= int(max_us) <= 2_000_000_000:
        raise LatencyQosError(f"the CPU latency request must be 0..2e9 µs, got {max_us}")
    try:
        fd = os.open(device, os.O_WRONLY)
    except FileNotFoundError:
        raise LatencyQosError(f"{device} does not exist: CPU latency requests need Linux with PM QoS") from None
    except PermissionError:
        raise LatencyQosError(f"no permission to write {device}: run as root, grant the serving user write "
                              "access (udev rule), or pass the device into the container") from None
    except OSError as e:
        raise LatencyQosError(f"cannot open {device} for a CPU latency request: {e.strerror or e}") from None
    try:
        os.write(fd, struct.pack("i", int(max_us)))
        logger.info("holding a CPU latency request of %d µs (%s): idle CPUs poll instead of sleeping", max_us, device)
        yield
    finally:
        os.close(fd)  # the request ends with the file
