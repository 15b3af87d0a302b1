"""The deployment's transport in the network lab: the PKI of ``policylib secure init``, lab copies of its configs.

:func:`lab_pki` makes a fleet directory exactly as ``policylib secure init --robot r0 --router
<router address> --router 127.0.0.1`` does (one CA, the router's mTLS listener and per-robot
ACL, a certificate and a client config per role) and, beside each config, a lab copy
``<name>.lab.json5`` that differs in one key only: shared memory off
(``transport/shared_memory/enabled: false``), for the reason
:data:`benchmarks.network.LAB_ZENOH_CONFIG` gives. ``127.0.0.1`` is among the router
certificate's names because the robot's controller reaches the router through the lab's fault
proxy on its own loopback, and every client verifies the name it dialled
(``verify_name_on_connect``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from policylib.serve.secure_fleet import init_fleet

__all__ = ["LAB_SUFFIX", "lab_copy", "lab_pki"]

#: The suffix of a config's lab copy (``r0-server.json5`` -> ``r0-server.lab.json5``).
LAB_SUFFIX = ".lab.json5"


def _load(path: Path) -> dict:
    """A config ``secure init`` wrote: JSON after its ``//`` comment lines."""
    text = "\n".join(line for line in path.read_text().splitlines() if not line.lstrip().startswith("//"))
    return json.loads(text)


def lab_copy(config: Path) -> Path:
    """Write ``config``'s lab copy (shared memory off, nothing else changed) beside it; return its path."""
    conf = _load(config)
    conf.setdefault("transport", {})["shared_memory"] = {"enabled": False}
    out = config.with_name(config.name.removesuffix(".json5") + LAB_SUFFIX)
    out.write_text("// a lab copy: shared memory off\n" + json.dumps(conf, indent=2) + "\n")
    return out


def lab_pki(directory: Path, router_addr: str, robots: Sequence[str], port: int) -> dict[str, Path]:
    """The fleet PKI for the lab's router at ``router_addr:port``; name -> its lab config.

    :param directory: an empty or missing directory (``init_fleet`` refuses to overwrite).
    :param router_addr: the router host's address in the lab.
    :param robots: the robot ids.
    :param port: the router's TLS port.
    :return: ``router``, ``<robot>-server``, ``<robot>-controller``, ``supervisor``, ``operator``,
        ... -> the lab copy of that config.
    """
    layout = init_fleet(directory, robots, (router_addr, "127.0.0.1"), port=port)
    return {name: lab_copy(path) for name, path in layout.configs.items()}
