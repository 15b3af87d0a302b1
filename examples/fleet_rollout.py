"""Publish an adapter once and roll it out to a fleet: canaries first, then the rest.

::

    python examples/fleet_rollout.py ADAPTER.safetensors --task drawer-open-v3 \
        --connect tcp/127.0.0.1:7447 --canary r1 --robots r1,r2,r3 [--until-success 2]

The robots run ``policylib serve --registry`` and a registry (``policylib registry serve``) is
reachable; each robot fetches the adapter at its select. Prints one JSON line per robot's ack,
then the report; exits 1 if the canary failed (it is then back on its previous adapter and the
other robots were never touched).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from policylib.serve import client_config, publish_adapter
from supervisor.rollout import FleetSupervisor, parse_robots


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("adapter", type=Path)
    ap.add_argument("--task", required=True)
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the zenoh router (or a peer)")
    ap.add_argument("--mode", default="client")
    ap.add_argument("--robots", required=True, help="r1,r2,...")
    ap.add_argument("--canary", required=True, help="the canaries among them, r1,...")
    ap.add_argument("--until-success", type=int, default=0)
    ap.add_argument("--window", type=float, default=60.0)
    args = ap.parse_args(argv)
    conf = client_config([args.connect], mode=args.mode)
    published = publish_adapter(args.adapter.read_bytes(), args.task, conf)
    print(json.dumps({"published": published.adapter, "task": args.task}))
    with FleetSupervisor(conf) as fleet:
        report = fleet.rollout(
            args.task,
            parse_robots(args.robots),
            canaries=parse_robots(args.canary),
            until_success=args.until_success,
            window_s=args.window,
        )
    for ack in report.acks:
        print(json.dumps(ack.to_json(), sort_keys=True))
    print(json.dumps({"ok": report.ok, "failure": report.failure, "restored": [a.robot for a in report.restored]}))
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
